"""``iik eval``: score a model on held-out motion against CCD, FABRIK and ikpy.

For every scored frame of the held-out clips, the truth is the clip's own rotations replayed on
the model's bones: for a clip of the model's actor that is the captured posture itself; for
another actor's clip (other bone lengths) it is the posture the model's limb takes with those
rotations, and the output says so. The true end-effector position (limb space) becomes the
target. Each method answers that target alone, with no knowledge of the frame before it. Per
method:

* ``end_effector``: distance from the answer's end effector to the target, % of limb length;
* ``inner_joints``: distance of each inner joint (the chain joints after the first, before the
  end effector: knee and ankle for a leg) to the true one, % of limb length, pooled over joints
  and frames. This is the naturalness measure: a target can be reached by many postures, only
  the one the person used puts the knee where it was;
* ``outside_limits``: share of (frame, joint) pairs whose rotation lies outside the joint's
  learned region (:mod:`.limits`); a rotation is judged as a rotation, so no method is charged
  for a mere change of notation;
* ``us_per_solve``: the median wall time of one call, microseconds, one target at a time.

Methods: ``iik`` (map lookup), ``iik+refine`` (lookup then the model's limited CCD with
polishing), ``ccd_free``, ``ccd_limited``, ``fabrik`` and ``ikpy`` (when installed); see
:mod:`.peers`. Every iterative method gets the same tolerance (the model's default, 0.0001 ×
limb length) and the same iteration limit.

Heavy imports (the solvers, matplotlib, minisom, ikpy) happen inside the handler, so listing
the ``iik`` commands stays fast and works without the ``report`` extra.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cli import UsageError, add_models_dir, models_dir_of, open_model

METHODS = ("iik", "iik+refine", "ccd_free", "ccd_limited", "fabrik", "ikpy")
DEFAULT_IKPY_FRAMES = 100  # ikpy costs tens of milliseconds a solve
DEFAULT_MAX_ITERATIONS = 100


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="score a model on held-out motion against CCD, FABRIK and ikpy",
        description="Score a model on held-out BVH clips of its skeleton: for each frame the true "
                    "end-effector position is the target; every method is compared on end-effector "
                    "and inner-joint error, joints outside their limits and time per solve.",
    )
    p.add_argument("model", metavar="S/L")
    p.add_argument("heldout", nargs="+", type=Path, metavar="HELDOUT.bvh")
    p.add_argument("--train", nargs="+", type=Path, default=None, metavar="FILE.bvh",
                   help="report: training data for the UPM vs. SOM comparison "
                        "(default: the model's training clips, found by sha256)")
    p.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="write the report's PNG pictures into DIR (needs the 'report' extra)")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="score at most N held-out frames, evenly spaced (default: every frame)")
    p.add_argument("--ikpy-frames", type=int, default=DEFAULT_IKPY_FRAMES, metavar="N",
                   help=f"ikpy scores at most N of those frames, evenly spaced (default {DEFAULT_IKPY_FRAMES}; "
                        "0 leaves ikpy out)")
    p.add_argument("--max-iterations", type=int, default=DEFAULT_MAX_ITERATIONS,
                   help=f"iteration limit of every iterative method (default {DEFAULT_MAX_ITERATIONS})")
    p.add_argument("--orientation", action="store_true",
                   help="also score with each frame's true end-effector orientation as part of the target")
    p.add_argument("--hint", action="store_true",
                   help="also score with each frame's true first inner joint (knee, elbow) position as the hint")
    g = p.add_argument_group("streaming (--stream)")
    g.add_argument("--stream", action="store_true",
                   help="stream the clips frame by frame: smoothness, accuracy and naturalness of stateless, "
                        "tracked and warm-started methods against the capture")
    g.add_argument("--steps", type=int, nargs="+", default=[1, 2, 4], metavar="K",
                   help="stream every K-th frame, for each K given (default 1 2 4)")
    g.add_argument("--noise", type=float, default=None, metavar="SIGMA",
                   help="add the tracked stream of targets jittered by Gaussian noise of SIGMA %% of the limb "
                        "length per coordinate (step 1)")
    g.add_argument("--seed", type=int, default=0, help="seed of the noise (default 0)")
    add_models_dir(p)
    p.set_defaults(handler=run)


# --- held-out data ------------------------------------------------------------------------------

@dataclass(frozen=True)
class HeldOutClip:
    path: Path
    name: str
    sha256: str
    frame_time: float
    coords: np.ndarray  # (n_frames, size): the clip's postures, posture coordinates
    dofs: np.ndarray  # (n_frames, dof): the same as channel values in the model's order, frame to frame continuous
    positions: np.ndarray  # (n_frames, n_joints + 1, 3): limb-space truth on the model's bones, end effector last
    bone_scale: float = 1.0  # the clip's limb length over the model's

    @property
    def targets(self) -> np.ndarray:
        return self.positions[:, -1, :]


BONE_SCALE_NOTE = 0.01  # a clip whose limb differs from the model's by more is another actor's


def load_heldout(model, paths) -> tuple[list[HeldOutClip], list[str]]:
    """Read the held-out clips; warnings for clips that were part of the model's training data
    and notes for clips of another actor (replayed on the model's bones)."""
    from .bvh import BVHError, read_bvh
    from .skeleton import Limb

    limb, space = model.limb, model.space
    trained = {c.sha256: c.name for c in model.clips}
    clips, warnings = [], []
    for path in paths:
        motion = read_bvh(path)
        own = Limb.from_motion(motion, list(limb.joint_names), limb.end_effector)
        scale = own.transfer_to(limb, str(path))
        if motion.n_frames == 0:
            raise BVHError(f"{path}: the clip holds no frame")
        coords = own.space.from_channels(own.raw_dofs(motion))
        positions = limb.forward_local(space.local_rotations(coords))
        clips.append(HeldOutClip(Path(path), Path(path).name, motion.sha256, motion.frame_time,
                                 coords, space.continuous(coords), positions, float(scale)))
        if motion.sha256 in trained:
            warnings.append(
                f"held-out clip {path} is the model's training clip {trained[motion.sha256]} "
                f"(same sha256 {motion.sha256[:12]}…): its scores measure recall of training data, "
                "not generalisation to new motion"
            )
    return clips, warnings


def actor_notes(clips: list[HeldOutClip]) -> list[str]:
    """What the output says of clips of another actor: their truth is replayed on the model's bones."""
    return [f"{c.path} is another actor's clip (its limb is {c.bone_scale:.3g} times the model's): its rotations "
            "are replayed on the model's bones, and that posture is the truth scored against"
            for c in clips if abs(c.bone_scale - 1.0) > BONE_SCALE_NOTE]


def evenly(count: int, limit: int | None) -> np.ndarray:
    """At most ``limit`` indices of ``range(count)``, evenly spaced (all when ``limit`` is None)."""
    if limit is None or limit >= count:
        return np.arange(count)
    return np.unique(np.round(np.linspace(0, count - 1, max(limit, 1))).astype(np.int64))


# --- scoring ------------------------------------------------------------------------------------

def outside_limits_pct(model, dofs: np.ndarray) -> float:
    """Share (%) of (posture, joint) pairs of channel values ``dofs`` (any encoding) outside the
    model's joint regions."""
    dofs = np.asarray(dofs, dtype=float).reshape(-1, model.limb.dof)
    return model.limits.outside_share(model.space, model.space.from_channels(dofs)) * 100.0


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
        "us_per_solve_median": float(np.median(run.micros)),
        "reached_within_tolerance_pct": float(reached.mean() * 100.0),
    }
    if true_orientations is not None:
        from .rotations import matrix_to_quaternion_wxyz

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


