"""How much slower work runs right after an idle wait than back to back, on this machine.

Round-trip benchmarks send one message at a time, so each answer's work starts after the server
has waited idle for the next message. On some machines (virtual CPUs, power saving) that work
then runs several times slower than in a tight loop, which makes any round trip that computes
look worse against an echo that computes nothing. This prints, for a compiled arithmetic loop
(no memory traffic) and for one tracked frame of the shipped ``cmu/right_leg`` model, the
median time back to back and right after sleeps of 0.2 ms and 2 ms.

Usage, from the project root: ``.venv/bin/python bench/bench_idle.py`` (about 20 s).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numba
import numpy as np

PROJECT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT))

from iik_core.model_file import load_model  # noqa: E402
from iik_core.solver import Solver  # noqa: E402

WAITS_S = (0.0, 0.0002, 0.002)


@numba.njit(cache=True)
def arithmetic(n: int) -> float:
    x = 1.0
    for _ in range(n):
        x = x * 1.0000001 + 1e-9
    return x


def median_us(work, wait_s: float, calls: int) -> float:
    times = []
    for _ in range(calls):
        if wait_s:
            time.sleep(wait_s)
        start = time.perf_counter_ns()
        work()
        times.append(time.perf_counter_ns() - start)
    return float(np.median(times)) / 1000.0


def tracked_frames(solver: Solver, frames: int = 1200):
    """A track following a path between neurons' end effectors: each call answers the next frame."""
    ends = solver._table.end_effectors
    picks = np.random.default_rng(0).integers(0, len(ends), frames // 40 + 1)
    path = [ends[a] * (1 - t) + ends[b] * t for a, b in zip(picks[:-1], picks[1:])
            for t in np.linspace(0.0, 1.0, 40, endpoint=False)]
    state = {"i": 0, "dofs": solver.solve(path[0], refine=True).dofs}

    def frame() -> None:
        state["i"] = (state["i"] + 1) % len(path)
        state["dofs"] = solver.solve(path[state["i"]], previous=state["dofs"]).dofs

    return frame


def main() -> int:
    solver = Solver(load_model(PROJECT / "models" / "cmu" / "right_leg.iikm"))
    frame = tracked_frames(solver)
    arithmetic(10)
    frame()
    print("| work | back to back µs | after a 0.2 ms wait µs | after a 2 ms wait µs |")
    print("| --- | ---: | ---: | ---: |")
    for label, work, calls in (("3,000 multiply-adds (compiled)", lambda: arithmetic(3000), 500),
                               ("one tracked frame (Solver.solve with previous)", frame, 1500)):
        figures = [median_us(work, wait, calls) for wait in WAITS_S]
        print(f"| {label} | " + " | ".join(f"{f:.1f}" for f in figures) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
