"""The clips the viewer can play: a small list of BVH files named by ``IIK_VIEWER_CLIPS``.

``IIK_VIEWER_CLIPS`` is a list of BVH files or folders separated by the platform's path
separator (``:`` on Linux). A file is listed under its stem (``131_03``), a folder's ``*.bvh``
files (searched recursively) under their path inside it without the suffix (``cmu/131_03``).
Unset, the list is the project's development clips, ``../shared/mocap`` beside the project,
when that folder exists; set to the empty string, no clip is listed.

A clip is played against one model: the model's chain is looked up in the clip's skeleton and
driven by the clip's channels, giving the captured end-effector path (the targets to stream)
and the captured limb's positions per frame, both in limb space. Only listed names are served,
so a request can never name a path.
"""
from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass
from collections import OrderedDict
from pathlib import Path

from iik_core.bvh import BVHError, read_bvh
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
        clip_limb = Limb.from_motion(motion, limb.joint_names, limb.end_effector)
        clip_limb.transfer_to(limb, f"clip {name}")
    except BVHError as err:
        # The core names the file by its path; users know the clip by its name.
        problem = str(err).replace(f"{path}: ", "").replace(str(path), name)
        raise ClipError(f"clip {name} cannot drive {model_id}: {problem}") from None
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