def _timed(fn, targets: np.ndarray):
    """``fn(target)`` for every target, with the wall time of each call in microseconds."""
    return _timed_indexed(lambda i, target: fn(target), targets)


def run_methods(model, targets: np.ndarray, max_iterations: int = DEFAULT_MAX_ITERATIONS,
                ikpy_frames: int | None = DEFAULT_IKPY_FRAMES, log=None) -> dict[str, MethodRun]:
    """Every available method on every target (ikpy on an evenly spaced subset)."""
    from .peers import Fabrik, IkpyPeer, ccd, free_kinematics, ikpy_available
    from .solver import Solver

    limb, tolerance = model.limb, model.default_tolerance
    every = np.arange(len(targets))
    solver = Solver(model)
    runs: dict[str, MethodRun] = {}

    found, micros = _timed(lambda t: solver.solve(t), targets)
    runs["iik"] = MethodRun("iik", every, np.array([s.dofs for s in found]),
                            np.array([s.positions for s in found]), micros)
    found, micros = _timed(lambda t: solver.solve(t, refine=True, max_iterations=max_iterations), targets)
    runs["iik+refine"] = MethodRun("iik+refine", every, np.array([s.dofs for s in found]),
                                   np.array([s.positions for s in found]), micros,
                                   np.array([s.iterations for s in found]))
    limited = solver.kinematics
    for name, kin in (("ccd_free", free_kinematics(limited)), ("ccd_limited", limited)):
        found, micros = _timed(lambda t, kin=kin: ccd(kin, t, tolerance, max_iterations), targets)
        runs[name] = MethodRun(name, every, model.space.to_channels(np.array([r.coords for r in found])),
                               np.array([r.positions for r in found]), micros,
                               np.array([r.iterations for r in found]))
    fabrik = Fabrik(limb)
    found, micros = _timed(lambda t: fabrik.solve(t, tolerance, max_iterations), targets)
    dofs = np.array([r.dofs for r in found])
    runs["fabrik"] = MethodRun("fabrik", every, dofs, limb.forward(dofs), micros,
                               np.array([r.iterations for r in found]))
    if ikpy_frames != 0:
        if ikpy_available():
            chosen = evenly(len(targets), ikpy_frames)
            peer = IkpyPeer(limb)
            found, micros = _timed(peer.solve, targets[chosen])
            dofs = np.array(found)
            notes = []
            if len(chosen) < len(targets):
                notes.append(f"ikpy scored on {len(chosen)} of the {len(targets)} frames, evenly spaced "
                             "(it takes tens of milliseconds a solve; see --ikpy-frames)")
            runs["ikpy"] = MethodRun("ikpy", chosen, dofs, limb.forward(dofs), micros, notes=notes)
        elif log is not None:
            log("ikpy is not installed: the ikpy row is left out (install the 'report' extra: pip install 'iik[report]')")
    return runs


