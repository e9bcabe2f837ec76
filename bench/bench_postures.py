"""Postures as rotations: the same motion in other encodings, other actors, the joint regions'
tightness and a hand held still.

Run from the project root:  python bench/bench_postures.py [--mocap ../shared/mocap] [--quick]

Every figure trains on CMU 131_01 plus a version of 131_02 and scores the held-out hop 131_03:

* **invariance**: 131_02 as captured, in the other Tait-Bryan branch (``131_02_branch``) and in
  other Euler orders (``131_02_order``), from ``mocap/variants/``. Per model, the answers' joint
  positions (refined and tracked along the clip) against those of the model trained on the clip
  as captured, and the ``iik eval`` / ``--stream`` figures side by side;
* **limits**: per joint, the share of uniformly random rotations the learned region admits and
  the share of held-out frames outside it, next to the Euler box of the same data (any of its
  encodings inside: both branches, any turns);
* **actors**: 131_02 of a taller actor (``131_02_tall``, every bone × 1.08): the bone scale the
  model reports and its inner-joint error against the model of the clip as captured;
* **a hand held still**: the CMU left arm holding a neuron's end effector for 600 frames, each
  jittered by σ = 0.25 % of the limb per coordinate: the mean largest joint rotation per frame
  against twice the angle the noise subtends (σ·√6 / limb length).
"""
from __future__ import annotations

import argparse
import contextlib
import io
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from iik_core.eval.heldout import load_heldout
from iik_core.eval.methods import evaluate
from iik_core.model import load_training_data, train_model
from iik_core.solver import Solver
from iik_core.eval.tracked import evaluate_stream

