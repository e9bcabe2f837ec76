"""The models the service answers for: loaded from the models folders at start-up, and again
whenever their files change, without a restart.

The models folders are searched in order (:mod:`iik_core.folders`): every ``SKELETON/LIMB.iikm``
file is tried, the first folder winning on equal model ids. A file that cannot be used (corrupt,
truncated, an unsupported version, a name that is not a valid ``SKELETON/LIMB`` id, a field
service/model_check.py refuses, a header the reader cannot take) is logged with its path and the
reason, once, and skipped; the others serve.

**Reload** (:meth:`ModelRegistry.reload`, driven by service/reload.py: watching the folders,
SIGHUP, ``POST /v1/admin/reload``) looks at the folders again and loads only what changed: a new
file is added, a changed one replaces its model, a model whose files are all gone is removed.
The new set of models is published by swapping one dictionary, so a request already holding
its :class:`ModelEntry` finishes on the model it started with, and the old model is freed when
the last such request is done. A new file that cannot be used is skipped with one log line and
the model it would have replaced goes on serving. Each load has its own :attr:`ModelEntry.generation`,
so a stream's track notices that its model was replaced (service/tracks.py). Whoever must follow
the set of models (the OpenAPI document, worker pools) registers with
:meth:`ModelRegistry.when_models_change`.

The numerical kernels are compiled on their first call (or read from numba's cache, which
``iik compile`` fills ahead). The warm-up is in two parts (see service/warmup.py):

* at load, before the service accepts traffic: the plain solve and the plain batch (the map
  lookup), which also checks that each model answers a test target;
* then, on a background thread while the service already answers (:meth:`ModelRegistry.warm_up_in_background`),
  every other entry point of iik_core/entry_points.py. A request waits only for the entry
  points it needs, within its deadline, else is refused with 503 ``warming``; ``/readyz``
  lists those still compiling.

:meth:`ModelRegistry.warm_up` does the second part at once (the image build fills its cache so).
The kernels are shared by every model, so a model added by a reload needs only its plain check.
"""
from __future__ import annotations

import hashlib
import itertools
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path


from iik_core import folders as model_folders
from iik_core.model import IKModel
from iik_core.model_file import ModelFileError, load_model
from iik_core.serialize import limb_space, model_detail, model_summary
from iik_core.solver import Solver

from . import codec, metrics, process, warmup
from .model_check import ModelCheckError, check_model
from .target_warnings import far_squared

log = logging.getLogger("iik.service")

# Each load of a model file, in this process, gets the next number: an entry's generation.
_GENERATIONS = itertools.count(1)


def file_signature(path: Path) -> tuple | None:
    """What tells that a file changed without reading it (device, inode, size, modification
    time in ns); None when it is gone."""
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino, info.st_size, info.st_mtime_ns


@dataclass(frozen=True)
class ModelEntry:
    id: str
    path: Path
    model: IKModel
    solver: Solver
    summary: dict
    detail_json: bytes  # the detail answer never changes: encoded once
    far_squared: float = math.inf  # (target_warnings.FAR_FACTOR × limb length)², compared with a target's squared norm
    folder: Path | None = None  # the models folder the file is in, as configured
    sha256: str = ""  # of the whole file, as ``sha256sum`` prints it
    loaded_at: float = 0.0  # time.time() of the load
    generation: int = 0  # unique to this load in this process: a replaced model has a new one
    signature: tuple | None = field(repr=False, default=None)  # the file's, when loaded (file_signature)
    space_json: bytes = field(repr=False, default=b"")

    @property
    def limb(self):
        return self.model.limb

    @property
    def dof(self) -> int:
        return self.model.limb.dof


@dataclass(frozen=True)
class Skipped:
    path: Path
    reason: str


@dataclass(frozen=True)
class ModelChanges:
    """What one reload changed: model ids added, replaced (a new file, or another folder's) and
    removed; and every file not served as the folders are now, for failing to load or for its
    name or place (each is logged once, when first found so)."""
    added: tuple[str, ...] = ()
    replaced: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()
    skipped: tuple[Skipped, ...] = ()

    @property
    def changed(self) -> bool:
        return bool(self.added or self.replaced or self.removed)

    def describe(self) -> str:
        def ids(what: tuple[str, ...]) -> str:
            return f" ({', '.join(what)})" if what else ""

        return (f"{len(self.added)} added{ids(self.added)}, {len(self.replaced)} replaced{ids(self.replaced)}, "
                f"{len(self.removed)} removed{ids(self.removed)}, {len(self.skipped)} file(s) skipped")

    def as_json(self) -> dict:
        return {"added": list(self.added), "replaced": list(self.replaced), "removed": list(self.removed),
                "skipped": [{"path": str(s.path), "reason": s.reason} for s in self.skipped]}


