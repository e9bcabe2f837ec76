"""The models the service answers for, loaded once at start-up.

Every ``*.iikm`` file under the models directory is tried. One that cannot be used (corrupt,
truncated, an unsupported version, a name that is not a valid ``SKELETON/LIMB`` id, a field
service/model_check.py refuses, a header the reader cannot take) is logged with its path and
the reason in one line and skipped; the others serve.

The numerical kernels are compiled on their first call (or read from numba's cache). With an
empty cache that takes about 30 s, nearly all of it for refinement and tracking; the plain
lookup takes about a second. So the warm-up is in two parts:

* at load, before the service accepts traffic: the plain solve and the plain batch (the map
  lookup), which also checks that each model answers a test target;
* then, on a background thread while the service already answers (:meth:`ModelRegistry.warm_up_in_background`),
  every other entry point in each of its forms, named by :data:`WARM_UP_STEPS`. A request
  that needs them waits until this is done, within its deadline, else is refused with 503
  ``warming`` (see service/warmup.py), so it never holds the event loop while the compiler
  runs; ``/readyz`` lists the steps still running.

:meth:`ModelRegistry.warm_up` does the second part at once (the image build fills its cache so).
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from iik_core.cli import MODEL_PART
from iik_core.model import IKModel
from iik_core.model_file import EXTENSION, ModelFileError, load_model
from iik_core.serialize import batch_to_dicts, model_detail, model_summary
from iik_core.solver import BatchSolution, Solver

from . import codec, metrics
from .model_check import ModelCheckError, check_model

log = logging.getLogger("iik.service")

# A target farther than this many limb lengths from the first joint gets a warning: it is most
# likely in world space or in other units, not a pose the limb could take.
FAR_FACTOR = 1.5


@dataclass(frozen=True)
class ModelEntry:
    id: str
    path: Path
    model: IKModel
    solver: Solver
    summary: dict
    detail_json: bytes  # the detail answer never changes: encoded once
    neuron_json: list[tuple] = field(repr=False, default_factory=list)
    far_squared: float = math.inf  # (FAR_FACTOR × limb length)², compared with a target's squared norm

    @property
    def limb(self):
        return self.model.limb

    @property
    def dof(self) -> int:
        return self.model.limb.dof

    def neuron_answer(self, neuron: int, error: float, reachable: bool) -> dict:
        """An unrefined Solution from the neuron's ready-encoded posture fields (same JSON as
        ``solution_to_dict``): answering costs no per-request list building or float formatting."""
        dofs, joints, positions, end_effector, orientation = self.neuron_json[neuron]
        return {"dofs": dofs, "joints": joints, "positions": positions, "end_effector": end_effector,
                "end_effector_orientation_wxyz": orientation, "error": error, "reachable": reachable,
                "neuron": neuron, "refined": False, "iterations": 0, "orientation_error_deg": None,
                "tracked": False}


@dataclass(frozen=True)
class Skipped:
    path: Path
    reason: str


class Warming:
    """The background warm-up's progress: the steps still to run, and who to tell when it ends.

    Written by the warm-up thread, read by ``/readyz`` and the application's gate; a lock keeps
    a callback from being registered just as the warm-up finishes (and then never called).
    """

    def __init__(self, steps: tuple[str, ...]) -> None:
        self._lock = threading.Lock()
        self._pending = list(steps)
        self._callbacks: list = []
        self.done = not steps
        self.started = False
        self.seconds: dict[str, float] = {}
        self.step_started: float | None = None  # time.monotonic() when the running step began
        self._opened: asyncio.Event | None = None  # set on the event loop when the warm-up ends

    def estimate(self) -> float:
        """Seconds the warm-up should still take: the reference durations of the steps still to
        run (:data:`WARM_UP_REFERENCE_SECONDS`), scaled by how this machine did on the steps
        done so far, less the time the running step has taken; 0 once it is over."""
        with self._lock:
            if self.done:
                return 0.0
            pending, done, step_started = list(self._pending), dict(self.seconds), self.step_started
        reference_done = sum(WARM_UP_REFERENCE_SECONDS.get(name, 5.0) for name in done)
        pace = sum(done.values()) / reference_done if reference_done else 1.0
        left = pace * sum(WARM_UP_REFERENCE_SECONDS.get(name, 5.0) for name in pending)
        if step_started is not None:
            left -= time.monotonic() - step_started
        return max(left, 1.0)

    async def wait(self, timeout: float) -> bool:
        """Wait (without holding the event loop) until the warm-up ends or ``timeout`` seconds
        pass; whether it has ended. Called on the event loop only."""
        if self.done:
            return True
        if self._opened is None:
            self._opened = asyncio.Event()
            self.when_done(_setter(asyncio.get_running_loop(), self._opened))
        try:
            await asyncio.wait_for(self._opened.wait(), timeout)
        except (asyncio.TimeoutError, TimeoutError):
            return self.done
        return True

    @property
    def pending(self) -> list[str]:
        """The steps not yet compiled, in the order they run."""
        with self._lock:
            return list(self._pending)

    def when_done(self, callback) -> None:
        """``callback()`` once the warm-up has ended: now if it has, else from the warm-up's thread."""
        with self._lock:
            if not self.done:
                self._callbacks.append(callback)
                return
        callback()

    def step_done(self, name: str, seconds: float) -> None:
        with self._lock:
            self._pending.remove(name)
            self.seconds[name] = seconds

    def finish(self) -> None:
        with self._lock:
            self.done, callbacks, self._callbacks = True, self._callbacks, []
            self._pending.clear()
        for callback in callbacks:
            callback()


