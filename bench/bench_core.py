"""Benchmark of the core library: parsing, training, solve, batch, refine, naturalness, 6-DOF
targets, hints and tracking.

Run from the project root:  python bench/bench_core.py [--mocap ../shared/mocap] [--quick]

Every quality figure uses a map trained on 131_01 + 131_02 and scored on 131_03 (the hop),
which the map never saw. Timings are medians over repeated calls after a warm-up (the numba
kernels compile, or load from their cache, on first use); the first-call cost is printed too.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import numpy as np

from iik_core.bvh import read_bvh
from iik_core.model import load_training_data, train_model
from iik_core.posture_map import UPMParams, train_upm
from iik_core.solver import Solver

LEG = (["RightHip", "RightKnee", "RightAnkle"], "RightToe")
LEFT_LEG = (["LeftHip", "LeftKnee", "LeftAnkle"], "LeftToe")
HAND = (["RightShoulder", "RightElbow", "RightWrist", "rhand"], "RFingers")


def timed(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def bench_parse(cmu: list[Path]) -> None:
    print("## Parsing (read_bvh, best of 5)")
    for path in cmu:
        best = min(timed(lambda: read_bvh(path), 5))
        motion = read_bvh(path)
        print(f"  {path.name}: {path.stat().st_size / 1e6:.2f} MB, {motion.n_frames} frames x "
              f"{motion.n_channels} channels: {best * 1e3:.1f} ms")


def bench_training(cmu: list[Path]) -> None:
    print("## UPM training (paper's parameters)")
    data = load_training_data(cmu, *LEG)
    space = data.limb.space
    right, left = data.coords, load_training_data(cmu, *LEFT_LEG).coords
    start = time.perf_counter()
    train_upm(right[:50], space, UPMParams())
    print(f"  first call (compile or load numba cache): {time.perf_counter() - start:.2f} s")
    for name, samples in [("CMU right leg, 3 clips", right), ("10,000 frames", ten_thousand(space, right, left))]:
        times = timed(lambda: train_upm(samples, space, UPMParams()), 3)
        n = train_upm(samples, space, UPMParams()).n_neurons
        print(f"  {name}: {samples.shape[0]} frames x {data.limb.dof} DOF -> {n} neurons, "
              f"{min(times):.2f} s (best of 3)")


def ten_thousand(space, right: np.ndarray, left: np.ndarray) -> np.ndarray:
    """10,000 leg postures: both legs of the three CMU clips, then midpoints of consecutive frames."""
    from iik_core.posture import toward

    mid = np.empty_like(right[1:])
    for out, a, b in zip(mid, right[:-1], right[1:]):
        toward(a, b, 0.5, space.kinds, space.coord_start, out)
    return np.vstack([right, left, mid])[:10_000]


def bench_solve(cmu: list[Path], held_out: np.ndarray) -> None:
    print("## Solve on a 2,000-neuron map (in-process)")
    data = load_training_data(cmu, *LEG)
    # R = 3 degrees over all three clips grows just over 2,000 neurons; the cap holds it there.
    model = train_model("cmu", "bench", data, UPMParams(radius=3.0, max_neurons=2000))
    solver = Solver(model)
    targets = held_out[:, -1]
    solver.solve(targets[0])
    single = timed_each(solver.solve, targets, repeat=3)
    print(f"  neurons: {model.posture_map.n_neurons}")
    print(f"  solve, one target per call: median {single * 1e6:.1f} us")
    many = np.tile(targets, (100_000 // len(targets) + 1, 1))[:100_000]
    solver.solve_batch(many[:10])
    best = min(timed(lambda: solver.solve_batch(many), 5))
    print(f"  solve_batch, 100,000 targets: {best * 1e3:.1f} ms = {len(many) / best:,.0f} targets/s")


def timed_each(fn, targets, repeat: int) -> float:
    samples = []
    for _ in range(repeat):
        for t in targets:
            start = time.perf_counter()
            fn(t)
            samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def naturalness(cmu: list[Path]) -> None:
    """The table of ``iik eval`` (same scoring code), plus the plain nearest-training-frame lookup."""
    from iik_core.eval.heldout import load_heldout
    from iik_core.eval.methods import METHODS, evaluate
    from iik_core.eval.scores import MethodRun, markdown_table, score

    train, test = cmu[:2], cmu[2]
    data = load_training_data(train, *LEG)
    model = train_model("cmu", "holdout", data, UPMParams())
    clips, _ = load_heldout(model, [test])
    print(f"## Refine and naturalness: map of {model.posture_map.n_neurons} neurons trained on "
          f"{', '.join(p.name for p in train)}; held-out {test.name}")
    results, runs, scored = evaluate(model, clips, ikpy_frames=0)
    truth = clips[0].positions[scored]
    dofs = data.limb.space.continuous(data.coords)
    frames = NearestFrame(data.limb.forward(dofs), dofs)
    found, micros = [], []
    for t in truth[:, -1]:
        start = time.perf_counter_ns()
        found.append(frames.solve(t))
        micros.append((time.perf_counter_ns() - start) / 1000)
    lookup = MethodRun("nearest_frame", np.arange(len(truth)), np.array([f.dofs for f in found]),
                       np.array([f.positions for f in found]), np.array(micros))
    results["nearest_frame"] = score(model, lookup, truth)
    results["methods"] = ["nearest_frame"] + [m for m in METHODS if m in runs]
    print(markdown_table(results))
    refined = results["iik+refine"]
    print(f"iik+refine: {refined['reached_within_tolerance_pct']:.1f} % of targets within the tolerance "
          f"({model.default_tolerance:.3g} = 0.01 % of limb length); median iterations "
          f"{refined['iterations_median']:.0f}; refine time is the iik+refine median minus the iik median.")
    print("nearest_frame = the training frame whose toe is nearest the target (the reference lookup).")


@dataclasses.dataclass(frozen=True)
class Frame:
    dofs: np.ndarray
    positions: np.ndarray


class NearestFrame:
    """The plain lookup IIK is measured against: the training frame whose toe is nearest."""

    def __init__(self, positions: np.ndarray, postures: np.ndarray) -> None:
        from iik_core.nearest import NearestIndex

        self.positions, self.postures = positions, postures
        self.index = NearestIndex(positions[:, -1])

    def solve(self, target) -> Frame:
        _, i = self.index.query(target)
        return Frame(self.postures[i], self.positions[i])


def bench_goals_and_tracking(cmu: list[Path]) -> None:
    """6-DOF lookup and refine, hinted refine, and tracked frames, on the held-out hop."""
    from iik_core.eval.heldout import load_heldout
    from iik_core.kinematics import frame_quaternion

    print("## 6-DOF targets, hints and tracking (map trained on 131_01 + 131_02, streaming 131_03, in-process)")
    for name, (chain, end) in (("cmu right leg", LEG), ("cmu right hand", HAND)):
        model = train_model("cmu", "bench", load_training_data(cmu[:2], chain, end), UPMParams())
        solver = Solver(model)
        clip = load_heldout(model, [cmu[2]])[0][0]
        targets = clip.targets
        wanted = [frame_quaternion(f) for f in model.limb.end_frames(clip.dofs)]
        knees = clip.positions[:, 1]
        rows = {
            "lookup": lambda i: solver.solve(targets[i]),
            "refine": lambda i: solver.solve(targets[i], refine=True),
            "lookup with orientation": lambda i: solver.solve(targets[i], orientation=wanted[i]),
            "refine with orientation": lambda i: solver.solve(targets[i], refine=True, orientation=wanted[i]),
            "refine with hint": lambda i: solver.solve(targets[i], refine=True, hint=knees[i]),
        }
        print(f"  {name} ({model.limb.dof} DOF, {model.posture_map.n_neurons} neurons), median us per call:")
        for label, fn in rows.items():
            fn(0)
            print(f"    {label}: {median_micros(fn, len(targets)):.1f}")
        previous = [solver.solve(targets[0], refine=True).dofs]

        def tracked(i):
            answer = solver.solve(targets[i], previous=previous[0])
            previous[0] = answer.dofs

        tracked(1)
        print(f"    tracked frame (streaming the clip in order): {median_micros(tracked, len(targets)):.1f}")


def median_micros(fn, count: int, repeat: int = 3) -> float:
    samples = []
    for _ in range(repeat):
        for i in range(count):
            start = time.perf_counter_ns()
            fn(i)
            samples.append((time.perf_counter_ns() - start) / 1000)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mocap", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "mocap")
    args = parser.parse_args()
    cmu = sorted((args.mocap / "cmu").glob("131_0[123].bvh"))
    if len(cmu) != 3:
        raise SystemExit(f"bench: expected 131_01..03.bvh under {args.mocap / 'cmu'}")
    held = load_training_data([cmu[2]], *LEG)
    held_out = held.limb.forward_local(held.limb.space.local_rotations(held.coords))
    bench_parse(cmu)
    bench_training(cmu)
    bench_solve(cmu, held_out)
    naturalness(cmu)
    bench_goals_and_tracking(cmu)


if __name__ == "__main__":
    main()
