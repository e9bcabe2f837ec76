"""The model file format (``.iikm``): self-describing, no pickle, checksummed, written atomically.

Layout (all integers little-endian)::

    magic      8 bytes   b"\\x89IIKM\\r\\n\\x1a"
    version    uint32    FORMAT_VERSION
    length     uint64    byte length of the header
    header     JSON      {"metadata": {...}, "arrays": {name: {"dtype", "shape", "offset", "nbytes"}}}
    arrays     raw bytes, each C-ordered and starting at a multiple of 8 from the data start
    checksum   32 bytes  sha256 of everything before it

The header is written with sorted keys and holds no time stamp, so training the same data with
the same options gives a byte-identical file.
"""
from __future__ import annotations

import hashlib
import json
import os
import stat
import struct
import tempfile
from pathlib import Path

import numpy as np

from .limits import DofRanges
from .model import ClipInfo, DataSource, FKTable, IKModel, MotionRates
from .posture_map import PostureMap, UPMParams
from .rotations import matrix_to_quaternion_wxyz
from .skeleton import Limb
from .workspace import Workspace

MAGIC = b"\x89IIKM\r\n\x1a"
FORMAT_VERSION = 1
EXTENSION = ".iikm"
_PREFIX = struct.Struct("<8sIQ")


class ModelFileError(ValueError):
    """A model file that cannot be read; the message names the file and the problem."""


def model_path(models_dir: str | Path, skeleton: str, limb: str) -> Path:
    return Path(models_dir) / skeleton / f"{limb}{EXTENSION}"