def goal_runs(model, targets: np.ndarray, orientations: np.ndarray | None, hints: np.ndarray | None,
              max_iterations: int) -> dict[str, MethodRun]:
    """The 6-DOF and hint rows: lookup and refine with the true orientation and/or hint."""
    from .solver import Solver

    solver = Solver(model)
    every = np.arange(len(targets))
    asked = [("orientation", orientations, None), ("hint", None, hints)]
    if orientations is not None and hints is not None:
        asked.append(("orientation+hint", orientations, hints))
    runs = {}
    for label, o, h in asked:
        if (o is None and label != "hint") or (h is None and label != "orientation"):
            continue
        for refine in (False, True):
            name = f"iik+{label}" + ("+refine" if refine else "")
            found, micros = _timed_indexed(
                lambda i, t, refine=refine, o=o, h=h: solver.solve(
                    t, refine=refine, max_iterations=max_iterations,
                    orientation=None if o is None else o[i], hint=None if h is None else h[i]),
                targets)
            runs[name] = MethodRun(name, every, np.array([s.dofs for s in found]),
                                   np.array([s.positions for s in found]), micros,
                                   np.array([s.iterations for s in found]) if refine else None)
    return runs


def _timed_indexed(fn, targets: np.ndarray):
    """``fn(i, target)`` for every target, with the wall time of each call in microseconds."""
    fn(0, targets[0])  # warm-up: compiled kernels, caches
    results, micros = [], np.empty(len(targets))
    clock = time.perf_counter_ns
    for i, target in enumerate(targets):
        start = clock()
        results.append(fn(i, target))
        micros[i] = (clock() - start) / 1000.0
    return results, micros


