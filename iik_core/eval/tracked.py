"""``iik eval --stream``: held-out clips streamed frame by frame, every method scored for
smoothness as well as accuracy and naturalness.

Each held-out clip's end-effector path is fed in order, every ``step``-th frame (step 2 and 4
stand for faster motion, or a slower caller). Methods:

* ``capture``: the clip's own postures, the standard;
* ``iik+refine``: each frame on its own (stateless lookup and refine);
* ``iik+track``: tracked from the previous answer (:mod:`.tracking`), the first frame stateless;
* ``refine-from-last``: the model's limited CCD refine started from the previous answer;
* ``ccd-from-last``: CCD without joint limits, started from the previous answer (the rest
  posture for the first frame);
* ``fabrik-from-last``: FABRIK started from the previous answer's joint positions;
* ``iik+track noisy`` (with ``noise``): tracked, the targets jittered by seeded Gaussian noise of
  ``noise`` % of the limb length per coordinate, as a tracker would; its end-effector error is
  measured against the noisy targets it was given, its inner joints against the truth.

Columns, per clip step: end-effector error mean (% of limb length) and the share of frames
reached within the tolerance; inner-joint error mean (% of limb length, against the capture);
the largest per-frame change of any joint's rotation (geodesic angle between consecutive local
rotations, degrees) and its mean over transitions; transitions where some joint turned by
more than 30°; the largest step of the first inner joint (knee, elbow), % of limb length; DOFs
outside their joint limits (% of frames × joints); and median microseconds per frame.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

JUMP_DEG = 30.0
STREAM_METHODS = ("capture", "iik+refine", "iik+track", "refine-from-last", "ccd-from-last", "fabrik-from-last")
NOISY = "iik+track noisy"


@dataclass
class Stream:
    """One method's answers along the streamed frames of every clip."""

    dofs: list[np.ndarray]  # per clip (frames, dof)
    positions: list[np.ndarray]  # per clip (frames, joints + 1, 3)
    micros: np.ndarray
    targets: list[np.ndarray] | None = None  # what the method was given, when not the truth
    orientations: list[np.ndarray] | None = None  # per clip (frames, 4): the orientation asked at each frame


def _run(answer, targets_per_clip, orientations_per_clip=None) -> Stream:
    """``answer(target, previous)`` (with ``orientations_per_clip``, ``answer(target, previous,
    orientation)``) → (dofs, positions) along each clip, timed per frame."""
    dofs, positions, micros = [], [], []
    clock = time.perf_counter_ns
    for c, targets in enumerate(targets_per_clip):
        previous, d, p = None, [], []
        for i, t in enumerate(targets):
            start = clock()
            q, pos = answer(t, previous) if orientations_per_clip is None else \
                answer(t, previous, orientations_per_clip[c][i])
            micros.append((clock() - start) / 1000.0)
            previous = (q, pos)
            d.append(q)
            p.append(pos)
        dofs.append(np.array(d))
        positions.append(np.array(p))
    return Stream(dofs, positions, np.array(micros), orientations=orientations_per_clip)


