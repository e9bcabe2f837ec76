"""The clips the viewer can play: a small list of BVH files named by ``IIK_VIEWER_CLIPS``.

``IIK_VIEWER_CLIPS`` is a list of BVH files or folders separated by the platform's path
separator (``:`` on Linux). A file is listed under its stem (``131_03``), a folder's ``*.bvh``
files (searched recursively) under their path inside it without the suffix (``cmu/131_03``).
Unset, the list is the project's development clips, ``../shared/mocap`` beside the project,
when that folder exists; set to the empty string, no clip is listed.

A clip is played against one model: the model's chain is looked up in the clip's skeleton, and
the clip's rotations are replayed on the model's bones (another actor's clip plays at the
model's size), giving the captured end-effector path (the targets to stream) and the captured
limb's positions per frame, both in limb space. Only listed names are served,
so a request can never name a path.

A library usually holds clips of several skeletons, and a model's chain is in only some of
them. :func:`clips_for` lists the clips that fit one model, by the rule playing applies (the
chain, with joints of the model's kinds). Only each file's hierarchy and first frame are
read for it (what that rule depends on), once per version of the file, and each clip's fit to
a model is kept, so listing again costs a stat per clip.
"""
from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass
from collections import OrderedDict
from pathlib import Path

from iik_core.bvh import BVHError, Motion, parse_bvh, read_bvh
from iik_core.skeleton import Limb

ENV = "IIK_VIEWER_CLIPS"
DEV_CLIPS = Path(__file__).resolve().parents[2].parent / "shared" / "mocap"
MAX_FRAMES = 20_000  # a clip is streamed to a browser: longer ones are refused, not truncated
SUFFIX = ".bvh"

log = logging.getLogger("iik.service")


class ClipError(ValueError):
    """A clip that cannot be played against the model asked for; the message names both."""


@dataclass(frozen=True)
class ClipLibrary:
    paths: dict[str, Path]  # name -> file, in listing order

    @classmethod
    def from_env(cls, environ: dict | None = None) -> "ClipLibrary":
        value = (os.environ if environ is None else environ).get(ENV)
        if value is None:
            entries = [DEV_CLIPS] if DEV_CLIPS.is_dir() else []
        else:
            entries = [Path(part) for part in value.split(os.pathsep) if part.strip()]
        return cls(_collect(entries))

    @property
    def names(self) -> list[str]:
        return list(self.paths)

    def path(self, name: str) -> Path | None:
        return self.paths.get(name)


def _collect(entries: list[Path]) -> dict[str, Path]:
    paths: dict[str, Path] = {}
    for entry in entries:
        if entry.is_dir():
            found = [(p.relative_to(entry).with_suffix("").as_posix(), p) for p in sorted(entry.rglob("*" + SUFFIX))]
        elif entry.is_file() and entry.suffix.lower() == SUFFIX:
            found = [(entry.stem, entry)]
        else:
            log.warning("%s: %s is neither a folder nor a %s file; ignored", ENV, entry, SUFFIX)
            continue
        for name, path in found:
            if name in paths:
                log.warning("%s: clip name %s is taken by %s; %s is not listed", ENV, name, paths[name], path)
            else:
                paths[name] = path
    return paths


def clip_answer(library: ClipLibrary, name: str, model_id: str, limb: Limb) -> dict:
    """The clip ``name`` played on ``limb``: frame time, targets and captured positions per frame."""
    path = library.path(name)
    if path is None:
        raise KeyError(name)
    try:
        stat = path.stat()
    except OSError as exc:
        raise ClipError(f"clip {name} cannot be read: {exc.strerror or exc}") from None
    # A replaced file is read again; an unchanged one comes from the cache.
    key = (name, model_id, stat.st_mtime_ns, stat.st_size)
    with _LOCK:
        answer = _CACHE.get(key)
    if answer is None:
        answer = _played(path, name, model_id, limb)
        with _LOCK:  # routes run in the thread pool
            _CACHE[key] = answer
            while len(_CACHE) > CACHED_ANSWERS:
                _CACHE.popitem(last=False)
    return answer


CACHED_ANSWERS = 16
_CACHE: OrderedDict = OrderedDict()
_LOCK = threading.Lock()


