"""Compact batch answers: some of each Solution's fields, as JSON rows or as one NumPy array.

A batch's answer is mostly numbers; building a dict per Solution and encoding every field
costs more than computing it. With ``fields`` the answer is assembled column by column from
the core's stacked arrays, and only the asked columns are converted.

``application/x-npy`` is NumPy's own ``.npy`` format (``numpy.load`` reads it, no pickling):
one structured array of shape ``(n,)`` whose fields are the asked Solution fields, each with
the shape of one Solution's value (see docs/service.md). JSON-only parts (``joints``'s names
and channels, ``warnings``) are not in it; where a value may be null in JSON, the array holds
a sentinel (``neuron`` -1, ``orientation_error_deg`` NaN).
"""
from __future__ import annotations

import io

import numpy as np

from .errors import ApiError

NPY = "application/x-npy"
# The npy form's fields, in the order a Solution has them, with their element type.
NPY_TYPES = {
    "dofs": "<f8", "positions": "<f8", "end_effector": "<f8", "error": "<f8", "reachable": "?",
    "neuron": "<i8", "refined": "?", "iterations": "<i8", "end_effector_orientation_wxyz": "<f8",
    "orientation_error_deg": "<f8", "tracked": "?", "limit_excess_deg": "<f8",
}


def wants_npy(accept: str | None) -> bool:
    """Whether the Accept header asks for the npy form (JSON otherwise, as ever)."""
    return bool(accept) and NPY in accept.lower()


def check_npy_fields(fields: list[str] | None) -> list[str]:
    """The npy form's columns: the asked fields, or all it has."""
    if fields is None:
        return list(NPY_TYPES)
    if "joints" in fields:
        problem = (f"joints is not in the {NPY} form (its rotations are dofs, split by joint as the model "
                   "detail's channels say); ask for the other fields, or for JSON")
        raise ApiError(422, "invalid_request", f"fields: {problem}", [{"field": "fields", "message": problem}])
    return _unique(fields)


def columns(batches: list, scale, first_untracked: bool) -> dict[str, np.ndarray]:
    """The batch's values, one stacked array per field (lengths in the caller's units)."""
    positions = np.concatenate([b.positions for b in batches])
    errors = np.concatenate([b.errors for b in batches])
    if scale.to_caller is not None:
        positions, errors = positions * scale.to_caller, errors * scale.to_caller
    n = len(errors)
    tracked = np.concatenate([np.full(len(b), b.tracked) for b in batches])
    if first_untracked:
        tracked[0] = False
    return {
        "dofs": np.concatenate([b.dofs for b in batches]),
        "positions": positions,
        "end_effector": positions[:, -1],
        "error": errors,
        "reachable": np.concatenate([b.reachable for b in batches]),
        "neuron": np.concatenate([b.neurons for b in batches]).astype(np.int64),
        "refined": np.concatenate([np.full(len(b), b.refined) for b in batches]),
        "iterations": np.concatenate([b.iterations for b in batches]).astype(np.int64),
        "end_effector_orientation_wxyz": np.concatenate([b.orientations for b in batches]),
        "orientation_error_deg": np.concatenate(
            [np.full(len(b), np.nan) if b.orientation_errors is None else b.orientation_errors for b in batches]),
        "tracked": tracked,
        "limit_excess_deg": np.concatenate(
            [np.zeros(len(b)) if b.limit_excesses is None else b.limit_excesses for b in batches]),
    } if n else {}


def rows(values: dict[str, np.ndarray], fields: list[str]) -> list[dict]:
    """JSON Solutions holding only ``fields``, each column converted once."""
    names = _unique(fields)
    lists = [_json_column(name, values[name]) for name in names]
    return [dict(zip(names, row)) for row in zip(*lists)]


def npy(values: dict[str, np.ndarray], fields: list[str], count: int, shapes: dict[str, tuple]) -> bytes:
    """The npy file; ``shapes`` are one Solution's array shapes (scalars are absent)."""
    dtype = np.dtype([(name, NPY_TYPES[name], shapes.get(name, ())) for name in fields])
    out = np.zeros(count, dtype=dtype)
    for name in fields:
        if count:
            out[name] = values[name]
    buffer = io.BytesIO()
    np.save(buffer, out, allow_pickle=False)
    return buffer.getvalue()


def shapes(dof: int, positions: int) -> dict[str, tuple]:
    return {"dofs": (dof,), "positions": (positions, 3), "end_effector": (3,), "end_effector_orientation_wxyz": (4,)}


def _json_column(name: str, column: np.ndarray) -> list:
    items = column.tolist()
    if name == "neuron":
        return [None if v < 0 else v for v in items]
    if name == "orientation_error_deg":
        return [None if v != v else v for v in items]  # NaN: none asked
    return items


def _unique(fields: list[str]) -> list[str]:
    return list(dict.fromkeys(fields))
