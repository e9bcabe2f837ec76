"""The figures of ``iik eval`` per method, and their table.

* ``end_effector``: distance from the answer's end effector to the target, % of limb length;
* ``inner_joints``: distance of each inner joint (the chain joints after the first, before the
  end effector: knee and ankle for a leg) to the true one, % of limb length, pooled over joints
  and frames. This is the naturalness measure: a target can be reached by many postures, only
  the one the person used puts the knee where it was;
* ``outside_limits``: share of (frame, joint) pairs whose rotation lies outside the joint's
  learned region (:mod:`~iik_core.limits`); a rotation is judged as a rotation, so no method is
  charged for a mere change of notation;
* ``us_per_solve``: the median wall time of one call, microseconds, one target at a time.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

def outside_limits_pct(model, dofs: np.ndarray) -> float:
    """Share (%) of (posture, joint) pairs of channel values ``dofs`` (any encoding) outside the
    model's joint regions."""
    dofs = np.asarray(dofs, dtype=float).reshape(-1, model.limb.dof)
    return model.limits.outside_share(model.space, model.space.from_channels(dofs)) * 100.0


def limit_excess_deg(model, dofs: np.ndarray) -> np.ndarray:
    """Per posture of channel values ``dofs``, the largest angle (degrees) by which a joint lies
    outside its region (:func:`~iik_core.limits.excess`; 0 inside)."""
    from ..limits import excess

    coords = model.space.from_channels(np.asarray(dofs, dtype=float).reshape(-1, model.limb.dof))
    out = np.empty(model.limb.n_joints)
    return np.array([out.max() if excess(c, *model.space.layout, *model.limits.arrays, out) >= 0 else 0.0
                     for c in coords])


def _stats(values: np.ndarray) -> dict:
    values = np.asarray(values, dtype=float).ravel()
    if values.size == 0:
        return {"mean": None, "p95": None, "max": None}
    return {"mean": float(values.mean()), "p95": float(np.percentile(values, 95)), "max": float(values.max())}


@dataclass
class MethodRun:
    """One method's answers for the scored frames."""

    name: str
    frames: np.ndarray  # indices into the scored frames
    dofs: np.ndarray  # (n, dof)
    positions: np.ndarray  # (n, n_joints + 1, 3)
    micros: np.ndarray  # (n,) wall time per solve
    iterations: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)


def score(model, run: MethodRun, truth: np.ndarray, true_orientations: np.ndarray | None = None) -> dict:
    """The method's figures against ``truth`` ``(n_scored, n_joints + 1, 3)`` (and, given, the true
    end-effector orientations ``(n_scored, 4)``)."""
    limb = model.limb
    length = limb.limb_length
    true = truth[run.frames]
    ee = np.linalg.norm(run.positions[:, -1] - true[:, -1], axis=-1) / length * 100.0
    inner_names = list(limb.joint_names[1:])
    inner = np.linalg.norm(run.positions[:, 1:-1] - true[:, 1:-1], axis=-1) / length * 100.0
    outside = outside_limits_pct(model, run.dofs)
    tolerance = model.default_tolerance
    reached = np.linalg.norm(run.positions[:, -1] - true[:, -1], axis=-1) <= tolerance * (1 + 1e-9)
    out = {
        "frames": int(len(run.frames)),
        "end_effector_error_pct": _stats(ee),
        "inner_joint_error_pct": {
            **_stats(inner),
            "joints": {name: _stats(inner[:, i]) for i, name in enumerate(inner_names)},
        },
        "outside_limits_pct": float(outside),
        "limit_excess_deg": _stats(limit_excess_deg(model, run.dofs)),
        "us_per_solve_median": float(np.median(run.micros)),
        "reached_within_tolerance_pct": float(reached.mean() * 100.0),
    }
    if true_orientations is not None:
        from ..rotations import matrix_to_quaternion_wxyz

        mine = matrix_to_quaternion_wxyz(limb.end_frames(run.dofs))
        dot = np.clip(np.abs(np.sum(mine * true_orientations[run.frames], axis=1)), 0.0, 1.0)
        angle = np.degrees(2.0 * np.arccos(dot))
        out["orientation_error_deg"] = _stats(angle)
        out["position_and_orientation_met_pct"] = float(np.mean(
            (ee <= 0.1) & (angle <= 1.0)) * 100.0)
    if run.iterations is not None:
        out["iterations_median"] = float(np.median(run.iterations))
    if run.notes:
        out["notes"] = list(run.notes)
    return out


# --- the table ----------------------------------------------------------------------------------

def _f(value, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown_table(results: dict) -> str:
    inner = ", ".join(results["inner_joints"]) or "none"
    oriented = any("orientation_error_deg" in results[name] for name in results["methods"])
    extra_head = " orientation error mean ° | ≤ 0.1 % and ≤ 1° % |" if oriented else ""
    lines = [
        f"| method | frames | end effector mean % | end effector p95 % | inner joints mean % "
        f"| inner joints p95 % |{extra_head} outside limits % | limit excess mean ° | µs per solve (median) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |" + (" ---: | ---: |" if oriented else "") + " ---: | ---: | ---: |",
    ]
    for name in results["methods"]:
        m = results[name]
        ee, ij = m["end_effector_error_pct"], m["inner_joint_error_pct"]
        time_digits = 0 if m["us_per_solve_median"] >= 100 else 1
        extra = ""
        if oriented:
            extra = f" {_f(m['orientation_error_deg']['mean'])} | {_f(m['position_and_orientation_met_pct'], 1)} |"
        lines.append(
            f"| `{name}` | {m['frames']} | {_f(ee['mean'], 3)} | {_f(ee['p95'], 3)} | {_f(ij['mean'])} "
            f"| {_f(ij['p95'])} |{extra} {_f(m['outside_limits_pct'], 1)} | {_f(m['limit_excess_deg']['mean'])} "
            f"| {m['us_per_solve_median']:.{time_digits}f} |"
        )
    truth = results["heldout_truth"]
    names = ", ".join(c["name"] for c in results["heldout"])
    lines += [
        "",
        f"{results['model']} on {names}: {results['frames_scored']} of {results['frames_total']} frames scored; "
        f"errors in % of the limb length ({results['limb_length']:.4g}); inner joints: {inner}. "
        f"The held-out truth itself has {truth['outside_limits_pct']:.1f} % of its joints outside their limits "
        f"(counted per frame and joint), by {truth['limit_excess_deg_mean']:.2f}° on average (the largest excess per "
        "frame).",
    ]
    for name in results["methods"]:
        for note in results[name].get("notes", []):
            lines.append(f"Note: {note}.")
    return "\n".join(lines)