def _played(path: Path, name: str, model_id: str, limb: Limb) -> dict:
    try:
        motion = read_bvh(path)
        clip_limb = _clip_limb(motion, name, limb)
    except BVHError as err:
        raise ClipError(_cannot_drive(err, path, name, model_id)) from None
    if motion.n_frames > MAX_FRAMES:
        raise ClipError(f"clip {name} has {motion.n_frames} frames; the viewer plays at most {MAX_FRAMES}")
    positions = limb.replay(clip_limb, clip_limb.raw_dofs(motion))  # the clip's rotations on the model's bones
    return {
        "clip": name,
        "model": model_id,
        "frame_time": float(motion.frame_time),
        "frames": motion.n_frames,
        "targets": positions[:, -1, :].tolist(),
        "positions": positions.tolist(),
    }


def _clip_limb(motion: Motion, name: str, limb: Limb) -> Limb:
    """The model's chain in the clip's skeleton; a BVHError when the clip cannot drive it (its
    joints of another kind; other bone lengths and Euler orders are fine: rotations carry over)."""
    clip_limb = Limb.from_motion(motion, limb.joint_names, limb.end_effector)
    clip_limb.transfer_to(limb, f"clip {name}")
    return clip_limb


def _cannot_drive(err: BVHError, path: Path, name: str, model_id: str) -> str:
    # The core names the file by its path; users know the clip by its name.
    problem = str(err).replace(f"{path}: ", "").replace(str(path), name)
    return f"clip {name} cannot drive {model_id}: {problem}"


# --- which clips fit a model ------------------------------------------------------------------

def clips_for(library: ClipLibrary, model_id: str, limb: Limb) -> list[str]:
    """The names of the listed clips that can drive ``limb``, in listing order."""
    signature = _signature(limb)
    return [name for name, path in library.paths.items() if _fits(path, name, model_id, limb, signature)]


def _signature(limb: Limb) -> tuple:
    # What a fit depends on: a model file replaced under the same id is checked again.
    return (limb.joint_names, limb.channels, limb.end_effector, limb.offsets.tobytes(), limb.end_offset.tobytes())


def _version(path: Path) -> tuple[int, int] | None:
    try:
        stat = path.stat()
    except OSError:
        return None
    return stat.st_mtime_ns, stat.st_size


def _fits(path: Path, name: str, model_id: str, limb: Limb, signature: tuple) -> bool:
    version = _version(path)
    if version is None:
        return False  # gone since the list was made: playing it would fail too
    key = (path, model_id)
    with _LOCK:
        known = _FITS.get(key)
    if known is not None and known[0] == version and known[1] == signature:
        return known[2]
    head = _head(path, name, version)
    if head is None:
        fits = False
    else:
        try:
            _clip_limb(head, name, limb)
            fits = True
        except BVHError:
            fits = False
    with _LOCK:
        _FITS[key] = (version, signature, fits)
    return fits


def _head(path: Path, name: str, version: tuple[int, int]) -> Motion | None:
    """The clip's hierarchy and first frame (None when the file cannot be read as BVH)."""
    with _LOCK:
        known = _HEADS.get(path)
    if known is not None and known[0] == version:
        return known[1]
    try:
        head = _read_head(path)
    except (OSError, ValueError) as err:  # BVHError is a ValueError
        # Logged once per version of the file: the operator's list names a file no model can play.
        problem = str(err).replace(f"{path}: ", "").replace(str(path), name)
        log.warning("%s: clip %s (%s) cannot be read, so it is offered to no model: %s", ENV, name, path, problem)
        head = None
    with _LOCK:
        _HEADS[path] = (version, head)
    return head


def _read_head(path: Path) -> Motion:
    """Parse the text up to the first frame, with ``Frames`` set to 1: a clip's fit depends on its
    hierarchy and, for a chain joint with position channels, its first frame, never on the rest,
    which is most of a file. A file not laid out as expected is read whole."""
    lines: list[bytes] = []
    header: list[int] = []  # indexes of the MOTION, Frames, Frame Time and first data lines
    with open(path, "rb") as handle:
        for raw in handle:
            if header or raw.strip().upper() == b"MOTION":
                if raw.strip():
                    header.append(len(lines))
            lines.append(raw)
            if len(header) == 4:
                break
    frames_line = lines[header[1]].strip() if len(header) >= 2 else b""
    if len(header) < 3 or not frames_line.lower().startswith(b"frames"):
        return read_bvh(path)  # no MOTION section or an unusual one: the core reports it
    if len(header) == 3:  # no frame at all
        lines[header[1]] = b"Frames: 0\n"
    else:
        lines[header[1]] = b"Frames: 1\n"
    data = b"".join(lines)
    if b"\0" in data:
        return read_bvh(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    return parse_bvh(text, path=str(path))


_FITS: dict = {}   # (path, model id) -> (file version, model signature, fits)
_HEADS: dict = {}  # path -> (file version, the head's Motion or None)