@dataclass
class ModelRegistry:
    models_dir: Path
    entries: dict[str, ModelEntry] = field(default_factory=dict)
    skipped: list[Skipped] = field(default_factory=list)
    listing_json: bytes = b'{"models":[]}'
    warming: Warming = field(default_factory=lambda: Warming(()))

    @classmethod
    def load(cls, models_dir: str | Path, max_bytes: int | None = None, announce: bool = True) -> "ModelRegistry":
        """Load every model under ``models_dir`` (files of at most ``max_bytes``), warmed up for
        plain solves; ``announce`` logs one line per model. The other entry points are warmed
        by :meth:`warm_up` or :meth:`warm_up_in_background`."""
        registry = cls(Path(models_dir))
        started = time.perf_counter()
        for path in _model_files(Path(models_dir)):
            registry._add(path, max_bytes)
        registry.listing_json = codec.dumps({"models": [e.summary for e in registry.entries.values()]})
        if registry.entries:
            registry.warming = Warming(tuple(WARM_UP_STEPS))
        registry._report(time.perf_counter() - started, announce)
        return registry

    def warm_up(self) -> None:
        """Compile every remaining entry point of every model now (once; later calls return at once)."""
        warming = self.warming
        with _WARM_UP_LOCK:
            if warming.started or warming.done:
                return
            warming.started = True
        started = time.perf_counter()
        try:
            for name, calls in WARM_UP_STEPS.items():
                step_started = time.perf_counter()
                warming.step_started = time.monotonic()
                for entry in self.entries.values():
                    _warm_step(entry, name, calls)
                seconds = time.perf_counter() - step_started
                warming.step_done(name, seconds)
                log.info("warm-up: %s ready in %.1f s%s", name, seconds, _still(warming.pending))
        finally:
            warming.finish()  # whatever happened: a request waiting for the warm-up must not wait forever
        if self.entries:
            steps = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in warming.seconds.items())
            log.info("warm-up done: every entry point of %d model(s) ready in %.1f s (%s)",
                     len(self.entries), time.perf_counter() - started, steps)

    def warm_up_in_background(self) -> threading.Thread | None:
        """:meth:`warm_up` on a daemon thread (at a lower priority, like the heavy work), so the
        service answers meanwhile; None when there is nothing to warm."""
        if self.warming.done or self.warming.started:
            return None
        thread = threading.Thread(target=self._warm_up_lowered, name="iik-warm-up", daemon=True)
        thread.start()
        return thread

    def _warm_up_lowered(self) -> None:
        try:  # on Linux a thread has its own nice value, set through its thread id
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WARM_UP_NICE)
        except (AttributeError, OSError):
            pass
        self.warm_up()

    def get(self, model_id: str) -> ModelEntry | None:
        return self.entries.get(model_id)

    @property
    def ids(self) -> list[str]:
        return list(self.entries)

    def _add(self, path: Path, max_bytes: int | None) -> None:
        model_id, problem = _id_of(self.models_dir, path)
        if problem:
            self._skip(path, problem)
            return
        try:
            model = load_model(path, max_bytes)
            check_model(model)
        except ModelFileError as err:
            # The message already starts with the path.
            self._skip(path, str(err).removeprefix(f"{path}: "))
            return
        except ModelCheckError as err:
            self._skip(path, str(err))
            return
        except (RecursionError, MemoryError, ArithmeticError, AttributeError, LookupError, TypeError,
                ValueError) as err:
            # A file crafted past the reader's own checks (a header nested 100,000 deep, arrays
            # of another type): skipped like any other, never the end of the whole server.
            self._skip(path, f"unreadable model contents ({type(err).__name__}: {str(err)[:200]})")
            return
        if model.model_id != model_id:
            self._skip(path, f"the file holds model {model.model_id}, not {model_id} as its path says")
            return
        solver = Solver(model)
        try:
            _warm_plain(solver, _Probe.of(solver))
        except (ValueError, ArithmeticError) as err:
            self._skip(path, f"the model does not answer a test target ({err})")
            return
        self.entries[model_id] = ModelEntry(
            model_id, path, model, solver, model_summary(model), codec.dumps(model_detail(model)),
            _encoded_neurons(model), (FAR_FACTOR * model.limb.limb_length) ** 2,
        )

    def _skip(self, path: Path, reason: str) -> None:
        self.skipped.append(Skipped(path, reason))
        metrics.MODEL_LOAD_FAILURES.inc()
        log.warning("skipped model file %s: %s", path, reason)

    def _report(self, seconds: float, announce: bool) -> None:
        if announce:
            for entry in self.entries.values():
                s = entry.summary
                log.info("loaded model %s: %d DOF, %d neurons, limb length %.4g (%s)",
                         entry.id, s["dof"], s["neurons"], s["limb_length"], entry.path)
        warming = self.warming.pending
        log.info("%d model(s) ready from %s in %.1f s, %d file(s) skipped%s", len(self.entries), self.models_dir,
                 seconds, len(self.skipped), f"; plain solves warm, warming {', '.join(warming)}" if warming else "")
        if not self.entries:
            log.warning("no model could be loaded from %s: the service will list none (serve another directory "
                        "with --models-dir DIR or IIK_MODELS_DIR)", self.models_dir)