def evaluate(model, clips: list[HeldOutClip], frames: int | None = None,
             ikpy_frames: int | None = DEFAULT_IKPY_FRAMES, max_iterations: int = DEFAULT_MAX_ITERATIONS,
             log=None, orientation: bool = False, hint: bool = False) -> tuple[dict, dict[str, MethodRun], np.ndarray]:
    """Score every method; returns the JSON-able results, the raw runs and the scored indices.

    With ``orientation`` / ``hint``, rows with each frame's true end-effector orientation and/or
    true first inner joint as the hint are added, and every row reports its orientation error
    against the true one.
    """
    from .kinematics import frame_quaternion

    truth = np.concatenate([c.positions for c in clips])
    true_dofs = np.concatenate([c.dofs for c in clips])
    scored = evenly(len(truth), frames)
    runs = run_methods(model, truth[scored, -1], max_iterations, ikpy_frames, log)
    order = [name for name in METHODS if name in runs]
    true_orientations = None
    if orientation or hint:
        true_orientations = np.array([frame_quaternion(f) for f in model.limb.end_frames(true_dofs[scored])])
        extra = goal_runs(model, truth[scored, -1], true_orientations if orientation else None,
                          truth[scored, 1] if hint else None, max_iterations)
        runs.update(extra)
        order = order[:2] + list(extra) + order[2:]
    methods = {name: score(model, runs[name], truth[scored], true_orientations) for name in order}
    limb = model.limb
    results = {
        "model": model.model_id,
        "limb_length": limb.limb_length,
        "inner_joints": list(limb.joint_names[1:]),
        "tolerance": model.default_tolerance,
        "max_iterations": int(max_iterations),
        "frames_scored": int(len(scored)),
        "frames_total": int(len(truth)),
        "heldout": [{"path": str(c.path), "name": c.name, "sha256": c.sha256, "frames": int(len(c.dofs)),
                     "bone_scale": c.bone_scale} for c in clips],
        "heldout_truth": {
            "outside_limits_pct": outside_limits_pct(model, true_dofs[scored]),
            "targets_in_reach_grid_pct": float(model.workspace.contains(truth[scored, -1]).mean() * 100.0),
        },
        "methods": order,
    }
    results.update(methods)
    return results, runs, scored


# --- output -------------------------------------------------------------------------------------

