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

Version 2 stores postures as rotations (:mod:`.posture`) and the joint regions of
:mod:`.limits`; version 1 stored Euler channel values and a channel box, which cannot be turned
into a region without the training data: such a file is refused with the command that
rebuilds it.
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

from .limits import DofRanges, JointLimits
from .model import ClipInfo, DataSource, FKTable, IKModel, MotionRates
from .posture import BALL
from .posture_map import PostureMap, UPMParams
from .skeleton import Limb
from .workspace import Workspace

MAGIC = b"\x89IIKM\r\n\x1a"
FORMAT_VERSION = 2
REBUILD = ("rebuild it from its clips: bash models/build.sh for the shipped models, "
           "or iik train again with the same files and options")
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
    if version == 1:
        raise ModelFileError(f"format version 1 stores postures as Euler channels, which this version no longer "
                             f"reads; {REBUILD}")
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
        "joint_limits_source": model.limits.source,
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
        "reference_dofs": model.space.reference,
        "limit_kinds": model.limits.kinds,
        "limit_start": model.limits.start,
        "limit_data": model.limits.data,
        "dof_lo": model.ranges.lo,
        "dof_hi": model.ranges.hi,
        "fk_positions": model.fk_table.positions,
        "fk_quaternions": model.fk_table.quaternions,
        "fk_orientations": model.fk_table.orientations,
        **({} if model.motion is None else {
            "motion_joint_step": model.motion.joint_step,
            "motion_steps": np.array([model.motion.end_effector_step, model.motion.inner_step]),
        }),
        "workspace_origin": model.workspace.origin,
        "workspace_bits": np.packbits(model.workspace.occupied.ravel()),
        "workspace_shape": np.array(model.workspace.occupied.shape, dtype=np.int64),
        **({} if model.density is None else {"neuron_density": model.density}),
        **({} if model.training_postures is None else {"training_postures": model.training_postures}),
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
    space = limb.space.with_reference(a["reference_dofs"]) if a["reference_dofs"].shape == (limb.dof,) else None
    n, size = a["weights"].shape
    if space is None or size != space.size or a["fk_positions"].shape != (n, limb.n_joints + 1, 3) \
            or a["fk_orientations"].shape != (n, 4) or a["dof_lo"].shape != (limb.dof,):
        raise ModelFileError("array shapes do not match the limb")
    _check_postures(space, a["weights"], a["reference_dofs"])
    limits = JointLimits.from_arrays(space, a["limit_kinds"], a["limit_start"], a["limit_data"],
                                     meta.get("joint_limits_source", "data"))
    return IKModel(
        skeleton=meta["skeleton"],
        limb_name=meta["limb"],
        limb=limb,
        space=space,
        posture_map=PostureMap(a["weights"], a["graph_indptr"], a["graph_indices"], UPMParams(**meta["parameters"])),
        limits=limits,
        ranges=DofRanges(a["dof_lo"], a["dof_hi"], meta["dof_ranges_source"]),
        fk_table=FKTable(a["fk_positions"], a["fk_quaternions"], a["fk_orientations"]),
        workspace=Workspace(a["workspace_origin"], float(meta["workspace_cell"]), occupied),
        clips=tuple(ClipInfo(**c) for c in meta["clips"]),
        audit=meta["audit"],
        motion=_motion(limb, a),
        source=DataSource.from_dict(meta.get("source") or {}),
        density=_density(a, n),
        training_postures=_training_postures(space, a),
    )


def _check_postures(space, weights: np.ndarray, reference: np.ndarray) -> None:
    """Refuse neurons that are no postures (a checksum proves a file whole, not sane): a ball's
    quaternion of unit norm, a hinge's angles in [-180, 180], reference channels within a few
    turns."""
    for j in range(space.n_joints):
        a, b = int(space.coord_start[j]), int(space.coord_start[j + 1])
        block = weights[:, a:b]
        if space.kinds[j] == BALL:
            bad = np.abs(np.linalg.norm(block, axis=1) - 1.0) > 1e-6
        else:
            bad = np.any(np.abs(block) > 180.0 + 1e-9, axis=1)
        if bad.any():
            raise ModelFileError(f"neuron {int(np.argmax(bad))} holds no rotation for joint {j} (weights out of "
                                 "range for a posture)")
    if np.any(np.abs(reference) > 1440.0):
        raise ModelFileError("the reference posture's channels lie out of range")


def _motion(limb: Limb, a: dict[str, np.ndarray]) -> MotionRates | None:
    if "motion_joint_step" not in a:
        return None
    if a["motion_joint_step"].shape != (limb.n_joints,) or a["motion_steps"].shape != (2,):
        raise ModelFileError("array shapes do not match the limb")
    return MotionRates(a["motion_joint_step"], float(a["motion_steps"][0]), float(a["motion_steps"][1]))


def _density(a: dict[str, np.ndarray], neurons: int) -> np.ndarray | None:
    if "neuron_density" not in a:
        return None
    density = a["neuron_density"]
    if density.shape != (neurons,) or density.dtype.kind != "f" or np.any(density <= 0):
        raise ModelFileError("neuron_density must hold one positive number per neuron")
    return density.astype(np.float64)


def _training_postures(space, a: dict[str, np.ndarray]) -> np.ndarray | None:
    if "training_postures" not in a:
        return None
    postures = a["training_postures"]
    if postures.ndim != 2 or postures.shape[1] != space.size or postures.dtype.kind != "f":
        raise ModelFileError("training_postures must hold one row of posture coordinates per training frame")
    return postures