def _model_files(models_dir: Path) -> list[Path]:
    """Every ``*.iikm`` under ``models_dir``, sorted; a folder that cannot be listed is
    logged (its models would otherwise be missing without a word)."""

    def unreadable(err: OSError) -> None:
        where = err.filename or models_dir
        # Counted once: how many model files the folder holds cannot be known without reading it.
        metrics.MODEL_LOAD_FAILURES.inc()
        log.warning("cannot read the folder %s: %s; the models in it are not served", where, err.strerror or err)

    found = []
    for folder, _, names in os.walk(models_dir, onerror=unreadable):
        found += [Path(folder) / name for name in names if name.endswith(EXTENSION)]
    return sorted(found)


def _id_of(models_dir: Path, path: Path) -> tuple[str, str | None]:
    """The model id a file's place promises (``DIR/SKELETON/LIMB.iikm``), or why it has none."""
    relative = path.relative_to(models_dir)
    if len(relative.parts) != 2:
        return "", f"not at SKELETON/LIMB{EXTENSION} under the models directory"
    skeleton, limb = relative.parts[0], relative.name[: -len(EXTENSION)]
    if not (MODEL_PART.match(skeleton) and MODEL_PART.match(limb)):
        return "", f"{skeleton}/{limb} is not a valid model id (each part must match [a-z0-9_-]{{1,64}})"
    return f"{skeleton}/{limb}", None


def _encoded_neurons(model: IKModel) -> list[tuple]:
    """Per neuron, its Solution's posture fields as pre-encoded JSON fragments."""
    table, dofs = model.fk_table, model.neuron_dofs
    n = len(dofs)
    every = BatchSolution(
        dofs=dofs, positions=table.positions, quaternions=table.quaternions, errors=np.zeros(n),
        reachable=np.zeros(n, dtype=bool), neurons=np.arange(n), refined=False,
        iterations=np.zeros(n, dtype=np.int64), orientations=table.orientations,
        orientation_errors=np.full(n, np.nan), tracked=False,
    )
    keys = ("dofs", "joints", "positions", "end_effector", "end_effector_orientation_wxyz")
    return [tuple(codec.fragment(row[key]) for key in keys) for row in batch_to_dicts(model.limb, every)]