class Unusable(Exception):
    """A model file that cannot be served; the message is the reason (the path is logged beside it)."""


class Changing(Exception):
    """A model file that changed while it was read: looked at again on the next reload."""


@dataclass
class ModelRegistry:
    """The models served, from ``folders`` (a path, or several in order)."""

    folders: tuple[Path, ...]
    entries: dict[str, ModelEntry] = field(default_factory=dict)
    skipped: list[Skipped] = field(default_factory=list)
    listing_json: bytes = b'{"models":[]}'
    warming: warmup.Warming = field(default_factory=warmup.Warming)
    max_bytes: int | None = None
    shadowed: list[tuple[Path, Path]] = field(default_factory=list)  # (a file not served, the one served instead)
    _callbacks: list = field(default_factory=list, repr=False)
    # Files that failed as they are now (path -> (signature, reason)): not tried again until they change.
    _failed: dict = field(default_factory=dict, repr=False)
    # Files seen failing on a watch look, not yet reported (path -> signature): see reload(patient=True).
    _pending: dict = field(default_factory=dict, repr=False)
    _reported: set = field(default_factory=set, repr=False)  # misplaced files and unreadable folders logged once
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        given = self.folders
        self.folders = (Path(given),) if isinstance(given, (str, Path)) else tuple(Path(f) for f in given)

    @property
    def models_dir(self) -> Path:
        """The first models folder (where a single folder was once all there was)."""
        return self.folders[0]

    @classmethod
    def load(cls, folders: str | Path | Iterable[str | Path], max_bytes: int | None = None,
             announce: bool = True) -> "ModelRegistry":
        """Load every model of ``folders`` (files of at most ``max_bytes``), warmed up for plain
        solves; ``announce`` logs one line per model. The other entry points are warmed by
        :meth:`warm_up` or :meth:`warm_up_in_background`."""
        registry = cls(folders, max_bytes=max_bytes)
        started = time.perf_counter()
        changes = registry._sync(patient=False, quiet=True)
        registry.skipped = list(changes.skipped)
        if registry.entries:
            registry.warming = warmup.Warming(warmup.BACKGROUND)
        registry._report(time.perf_counter() - started, announce)
        return registry

    def reload(self, why: str = "reload", patient: bool = False) -> ModelChanges:
        """Look at the folders again and serve what they hold now (see the module's notes).

        ``patient`` (a watch's periodic look): a file that fails to load is reported only once it
        has stayed the same for one more look, so that a file still being copied is not logged
        as broken; the model it would replace serves meanwhile. An explicit reload (SIGHUP, the
        admin route) reports it at once. Logs one line per change, and for an explicit reload one
        ``reload done`` line; returns what changed."""
        started = time.perf_counter()
        changes = self._sync(patient=patient, quiet=False)
        if changes.changed or not patient:
            log.info("reload done (%s) in %.2f s: %s; %d model(s) serve", why, time.perf_counter() - started,
                     changes.describe(), len(self.entries))
        return changes

    def when_models_change(self, callback: Callable[["ModelRegistry", ModelChanges], None]) -> None:
        """``callback(registry, changes)`` after every reload that added, replaced or removed a
        model, on the reloading thread, once the new set of models serves."""
        self._callbacks.append(callback)

    def get(self, model_id: str) -> ModelEntry | None:
        return self.entries.get(model_id)

    @property
    def ids(self) -> list[str]:
        return list(self.entries)

    # --- one look at the folders --------------------------------------------------------------

    def _sync(self, patient: bool, quiet: bool) -> ModelChanges:
        with self._lock:
            resolution = model_folders.resolve(self.folders, self._unreadable)
            skipped = self._misplaced(resolution.misplaced)
            old = self.entries
            new: dict[str, ModelEntry] = {}
            for model_id in sorted(resolution.candidates):
                entry = self._entry_for(resolution.candidates[model_id], old.get(model_id), patient, skipped)
                if entry is not None:
                    new[model_id] = entry
            self._forget_files({f.path for files in resolution.candidates.values() for f in files})
            self.shadowed = _shadowed(resolution.candidates, new)
            changes = ModelChanges(
                added=tuple(i for i in new if i not in old),
                replaced=tuple(i for i in new if i in old and new[i] is not old[i]),
                removed=tuple(i for i in old if i not in new), skipped=tuple(skipped))
            if changes.changed or not old:
                self._publish(new)
            if not quiet:
                self._log_changes(changes, old)
        if changes.changed and not quiet:
            self._start_warm_up_if_new()
            self._tell(changes)
        return changes

    def _entry_for(self, files: list, current: ModelEntry | None, patient: bool,
                   skipped: list[Skipped]) -> ModelEntry | None:
        """The entry to serve for one model id, from its files in folder order: the current one
        while its file is unchanged, else the first file that loads. A file that does not load
        leaves the current entry serving (the old model keeps serving)."""
        for found in files:
            signature = file_signature(found.path)
            if current is not None and current.path == found.path and current.signature == signature:
                return current
            failed = self._failed.get(found.path)
            if failed is not None and failed[0] == signature:  # reported already: still not served
                skipped.append(Skipped(found.path, failed[1]))
                if current is not None:
                    return current
                continue
            try:
                return self._load_entry(found, signature)
            except Changing:
                if current is not None:
                    return current
                continue
            except Unusable as err:
                if patient and self._pending.get(found.path) != signature:
                    self._pending[found.path] = signature  # maybe still being written: look again first
                else:
                    self._pending.pop(found.path, None)
                    self._failed[found.path] = (signature, str(err))
                    skipped.append(self._skip(found.path, str(err), current))
                if current is not None:
                    return current
        return None

    def _load_entry(self, found, signature: tuple | None) -> ModelEntry:
        """A served entry for ``found``'s file; raises Unusable (and why) or Changing."""
        path = found.path
        try:
            model = load_model(path, self.max_bytes)
            check_model(model)
            digest = _sha256(path)
        except ModelFileError as err:
            raise Unusable(str(err).removeprefix(f"{path}: ")) from None
        except ModelCheckError as err:
            raise Unusable(str(err)) from None
        except OSError as err:
            raise Unusable(f"cannot read ({err.strerror or err})") from None
        except (RecursionError, MemoryError, ArithmeticError, AttributeError, LookupError, TypeError,
                ValueError) as err:
            # A file crafted past the reader's own checks (a header nested 100,000 deep, arrays of
            # another type): skipped like any other, never the end of the whole server.
            raise Unusable(f"unreadable model contents ({type(err).__name__}: {str(err)[:200]})") from None
        if file_signature(path) != signature:
            raise Changing()
        if model.model_id != found.model_id:
            raise Unusable(f"the file holds model {model.model_id}, not {found.model_id} as its path says")
        solver = Solver(model)
        try:
            warmup.compile_plain(solver)
        except (ValueError, ArithmeticError) as err:
            raise Unusable(f"the model does not answer a test target ({err})") from None
        loaded_at = time.time()
        served = {"folder": str(found.folder), "sha256": digest, "loaded_at": _utc(loaded_at)}
        summary = {**model_summary(model), **served}
        return ModelEntry(
            found.model_id, path, model, solver, summary, codec.dumps({**summary, **model_detail(model)}),
            far_squared(model.limb.limb_length), found.folder, digest, loaded_at,
            next(_GENERATIONS), signature, codec.dumps(limb_space(model)),
        )

    def _publish(self, entries: dict[str, ModelEntry]) -> None:
        # One assignment each: a reader sees the old set or the new one, never a mix of one dict.
        self.listing_json = codec.dumps({"models": [e.summary for e in entries.values()]})
        self.entries = entries
        metrics.MODELS_LOADED.set(len(entries))

    def _forget_files(self, present: set) -> None:
        """Drop what is remembered of files no longer there (a file put back is tried afresh)."""
        for table in (self._failed, self._pending):
            for path in [p for p in table if p not in present]:
                del table[path]

    def _misplaced(self, misplaced) -> list[Skipped]:
        """Skipped entries for files that name no model; each is logged once while it stays."""
        out = []
        for bad in misplaced:
            key = ("misplaced", bad.path, bad.reason)
            if key in self._reported:
                out.append(Skipped(bad.path, bad.reason))
            else:
                self._reported.add(key)
                out.append(self._skip(bad.path, bad.reason, None))
        present = {("misplaced", bad.path, bad.reason) for bad in misplaced}
        self._reported = {k for k in self._reported if k[0] != "misplaced" or k in present}
        return out

    def _unreadable(self, err: OSError) -> None:
        where = err.filename or self.folders[0]
        key = ("folder", str(where))
        if key in self._reported:
            return
        self._reported.add(key)
        # Counted once: how many model files the folder holds cannot be known without reading it.
        metrics.MODEL_LOAD_FAILURES.inc()
        log.warning("cannot read the folder %s: %s; the models in it are not served", where, err.strerror or err)

    def _skip(self, path: Path, reason: str, current: ModelEntry | None) -> Skipped:
        metrics.MODEL_LOAD_FAILURES.inc()
        keeps = ""
        if current is not None:
            keeps = f"; {current.id} goes on serving its file as loaded at {_utc(current.loaded_at)} ({current.path})"
        log.warning("skipped model file %s: %s%s", path, reason, keeps)
        return Skipped(path, reason)

    def _log_changes(self, changes: ModelChanges, old: dict[str, ModelEntry]) -> None:
        for model_id in changes.added:
            log.info("model %s added: %s", model_id, _described(self.entries[model_id]))
        for model_id in changes.replaced:
            before = old[model_id]
            log.info("model %s replaced: %s; was sha256 %s from %s", model_id, _described(self.entries[model_id]),
                     before.sha256[:12], before.path)
        for model_id in changes.removed:
            log.info("model %s removed: no file for it in %s any more", model_id, model_folders.join(self.folders))

    def _tell(self, changes: ModelChanges) -> None:
        for callback in list(self._callbacks):
            try:
                callback(self, changes)
            except Exception:  # a bug in a listener: logged, the others are still told
                log.exception("a listener of model changes failed")

    def _start_warm_up_if_new(self) -> None:
        """A registry that started with no model never warmed up: its first models do it now."""
        if self.entries and self.warming.done and not self.warming.started and not self.warming.seconds:
            self.warming = warmup.Warming(warmup.BACKGROUND)
            if self.warm_up_in_background():
                process.skip_finalization_while(lambda: not self.warming.done)

    # --- the background warm-up -------------------------------------------------------------

    def warm_up(self) -> None:
        """Compile every remaining entry point of every model now (once; later calls return at once)."""
        warmup.run(self)

    def warm_up_in_background(self) -> threading.Thread | None:
        """:meth:`warm_up` on a daemon thread (at a lower priority, like the heavy work), so the
        service answers meanwhile; None when there is nothing to warm."""
        return warmup.start_in_background(self)

    def _report(self, seconds: float, announce: bool) -> None:
        if announce:
            for entry in self.entries.values():
                log.info("loaded model %s: %s", entry.id, _described(entry))
        for other, winner in self.shadowed:
            log.info("model file %s is shadowed by %s (the first models folder wins on equal ids)", other, winner)
        where = model_folders.join(self.folders)
        warming = self.warming.pending
        log.info("%d model(s) ready from %s in %.1f s, %d file(s) skipped%s", len(self.entries), where,
                 seconds, len(self.skipped), f"; plain solves warm, warming {', '.join(warming)}" if warming else "")
        if not self.entries:
            log.warning("no model could be loaded from %s: the service will list none until model files appear "
                        "there (serve another folder with --models-dir DIR or IIK_MODELS_DIR)", where)


def _shadowed(candidates: dict, served: dict[str, ModelEntry]) -> list[tuple[Path, Path]]:
    """``(file, the file served instead)`` for the files after the served one of their id (those
    before it failed to load, and were logged so)."""
    out = []
    for model_id, files in candidates.items():
        entry = served.get(model_id)
        paths = [f.path for f in files]
        if entry is not None and entry.path in paths:
            out += [(path, entry.path) for path in paths[paths.index(entry.path) + 1:]]
    return out


def _described(entry: ModelEntry) -> str:
    s = entry.summary
    return (f"{s['dof']} DOF, {s['neurons']} neurons, limb length {s['limb_length']:.4g}, sha256 "
            f"{entry.sha256[:12]} ({entry.path})")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _utc(seconds: float) -> str:
    return datetime.fromtimestamp(seconds, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