def stream_methods(model, targets_per_clip, truth_dofs, truth_positions, max_iterations: int,
                   noisy_targets=None, orientations=None) -> dict[str, Stream]:
    from .peers import Fabrik, free_kinematics
    from ..refine import refine_ccd
    from ..solver import Solver

    solver = Solver(model)
    limb, tolerance = model.limb, model.default_tolerance
    free = free_kinematics(solver.kinematics)
    fabrik = Fabrik(limb)

    def stateless(t, previous):
        s = solver.solve(t, refine=True, max_iterations=max_iterations)
        return s.dofs, s.positions

    def tracked(t, previous):
        s = solver.solve(t, refine=True, max_iterations=max_iterations) if previous is None else \
            solver.solve(t, previous=previous[0], max_iterations=max_iterations)
        return s.dofs, s.positions

    def refine_last(t, previous):
        if previous is None:
            return stateless(t, previous)
        s = solver.refine(t, previous[0], max_iterations=max_iterations)
        return s.dofs, s.positions

    def ccd_last(t, previous):
        start = model.space.from_channels(np.zeros(limb.dof) if previous is None else previous[0])
        r = refine_ccd(free, start, t, tolerance, max_iterations, polish=False)
        return model.space.to_channels(r.coords, previous[0] if previous is not None else None), r.positions

    def fabrik_last(t, previous):
        # FABRIK warm-starts from its own points, not from the posture's FK.
        start = None if previous is None else previous[1]
        r = fabrik.solve(t, tolerance, max_iterations, start)
        return r.dofs, r.points

    for targets in targets_per_clip:  # warm-up: compiled kernels
        for fn in (stateless, tracked, refine_last, ccd_last):
            fn(targets[0], None)
        break
    runs = {
        "capture": Stream(list(truth_dofs), list(truth_positions), np.zeros(1)),
        "iik+refine": _run(stateless, targets_per_clip),
        "iik+track": _run(tracked, targets_per_clip),
        "refine-from-last": _run(refine_last, targets_per_clip),
        "ccd-from-last": _run(ccd_last, targets_per_clip),
    }
    fab = _run(fabrik_last, targets_per_clip)
    fab.positions = [limb.forward(d) for d in fab.dofs]  # score the posture a rig can show
    runs["fabrik-from-last"] = fab
    if noisy_targets is not None:
        noisy = _run(tracked, noisy_targets)
        noisy.targets = noisy_targets
        runs[NOISY] = noisy
    if orientations is not None:  # a VR hand: the controller's position and orientation every frame
        def stateless_6dof(t, previous, o):
            s = solver.solve(t, refine=True, max_iterations=max_iterations, orientation=o)
            return s.dofs, s.positions

        def tracked_6dof(t, previous, o):
            s = solver.solve(t, refine=True, max_iterations=max_iterations, orientation=o) if previous is None \
                else solver.solve(t, previous=previous[0], max_iterations=max_iterations, orientation=o)
            return s.dofs, s.positions

        runs["iik+refine+orientation"] = _run(stateless_6dof, targets_per_clip, orientations)
        runs["iik+track+orientation"] = _run(tracked_6dof, targets_per_clip, orientations)
    return runs


def score_stream(model, run: Stream, targets_per_clip, truth_positions, timed: bool = True) -> dict:
    limb = model.limb
    length = limb.limb_length
    given = run.targets or targets_per_clip
    ee = np.concatenate([np.linalg.norm(p[:, -1] - t, axis=-1) for p, t in zip(run.positions, given)])
    inner = np.concatenate([np.linalg.norm(p[:, 1:-1] - tp[:, 1:-1], axis=-1).ravel()
                            for p, tp in zip(run.positions, truth_positions)])
    changes = [model.space.rotation_changes(d).max(axis=1) for d in run.dofs if len(d) > 1]
    changes = np.concatenate(changes) if changes else np.zeros(0)
    knee = [np.linalg.norm(np.diff(p[:, min(1, limb.n_joints)], axis=0), axis=1) for p in run.positions if len(p) > 1]
    knee = np.concatenate(knee) if knee else np.zeros(0)
    from .scores import outside_limits_pct

    outside = outside_limits_pct(model, np.concatenate(run.dofs))
    extra = {}
    if run.orientations is not None:
        from ..rotations import matrix_to_quaternion_wxyz

        mine = matrix_to_quaternion_wxyz(limb.end_frames(np.concatenate(run.dofs)))
        dot = np.clip(np.abs(np.sum(mine * np.concatenate(run.orientations), axis=1)), 0.0, 1.0)
        angle = np.degrees(2.0 * np.arccos(dot))
        extra = {"orientation_error_mean_deg": float(angle.mean()),
                 "position_and_orientation_met_pct": float(np.mean((ee / length * 100.0 <= 0.1) & (angle <= 1.0))
                                                           * 100.0)}
    return {**extra,
        "frames": int(len(ee)),
        "transitions": int(len(changes)),
        "end_effector_error_mean_pct": float(ee.mean() / length * 100.0),
        "reached_pct": float(np.mean(ee <= model.default_tolerance * (1 + 1e-9)) * 100.0),
        "inner_joint_error_mean_pct": float(inner.mean() / length * 100.0) if inner.size else 0.0,
        "largest_change_deg": float(changes.max()) if changes.size else 0.0,
        "mean_largest_change_deg": float(changes.mean()) if changes.size else 0.0,
        "changes_over_30": int(np.sum(changes > JUMP_DEG)),
        "first_inner_step_max_pct": float(knee.max() / length * 100.0) if knee.size else 0.0,
        "outside_limits_pct": float(outside),
        "us_per_frame_median": float(np.median(run.micros)) if timed else None,
    }