@dataclass(frozen=True)
class _Probe:
    """Test inputs for one model, from its own FK table: a target it reaches, one just off it,
    the two as a batch, an orientation and hint it can meet, and a posture to start from."""
    reachable: np.ndarray
    near: np.ndarray
    targets: np.ndarray
    orientation: np.ndarray
    hint: np.ndarray
    start: np.ndarray

    @classmethod
    def of(cls, solver: Solver) -> "_Probe":
        table = solver.model.fk_table
        reachable = table.end_effectors[0]
        targets = np.vstack([reachable, reachable + 0.01 * solver.limb.limb_length])
        return cls(reachable, targets[1], targets, table.orientations[0], table.positions[0, 1],
                   solver.model.neuron_dofs[0])

    @property
    def six_dof(self) -> dict:
        return {"orientation": self.orientation, "hint": self.hint}


def _warm_plain(s: Solver, p: _Probe) -> None:
    """What a plain solve and a plain batch run (the map lookup): compiled before serving."""
    s.solve(p.reachable)
    s.solve_batch(p.targets)


def _warm_refine(s: Solver, p: _Probe) -> None:
    s.solve(p.near, refine=True)
    s.refine(p.near, p.start)
    s.solve_batch(p.targets, refine=True)


def _warm_six_dof(s: Solver, p: _Probe) -> None:
    s.solve(p.near, refine=True, **p.six_dof)
    s.refine(p.near, p.start, **p.six_dof)
    s.solve_batch(p.targets, refine=True, orientations=[p.orientation, None], hints=[None, p.hint])


def _warm_tracking(s: Solver, p: _Probe) -> None:
    s.solve(p.near, previous=p.start)
    s.solve(p.near, previous=p.start, **p.six_dof)
    s.solve_batch(p.targets, sequence=True)
    s.solve_batch(p.targets, sequence=True, previous=p.start, orientations=[p.orientation, p.orientation])


def _warm_candidates(s: Solver, p: _Probe) -> None:
    s.candidates(p.reachable)
    s.candidates(p.reachable, **p.six_dof)


# The background warm-up, in order (refinement first: tracking and 6-DOF reuse most of its
# kernels). With an empty cache, measured on 2 busy cores: refine 27 s, 6-DOF 13 s, tracking 25 s,
# candidates 2 s; the first model compiles, the others reuse its kernels (milliseconds each).
WARM_UP_STEPS = {"refine": _warm_refine, "6-DOF": _warm_six_dof, "tracking": _warm_tracking,
                 "candidates": _warm_candidates}
# The same steps' durations measured with an empty cache on 2 cores (above): what a request
# that arrives during the warm-up is told to expect (scaled by this machine's pace so far).
WARM_UP_REFERENCE_SECONDS = {"refine": 27.0, "6-DOF": 13.0, "tracking": 25.0, "candidates": 2.0}
WARM_UP_NICE = 10  # as the heavy-work threads: the event loop gets the cores first
_WARM_UP_LOCK = threading.Lock()


def _warm_step(entry: ModelEntry, name: str, calls) -> None:
    """One step for one model; a failure is logged and the warm-up goes on (the model's plain
    solves were checked at load; a request of this kind would meet the same error)."""
    try:
        calls(entry.solver, _Probe.of(entry.solver))
    except (ValueError, ArithmeticError) as err:
        log.warning("warm-up: model %s does not answer its %s test target (%s)", entry.id, name, err)
    except Exception:  # a bug: logged with its traceback, the other steps still run
        log.exception("warm-up: model %s failed its %s step", entry.id, name)


def _setter(loop: asyncio.AbstractEventLoop, event: asyncio.Event):
    """A callback for the warm-up's thread that sets ``event`` on its event loop."""
    def open_gate() -> None:
        try:
            loop.call_soon_threadsafe(event.set)
        except RuntimeError:  # the loop has closed: the server stopped during the warm-up
            pass

    return open_gate


def _still(pending: list[str]) -> str:
    return f"; still warming {', '.join(pending)}" if pending else ""