def _f(value, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown_table(results: dict) -> str:
    inner = ", ".join(results["inner_joints"]) or "none"
    oriented = any("orientation_error_deg" in results[name] for name in results["methods"])
    extra_head = " orientation error mean ° | ≤ 0.1 % and ≤ 1° % |" if oriented else ""
    lines = [
        f"| method | frames | end effector mean % | end effector p95 % | inner joints mean % "
        f"| inner joints p95 % |{extra_head} outside limits % | µs per solve (median) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |" + (" ---: | ---: |" if oriented else "") + " ---: | ---: |",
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
            f"| {_f(ij['p95'])} |{extra} {_f(m['outside_limits_pct'], 1)} "
            f"| {m['us_per_solve_median']:.{time_digits}f} |"
        )
    truth = results["heldout_truth"]
    names = ", ".join(c["name"] for c in results["heldout"])
    lines += [
        "",
        f"{results['model']} on {names}: {results['frames_scored']} of {results['frames_total']} frames scored; "
        f"errors in % of the limb length ({results['limb_length']:.4g}); inner joints: {inner}. "
        f"The held-out truth itself has {truth['outside_limits_pct']:.1f} % of its joints outside their limits "
        "(counted per frame and joint).",
    ]
    for name in results["methods"]:
        for note in results[name].get("notes", []):
            lines.append(f"Note: {note}.")
    return "\n".join(lines)


def _require_report_extra() -> None:
    missing = []
    for module in ("matplotlib", "minisom"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        raise UsageError(
            f"--report needs the 'report' extra ({', '.join(missing)} not installed): pip install 'iik[report]'"
        )


def run(args) -> int:
    if args.frames is not None and args.frames < 1:
        raise UsageError("--frames must be at least 1")
    if args.ikpy_frames < 0:
        raise UsageError("--ikpy-frames must not be negative")
    if args.max_iterations < 0:
        raise UsageError("--max-iterations must not be negative")
    if args.report is not None:
        _require_report_extra()
        if args.report.exists() and not args.report.is_dir():
            raise UsageError(f"--report {args.report}: not a directory")
    for path in list(args.heldout) + list(args.train or []):
        if not path.is_file():
            raise UsageError(f"{path}: no such file")
    if args.stream and (args.orientation or args.hint or args.report is not None or args.frames is not None):
        raise UsageError("--stream scores whole clips in order; it does not combine with --orientation, --hint, "
                         "--report or --frames")
    if any(k < 1 for k in args.steps):
        raise UsageError("--steps must be at least 1")
    if args.noise is not None and not (args.noise >= 0 and args.noise < 100):
        raise UsageError("--noise must be a percentage of the limb length in [0, 100)")
    model = open_model(models_dir_of(args), args.model)
    notices: list[str] = []

    def log(message: str) -> None:
        notices.append(message)
        print(f"iik eval: {message}", file=sys.stderr, flush=True)

    if args.train and args.report is None:
        log("--train only feeds the report's UPM vs. SOM picture; without --report it is not used")
    clips, warnings = load_heldout(model, args.heldout)
    for warning in warnings:
        print(f"iik eval: WARNING: {warning}", file=sys.stderr, flush=True)
    for note in actor_notes(clips):
        log(note)
    started = time.perf_counter()
    if args.stream:
        return _run_stream(args, model, clips, warnings, notices, started)
    results, runs, scored = evaluate(model, clips, args.frames, args.ikpy_frames or 0, args.max_iterations, log,
                                     orientation=args.orientation, hint=args.hint)
    results["warnings"] = list(warnings)
    results["notices"] = notices
    results["seconds"] = time.perf_counter() - started
    if args.report is not None:
        from .report import write_report

        results["report"] = write_report(model, clips, results, runs, scored, args.report,
                                         train=args.train, log=log, max_iterations=args.max_iterations)
    tail = "" if args.report is None else "\n\n" + report_summary(results["report"])
    return _print(args, results, warnings, markdown_table(results) + tail, actor_notes(clips))


def _print(args, results: dict, warnings: list[str], table: str, notes: list[str]) -> int:
    """One JSON document with ``--json``, else the hold-out warnings, the table and its notes."""
    if args.json:
        print(json.dumps(results, allow_nan=False))
        return 0
    for warning in warnings:
        print(f"**WARNING: not a hold-out test.** {warning}.\n")
    print(table)
    for note in notes:
        print(f"Note: {note}.")
    return 0


def _run_stream(args, model, clips, warnings, notices, started) -> int:
    from .streaming import evaluate_stream, stream_table

    results = evaluate_stream(model, clips, tuple(args.steps), args.noise, args.seed, args.max_iterations)
    results["warnings"] = list(warnings)
    results["notices"] = notices
    results["seconds"] = time.perf_counter() - started
    return _print(args, results, warnings, stream_table(results), actor_notes(clips))


def report_summary(report: dict) -> str:
    lines = [f"Report pictures in {report['directory']}:"]
    for figure in report["figures"]:
        lines.append(f"- {figure['file']}: {figure['summary']}")
    for note in report.get("notes", []):
        lines.append(f"Note: {note}")
    return "\n".join(lines)
