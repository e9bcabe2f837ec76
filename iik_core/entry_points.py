"""The solver's entry points, each with the calls that compile its kernels: one table for
``iik compile`` and the service's warm-up.

numba compiles a kernel on its first call with each new combination of argument types (an
orientation given or ``None`` is two combinations), then keeps it in its cache: next to the
installed ``iik_core``, or in ``$NUMBA_CACHE_DIR``. With an empty cache the first answers of
each kind take tens of seconds; later processes load the kernels in milliseconds.

:data:`ENTRY_POINTS` names each kind of answer and calls the :class:`~iik_core.solver.Solver`'s
public methods in every form that kind of request takes (single, batch, tracked, with and
without its options), on test inputs from the model itself (:class:`Probe`). Calling public
methods, not kernels, is the point: whatever kernels a method reaches, today's or a future
version's, are compiled by calling it. A new form of a method (a new option that changes the
types its kernels see) is added here, as a call in the entry point its requests belong to.

* :func:`compile_entry_point` runs one entry point for one solver;
* ``iik compile`` (:func:`register`) runs them all for every model of a models directory, so
  that a new install pays the compiling once, at set-up, instead of on its first requests;
* the service (service/warmup.py) compiles ``plain`` before it serves and the others on a
  background thread, and holds each request only for the entry points it needs.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .limits import excess
from .solver import Solver


@dataclass(frozen=True)
class Probe:
    """Test inputs for one model, from its own FK table: a target it reaches, one just off it,
    the two as a batch, an orientation and a hint it can meet, and a posture to start from."""
    reachable: np.ndarray
    near: np.ndarray
    targets: np.ndarray
    orientation: np.ndarray
    hint: np.ndarray
    start: np.ndarray

    @classmethod
    def of(cls, solver: Solver) -> "Probe":
        table = solver.model.fk_table
        reachable = table.end_effectors[0]
        targets = np.vstack([reachable, reachable + 0.01 * solver.limb.limb_length])
        return cls(reachable, targets[1], targets, table.orientations[0], table.positions[0, 1],
                   solver.model.neuron_dofs[0])


def _plain(s: Solver, p: Probe) -> None:
    """The map lookup: a plain solve and a plain batch."""
    s.solve(p.reachable)
    s.solve_batch(p.targets)


def _refine(s: Solver, p: Probe) -> None:
    s.solve(p.near, refine=True)
    s.refine(p.near, p.start)
    s.solve_batch(p.targets, refine=True)
    s.solve(p.near, refine=True, limits="strict")
    # Soft limits' last step (a refinement without the regions, and the excess beyond them) runs
    # only where the regions keep an answer from its target: compiled here, not on that request.
    excess(s.coords_of(p.start), *s.space.layout, *s.model.limits.arrays, np.empty(s.limb.n_joints))


def _six_dof(s: Solver, p: Probe) -> None:
    s.solve(p.near, orientation=p.orientation)
    s.solve(p.near, refine=True, orientation=p.orientation)
    s.refine(p.near, p.start, orientation=p.orientation)
    s.solve_batch(p.targets, refine=True, orientations=[p.orientation, None])


def _hints(s: Solver, p: Probe) -> None:
    s.solve(p.near, hint=p.hint)
    s.solve(p.near, orientation=p.orientation, hint=p.hint)
    s.solve(p.near, refine=True, hint=p.hint)
    s.solve(p.near, refine=True, orientation=p.orientation, hint=p.hint)
    s.refine(p.near, p.start, hint=p.hint)
    s.refine(p.near, p.start, orientation=p.orientation, hint=p.hint)
    s.solve_batch(p.targets, refine=True, hints=[p.hint, None])


def _tracking(s: Solver, p: Probe) -> None:
    s.solve(p.near, previous=p.start)
    s.track(p.near, p.start)
    s.solve_batch(p.targets, sequence=True)
    s.solve_batch(p.targets, sequence=True, previous=p.start)


def _tracking_goals(s: Solver, p: Probe) -> None:
    s.solve(p.near, previous=p.start, orientation=p.orientation)
    s.solve(p.near, previous=p.start, hint=p.hint)
    s.solve(p.near, previous=p.start, orientation=p.orientation, hint=p.hint)
    s.solve_batch(p.targets, sequence=True, previous=p.start, orientations=[p.orientation, p.orientation])


def _candidates(s: Solver, p: Probe) -> None:
    s.candidates(p.reachable)
    s.candidates(p.reachable, orientation=p.orientation)
    s.candidates(p.reachable, hint=p.hint)


@dataclass(frozen=True)
class EntryPoint:
    """One kind of answer: its name (as ``/readyz`` and a ``warming`` answer say it), the calls
    that compile it, and the seconds it took with an empty cache on the reference machine (2
    busy cores): what a caller is told to expect, scaled by how its machine does."""
    name: str
    calls: Callable[[Solver, Probe], None]
    reference_seconds: float


# In the order they are compiled: ``plain`` first (a service compiles it before serving), then
# what the most frequent first requests need (a refined solve, a tracked stream). The kernels
# they share are compiled once, by the first entry point reaching them.
ENTRY_POINTS: tuple[EntryPoint, ...] = (
    EntryPoint("plain", _plain, 10.0),
    EntryPoint("refine", _refine, 27.0),
    EntryPoint("tracking", _tracking, 25.0),
    EntryPoint("6-DOF", _six_dof, 13.0),
    EntryPoint("hints", _hints, 13.0),
    EntryPoint("tracked 6-DOF", _tracking_goals, 10.0),
    EntryPoint("candidates", _candidates, 2.0),
)
BY_NAME = {point.name: point for point in ENTRY_POINTS}


def compile_entry_point(solver: Solver, name: str) -> None:
    """Run entry point ``name``'s calls on ``solver``: its kernels are compiled (or loaded from
    the cache) once this returns. Raises what the solver raises."""
    BY_NAME[name].calls(solver, Probe.of(solver))


# --- iik compile ---------------------------------------------------------------------------------

def register(subparsers) -> None:
    """``iik compile`` (joins ``iik`` through the ``iik.commands`` entry point)."""
    from .cli import add_models_dir

    p = subparsers.add_parser(
        "compile", help="compile the numerical kernels ahead of use (once per install)",
        description="Compile every entry point's numerical kernels into numba's cache, with the models of the "
                    "models directory, so that the first requests of `iik serve` and the first solves of the "
                    "library do not wait for the compiler. Run once after installing (the README's set-up "
                    "does); later runs load the cache and take seconds.",
    )
    add_models_dir(p)
    p.set_defaults(handler=_compile_command)


def _compile_command(args: argparse.Namespace) -> int:
    from .cli import UsageError, models_dir_of, where
    from .model_file import EXTENSION, ModelFileError, load_model

    models_dir = models_dir_of(args)
    paths = sorted(Path(models_dir).rglob(f"*{EXTENSION}")) if Path(models_dir).is_dir() else []
    if not paths:
        raise UsageError(f"no model file (*{EXTENSION}) under {where(models_dir, args)}")
    started = time.perf_counter()
    solvers = []
    for path in paths:
        try:
            solvers.append(Solver(load_model(path)))
        except ModelFileError as err:
            print(f"iik compile: skipped {err}", file=sys.stderr)
    if not solvers:
        raise UsageError(f"none of the {len(paths)} model file(s) under {models_dir} could be read")
    print(f"compiling the kernels of {len(ENTRY_POINTS)} entry points with {len(solvers)} model(s) from "
          f"{models_dir}; cache: {cache_location()}", flush=True)
    for point in ENTRY_POINTS:
        step = time.perf_counter()
        for solver in solvers:
            compile_entry_point(solver, point.name)
        print(f"  {point.name}: {time.perf_counter() - step:.1f} s", flush=True)
    print(f"done in {time.perf_counter() - started:.1f} s", flush=True)
    return 0


def cache_location() -> str:
    """Where numba keeps the compiled kernels for this install."""
    configured = os.environ.get("NUMBA_CACHE_DIR", "").strip()
    if configured:
        return configured
    return f"{Path(__file__).resolve().parent / '__pycache__'} (set NUMBA_CACHE_DIR for another)"