def evaluate_stream(model, clips, steps=(1, 2, 4), noise: float | None = None, seed: int = 0,
                    max_iterations: int = 100, orientation: bool = False) -> dict:
    """Every method at every frame step; the JSON-able results. With ``orientation``, the
    stateless and tracked rows asked each frame's true end-effector orientation as well."""
    from ..kinematics import frame_quaternion

    out = {"model": model.model_id, "limb_length": model.limb.limb_length, "steps": {},
           "noise_pct": noise, "clips": [c.name for c in clips]}
    rng = np.random.default_rng(seed)
    length = model.limb.limb_length
    for step in steps:
        targets = [c.targets[::step] for c in clips]
        truth_dofs = [c.dofs[::step] for c in clips]
        truth_positions = [c.positions[::step] for c in clips]
        noisy = None
        if noise and step == 1:
            noisy = [t + rng.normal(0.0, noise / 100.0 * length, t.shape) for t in targets]
        wanted = None
        if orientation:
            wanted = [np.array([frame_quaternion(f) for f in model.limb.end_frames(d)]) for d in truth_dofs]
        runs = stream_methods(model, targets, truth_dofs, truth_positions, max_iterations, noisy, wanted)
        out["steps"][str(step)] = {
            name: score_stream(model, run, targets, truth_positions, timed=name != "capture")
            for name, run in runs.items()
        }
    return out


def stream_table(results: dict) -> str:
    lines = []
    inner = "knee/elbow"
    for step, methods in results["steps"].items():
        capture = methods["capture"]
        lines += [
            f"**Every {step}{'st' if step == '1' else 'nd' if step == '2' else 'th'} frame** "
            f"({capture['frames']} frames, {capture['transitions']} transitions)",
            "",
            "| method | end effector mean % | reached % | inner joints mean % | largest change ° "
            f"| mean largest change ° | changes > 30° | {inner} step max % | outside limits % | µs per frame |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for name, m in methods.items():
            us = "–" if m["us_per_frame_median"] is None else f"{m['us_per_frame_median']:.0f}"
            lines.append(
                f"| `{name}` | {m['end_effector_error_mean_pct']:.4f} | {m['reached_pct']:.1f} "
                f"| {m['inner_joint_error_mean_pct']:.2f} | {m['largest_change_deg']:.1f} "
                f"| {m['mean_largest_change_deg']:.2f} | {m['changes_over_30']} "
                f"| {m['first_inner_step_max_pct']:.2f} | {m['outside_limits_pct']:.1f} | {us} |"
            )
        oriented = {name: m for name, m in methods.items() if "position_and_orientation_met_pct" in m}
        if oriented:
            lines += ["", "| with the true orientation every frame | position ≤ 0.1 % and orientation ≤ 1° met % "
                          "| orientation error mean ° |", "| --- | ---: | ---: |"]
            lines += [f"| `{name}` | {m['position_and_orientation_met_pct']:.1f} | {m['orientation_error_mean_deg']:.2f} |"
                      for name, m in oriented.items()]
        lines.append("")
    noise = results.get("noise_pct")
    names = ", ".join(results["clips"])
    lines.append(
        f"{results['model']} streaming {names}; errors and steps in % of the limb length "
        f"({results['limb_length']:.4g})" + (f"; noisy row: σ = {noise:g} % of the limb length per coordinate, "
                                            "step 1 only" if noise else "") + "."
    )
    return "\n".join(lines)
