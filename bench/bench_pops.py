"""Streams without pops: tracked clips against the capture's own turns, where the motion leaves
the joint regions the model learned.

Run from the project root:  python bench/bench_pops.py [--mocap ../shared/mocap] [--limits soft|strict]

* **DeepMimic, leave one out**: for each of the 15 clips, the right leg trained on the other 14
  and the held-out clip streamed tracked at steps 1, 2 and 4 (every K-th frame);
* **CMU hands**: the right and left hand (shoulder, elbow, wrist, hand to the fingers) trained on
  131_01 + 131_02, 131_03 streamed the same way.

Per (clip, step): the largest turn of any joint in one frame and the turns over 30°, tracked
against the capture, and the share of frames met within the tolerance. A pair passes when the
largest turn is at most twice the capture's and the turns over 30° at most the capture's plus
0.5 % of the transitions.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from iik_core.eval.heldout import load_heldout
from iik_core.model import load_training_data, train_model
from iik_core.solver import Solver

LEG = (["right_hip", "right_knee", "right_ankle"], "end-site")
HANDS = {"right_hand": (["RightShoulder", "RightElbow", "RightWrist", "rhand"], "RFingers"),
         "left_hand": (["LeftShoulder", "LeftElbow", "LeftWrist", "lhand"], "LFingers")}
STEPS = (1, 2, 4)


def streamed(solver: Solver, targets: np.ndarray, limits: str) -> tuple[np.ndarray, float]:
    previous, dofs, met = None, [], 0
    for t in targets:
        answer = solver.solve(t, refine=True, limits=limits) if previous is None else \
            solver.solve(t, previous=previous, limits=limits)
        previous = answer.dofs
        dofs.append(answer.dofs)
        met += answer.error <= solver.model.default_tolerance
    return np.array(dofs), met / len(targets) * 100.0


def pair(solver: Solver, clip, step: int, limits: str) -> dict:
    targets, truth = clip.targets[::step], clip.dofs[::step]
    dofs, met = streamed(solver, targets, limits)
    space = solver.space
    mine, capture = space.rotation_changes(dofs).max(axis=1), space.rotation_changes(truth).max(axis=1)
    over, capture_over = int(np.sum(mine > 30.0)), int(np.sum(capture > 30.0))
    ok = mine.max() <= 2 * capture.max() and over <= capture_over + 0.005 * len(mine)
    return {"largest": float(mine.max()), "capture_largest": float(capture.max()), "over_30": over,
            "capture_over_30": capture_over, "met_pct": met, "ok": bool(ok)}


def line(name: str, step: int, r: dict) -> str:
    return (f"  {name:<16} step {step}: largest {r['largest']:6.1f}° (capture {r['capture_largest']:5.1f}°), "
            f"over 30° {r['over_30']:3d} (capture {r['capture_over_30']}), met {r['met_pct']:5.1f} %"
            f"{'' if r['ok'] else '   <- misses the bar'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mocap", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "mocap")
    parser.add_argument("--limits", choices=("soft", "strict"), default="soft")
    args = parser.parse_args()
    clips = sorted((args.mocap / "deepmimic").glob("*.bvh"))
    passed = total = 0
    print(f"## DeepMimic right leg, leave one out ({len(clips)} clips), limits {args.limits}")
    for held in clips:
        data = load_training_data([c for c in clips if c != held], *LEG)
        model = train_model("deepmimic", "right_leg", data, progress=False)
        solver = Solver(model)
        clip = load_heldout(model, [held])[0][0]
        for step in STEPS:
            r = pair(solver, clip, step, args.limits)
            passed, total = passed + r["ok"], total + 1
            print(line(held.stem, step, r), flush=True)
    print(f"## CMU hands, 131_01 + 131_02 -> 131_03, limits {args.limits}")
    cmu = args.mocap / "cmu"
    for name, (chain, end) in HANDS.items():
        model = train_model("cmu", name, load_training_data([cmu / "131_01.bvh", cmu / "131_02.bvh"], chain, end),
                            progress=False)
        solver = Solver(model)
        clip = load_heldout(model, [cmu / "131_03.bvh"])[0][0]
        for step in STEPS:
            r = pair(solver, clip, step, args.limits)
            passed, total = passed + r["ok"], total + 1
            print(line(name, step, r), flush=True)
    print(f"{passed} of {total} (clip, step) pairs meet the bar")


if __name__ == "__main__":
    main()