LIMBS = {
    "right_arm": (["RightShoulder", "RightElbow"], "RightWrist"),
    "right_leg": (["RightHip", "RightKnee", "RightAnkle"], "RightToe"),
}
VARIANTS = ("131_02_branch", "131_02_order")
NOISE = 0.0025  # of the limb length, per coordinate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mocap", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "mocap")
    ap.add_argument("--quick", action="store_true", help="every 4th held-out frame, fewer samples")
    args = ap.parse_args()
    cmu, variants = args.mocap / "cmu", args.mocap / "variants"
    heldout = cmu / "131_03.bvh"
    step = 4 if args.quick else 1
    for limb, (chain, end) in LIMBS.items():
        base = model_of(limb, chain, end, [cmu / "131_01.bvh", cmu / "131_02.bvh"])
        clip = load_heldout(base, [heldout])[0][0]
        targets = clip.targets[::step]
        reference = answers(base, targets)
        print(f"## {limb}: invariance (131_01 + each version of 131_02, answers on 131_03)")
        print("| second clip | refined frames within 1e-4 L | tracked frames within 1e-4 L | "
              "worst refined / tracked (% L) |")
        print("| --- | ---: | ---: | ---: |")
        figures = {"131_02": scores(base, heldout, step)}
        for name in VARIANTS:
            model = model_of(limb, chain, end, [cmu / "131_01.bvh", variants / f"{name}.bvh"])
            got = answers(model, targets)
            length = base.limb.limb_length
            line = [name]
            for kind in ("refined", "tracked"):
                off = np.abs(got[kind] - reference[kind]).max(axis=(1, 2)) / length
                line.append(f"{np.mean(off <= 1e-4) * 100:.1f} %")
            worst = [np.abs(got[k] - reference[k]).max() / length * 100 for k in ("refined", "tracked")]
            print(f"| {' | '.join(line)} | {worst[0]:.2g} / {worst[1]:.2g} |")
            figures[name] = scores(model, heldout, step)
        print()
        print("| second clip | iik+refine inner % | iik+track inner % | track noisy inner % | "
              "iik+track mean largest change ° |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for name, f in figures.items():
            print(f"| {name} | {f['refine']:.2f} | {f['track']:.2f} | {f['noisy']:.2f} | {f['change']:.2f} |")
        print()
        limits_table(base, heldout, args.quick)
        tall = model_of(limb, chain, end, [cmu / "131_01.bvh", variants / "131_02_tall.bvh"])
        scale = {c.name: c.bone_scale for c in tall.clips}
        inner = scores(tall, heldout, step)
        print(f"## {limb}: another actor (131_01 + 131_02_tall)")
        print(f"bone scale reported: {', '.join(f'{k} {v:.3f}' for k, v in scale.items())}; "
              f"iik+refine inner {inner['refine']:.2f} % (as captured {figures['131_02']['refine']:.2f} %), "
              f"iik+track inner {inner['track']:.2f} % (as captured {figures['131_02']['track']:.2f} %)")
        print()
    held_still(cmu)


def model_of(limb, chain, end, files):
    data = load_training_data(files, chain, end)
    return train_model("cmu", limb, data, progress=False)


def answers(model, targets) -> dict:
    solver = Solver(model)
    refined = np.array([solver.solve(t, refine=True).positions for t in targets])
    tracked, previous = [], None
    for t in targets:
        a = solver.solve(t, refine=True) if previous is None else solver.solve(t, previous=previous)
        previous = a.dofs
        tracked.append(a.positions)
    return {"refined": refined, "tracked": np.array(tracked)}


def scores(model, heldout: Path, step: int) -> dict:
    clips, _ = load_heldout(model, [heldout])
    with contextlib.redirect_stdout(io.StringIO()):
        stateless, _, _ = evaluate(model, clips, None if step == 1 else len(clips[0].dofs) // step, 0)
        stream = evaluate_stream(model, clips, steps=(1,), noise=NOISE * 100)
    one = stream["steps"]["1"]
    return {"refine": stateless["iik+refine"]["inner_joint_error_pct"]["mean"],
            "track": one["iik+track"]["inner_joint_error_mean_pct"],
            "noisy": one["iik+track noisy"]["inner_joint_error_mean_pct"],
            "change": one["iik+track"]["mean_largest_change_deg"]}


def limits_table(model, heldout: Path, quick: bool) -> None:
    """Per joint: the region's share of random rotations and of held-out frames outside, and the
    Euler box's of the same training data."""
    space, limb = model.space, model.limb
    clip = load_heldout(model, [heldout])[0][0]
    samples = 100_000 if quick else 400_000
    share = model.limits.random_share(space, samples)
    outside = 1.0 - model.limits.contains(space, clip.coords).mean(axis=0)
    training = load_training_data([Path(heldout).with_name("131_01.bvh"), Path(heldout).with_name("131_02.bvh")],
                                  list(limb.joint_names), limb.end_effector)
    print(f"## {model.limb_name}: joint limits (regions against the Euler box of the same data)")
    print("| joint | region: share of random rotations | box: share | region: held-out outside | "
          "box: held-out outside |")
    print("| --- | ---: | ---: | ---: | ---: |")
    rng = np.random.default_rng(0)
    random = Rotation.random(samples, random_state=rng.integers(1 << 31))
    pooled_region, pooled_box = [], []
    for j, (name, axes, s) in enumerate(zip(limb.joint_names, limb.axes, limb.dof_slices)):
        data = continuous(space, training.coords, s)
        lo, hi = data.min(axis=0), data.max(axis=0)
        box_share = np.mean(in_box(random.as_euler(axes, degrees=True), lo, hi))
        held = Rotation.from_quat(clip.coords[:, space.coord_start[j]:space.coord_start[j + 1]], scalar_first=True)
        box_out = 1.0 - np.mean(in_box(held.as_euler(axes, degrees=True), lo, hi))
        pooled_region.append(outside[j])
        pooled_box.append(box_out)
        print(f"| {name} | {share[j] * 100:.2f} % | {box_share * 100:.2f} % | {outside[j] * 100:.2f} % | "
              f"{box_out * 100:.2f} % |")
    print(f"held-out frames × joints outside: region {np.mean(pooled_region) * 100:.2f} %, "
          f"box {np.mean(pooled_box) * 100:.2f} %")
    print()


def continuous(space, coords, s) -> np.ndarray:
    """The training data's channels of one joint, frame to frame continuous (the box an Euler
    table would learn)."""
    return space.continuous(coords)[:, s]


def in_box(angles: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether any encoding of each Tait-Bryan triple (both branches, any turns) lies in the box."""
    def inside(v):
        return np.all(np.mod(v - lo, 360.0) <= (hi - lo) + 1e-9, axis=-1)
    other = np.stack([angles[:, 0] + 180.0, 180.0 - angles[:, 1], angles[:, 2] + 180.0], axis=-1)
    return inside(angles) | inside(other)


def held_still(cmu: Path) -> None:
    data = load_training_data([cmu / "131_01.bvh", cmu / "131_02.bvh"], ["LeftShoulder", "LeftElbow"], "LeftWrist")
    model = train_model("cmu", "left_arm", data, progress=False)
    solver = Solver(model)
    length = model.limb.limb_length
    reach = np.linalg.norm(model.fk_table.end_effectors, axis=1)
    bar = 2.0 * np.degrees(NOISE * np.sqrt(6.0))
    print("## cmu/left_arm: a hand held still (600 frames, σ = 0.25 % of the limb per coordinate)")
    print(f"bar: mean largest joint rotation per frame <= {bar:.2f}° (twice the noise's angle, σ·√6 / L)")
    rng = np.random.default_rng(0)
    for label, neuron in (("median reach", int(np.argsort(reach)[len(reach) // 2])),
                          ("farthest", int(np.argmax(reach)))):
        target = model.fk_table.end_effectors[neuron]
        previous, dofs = model.neuron_dofs[neuron], []
        for _ in range(600):
            answer = solver.solve(target + rng.normal(0.0, NOISE * length, 3), previous=previous)
            previous = answer.dofs
            dofs.append(answer.dofs)
        changes = model.space.rotation_changes(np.array(dofs)).max(axis=1)
        print(f"{label} (neuron {neuron}): mean largest change {changes.mean():.2f}° a frame, "
              f"95th percentile {np.percentile(changes, 95):.2f}°, largest {changes.max():.2f}°")


if __name__ == "__main__":
    main()