def save_model(model: IKModel, path: str | Path) -> Path:
    """Write ``model`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = encode_model(model)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(payload)
            out.flush()
            os.fsync(out.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def encode_model(model: IKModel) -> bytes:
    arrays = _arrays_of(model)
    table, blobs, offset = {}, [], 0
    for name, array in arrays.items():
        data = np.ascontiguousarray(array)
        raw = data.tobytes()
        table[name] = {"dtype": data.dtype.str, "shape": list(data.shape), "offset": offset, "nbytes": len(raw)}
        pad = (-len(raw)) % 8
        blobs.append(raw + b"\0" * pad)
        offset += len(raw) + pad
    header = json.dumps({"metadata": _metadata_of(model), "arrays": table}, sort_keys=True).encode()
    body = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(header)) + header + b"".join(blobs)
    return body + hashlib.sha256(body).digest()


def load_model(path: str | Path, max_bytes: int | None = None) -> IKModel:
    """The model in ``path``: a regular file of at most ``max_bytes`` (when given).

    A FIFO or a device would block or never end, and a huge file would be read whole before
    its checksum could refuse it: both are refused before a byte is read.
    """
    path = Path(path)
    try:
        raw = _read_regular(path, max_bytes)
    except OSError as err:
        raise ModelFileError(f"{path}: cannot read ({err.strerror or err})") from None
    try:
        return decode_model(raw)
    except ModelFileError as err:
        raise ModelFileError(f"{path}: {err}") from None
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise ModelFileError(f"{path}: inconsistent model contents ({err})") from None


def _read_regular(path: Path, max_bytes: int | None) -> bytes:
    # Opened without blocking (a FIFO would wait for a writer), then checked on the open file.
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ModelFileError(f"{path}: not a regular file")
        if max_bytes is not None and info.st_size > max_bytes:
            raise ModelFileError(f"{path}: {info.st_size:,} bytes, over the {max_bytes:,}-byte limit on model files")
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read()
    finally:
        os.close(fd)


def read_metadata(path: str | Path) -> dict:
    """The header metadata only (checksum verified)."""
    path = Path(path)
    try:
        return _split(path.read_bytes())[0]["metadata"]
    except OSError as err:
        raise ModelFileError(f"{path}: cannot read ({err.strerror or err})") from None
    except ModelFileError as err:
        raise ModelFileError(f"{path}: {err}") from None
    except (KeyError, TypeError) as err:
        raise ModelFileError(f"{path}: inconsistent model contents ({err})") from None


def _split(raw: bytes) -> tuple[dict, memoryview]:
    if len(raw) < _PREFIX.size + 32 or raw[:8] != MAGIC:
        raise ModelFileError("not an IIK model file (bad magic or too short)")
    magic, version, length = _PREFIX.unpack_from(raw)
    if version != FORMAT_VERSION:
        raise ModelFileError(f"format version {version} is not supported (this build reads {FORMAT_VERSION})")
    body, checksum = raw[:-32], raw[-32:]
    if hashlib.sha256(body).digest() != checksum:
        raise ModelFileError("checksum mismatch: the file is corrupted or truncated")
    start = _PREFIX.size
    try:
        header = json.loads(body[start : start + length].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"unreadable header ({err})") from None
    return header, memoryview(body)[start + length :]


def decode_model(raw: bytes) -> IKModel:
    header, data = _split(raw)
    arrays = {}
    for name, entry in header["arrays"].items():
        start, size = int(entry["offset"]), int(entry["nbytes"])
        if start < 0 or start + size > len(data):
            raise ModelFileError(f"array {name!r} lies outside the file")
        array = np.frombuffer(data[start : start + size], dtype=np.dtype(entry["dtype"]))
        arrays[name] = array.reshape(entry["shape"]).copy()
        if arrays[name].dtype.kind in "fc" and not np.isfinite(arrays[name]).all():
            # A checksum proves the file is whole, not that what was saved was sane.
            raise ModelFileError(f"array {name!r} holds NaN or infinite values")
    return _model_of(header["metadata"], arrays)


def _metadata_of(model: IKModel) -> dict:
    limb = model.limb
    return {
        "format": "iik-model",
        "skeleton": model.skeleton,
        "limb": model.limb_name,
        "joints": list(limb.joint_names),
        "channels": [list(c) for c in limb.channels],
        "end_effector": limb.end_effector,
        "limb_length": limb.limb_length,
        "dof_ranges_source": model.ranges.source,
        "parameters": model.posture_map.params.to_dict(),
        "clips": [c.to_dict() for c in model.clips],
        "audit": model.audit,
        "workspace_cell": model.workspace.cell,
        **({"source": model.source.to_dict()} if model.source.given else {}),
    }


def _arrays_of(model: IKModel) -> dict[str, np.ndarray]:
    return {
        "offsets": model.limb.offsets,
        "end_offset": model.limb.end_offset,
        "weights": model.posture_map.weights,
        "graph_indptr": model.posture_map.graph_indptr,
        "graph_indices": model.posture_map.graph_indices,
        "dof_lo": model.ranges.lo,
        "dof_hi": model.ranges.hi,
        "fk_positions": model.fk_table.positions,
        "fk_quaternions": model.fk_table.quaternions,
        "fk_orientations": model.fk_table.orientations,
        **({} if model.motion is None else {
            "motion_dof_step": model.motion.dof_step,
            "motion_steps": np.array([model.motion.end_effector_step, model.motion.inner_step]),
        }),
        "workspace_origin": model.workspace.origin,
        "workspace_bits": np.packbits(model.workspace.occupied.ravel()),
        "workspace_shape": np.array(model.workspace.occupied.shape, dtype=np.int64),
    }


def _model_of(meta: dict, a: dict[str, np.ndarray]) -> IKModel:
    limb = Limb(
        joint_names=tuple(meta["joints"]),
        channels=tuple(tuple(c) for c in meta["channels"]),
        offsets=a["offsets"],
        end_offset=a["end_offset"],
        end_effector=meta["end_effector"],
    )
    shape = tuple(int(v) for v in a["workspace_shape"])
    occupied = np.unpackbits(a["workspace_bits"])[: int(np.prod(shape))].astype(bool).reshape(shape)
    n, dof = a["weights"].shape
    if dof != limb.dof or a["fk_positions"].shape != (n, limb.n_joints + 1, 3):
        raise ModelFileError("array shapes do not match the limb")
    return IKModel(
        skeleton=meta["skeleton"],
        limb_name=meta["limb"],
        limb=limb,
        posture_map=PostureMap(a["weights"], a["graph_indptr"], a["graph_indices"], UPMParams(**meta["parameters"])),
        ranges=DofRanges(a["dof_lo"], a["dof_hi"], meta["dof_ranges_source"]),
        fk_table=FKTable(a["fk_positions"], a["fk_quaternions"], _orientations(limb, a)),
        workspace=Workspace(a["workspace_origin"], float(meta["workspace_cell"]), occupied),
        clips=tuple(ClipInfo(**c) for c in meta["clips"]),
        audit=meta["audit"],
        motion=_motion(limb, a),
        source=DataSource.from_dict(meta.get("source") or {}),
    )


def _orientations(limb: Limb, a: dict[str, np.ndarray]) -> np.ndarray:
    """The FK table's end-effector orientations; files written before they were stored get them
    computed from the neurons' postures."""
    if "fk_orientations" in a:
        if a["fk_orientations"].shape != (a["weights"].shape[0], 4):
            raise ModelFileError("array shapes do not match the limb")
        return a["fk_orientations"]
    return matrix_to_quaternion_wxyz(limb.end_frames(a["weights"]))


def _motion(limb: Limb, a: dict[str, np.ndarray]) -> MotionRates | None:
    if "motion_dof_step" not in a:
        return None
    if a["motion_dof_step"].shape != (limb.dof,) or a["motion_steps"].shape != (2,):
        raise ModelFileError("array shapes do not match the limb")
    return MotionRates(a["motion_dof_step"], float(a["motion_steps"][0]), float(a["motion_steps"][1]))
