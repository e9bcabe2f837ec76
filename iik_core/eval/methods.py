"""The methods ``iik eval`` compares, each answering every scored target alone.

``iik`` (the expected posture, unrefined), ``iik+refine`` (it refined by the model's limited
CCD, soft limits), ``iik+refine strict`` (the same inside the joint regions), the motion-database baselines of :mod:`.database` (``frame``, ``frame+refine``,
``knn-mean+refine``; when the model file keeps its training frames or ``--train`` names them),
``ccd_free``, ``ccd_limited``, ``fabrik`` and ``ikpy`` (when installed; :mod:`.peers`). Every
iterative method gets the same tolerance (the model's default, 0.0001 × limb length) and the
same iteration limit.
"""
from __future__ import annotations

import time

import numpy as np

from .database import FrameDatabase
from .heldout import HeldOutClip, evenly
from .scores import MethodRun, limit_excess_deg, outside_limits_pct, score

METHODS = ("iik", "iik+refine", "iik+refine strict", "frame", "frame+refine", "knn-mean+refine", "ccd_free", "ccd_limited", "fabrik",
           "ikpy")
DEFAULT_IKPY_FRAMES = 100  # ikpy costs tens of milliseconds a solve
DEFAULT_MAX_ITERATIONS = 100
_count = [0]  # methods run so far, for the progress lines


def _timed(fn, targets: np.ndarray):
    """``fn(target)`` for every target, with the wall time of each call in microseconds."""
    return _timed_indexed(lambda i, target: fn(target), targets)


def run_methods(model, targets: np.ndarray, max_iterations: int = DEFAULT_MAX_ITERATIONS,
                ikpy_frames: int | None = DEFAULT_IKPY_FRAMES, log=None, database=None) -> dict[str, MethodRun]:
    """Every available method on every target (ikpy on an evenly spaced subset; the database
    rows with a :class:`~.database.FrameDatabase`)."""
    from .peers import Fabrik, IkpyPeer, ccd, free_kinematics, ikpy_available
    from ..solver import Solver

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
    found, micros = _timed(lambda t: solver.solve(t, refine=True, max_iterations=max_iterations, limits="strict"),
                           targets)
    runs["iik+refine strict"] = MethodRun("iik+refine strict", every, np.array([s.dofs for s in found]),
                                          np.array([s.positions for s in found]), micros,
                                          np.array([s.iterations for s in found]))
    if database is not None:
        runs.update(database_runs(model, solver, database, targets, max_iterations))
    elif log is not None:
        log("the model file keeps no training frames and --train names none: the frame, frame+refine and "
            "knn-mean+refine rows are left out (retrain the model, or pass --train CLIP.bvh ...)")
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
    from ..solver import Solver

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


# Called with a line before each method's run (``iik eval`` prints it on stderr): a run over
# thousands of frames, ikpy and the report's pictures take minutes, and silence reads as a hang.
progress = None


def _timed_indexed(fn, targets: np.ndarray):
    """``fn(i, target)`` for every target, with the wall time of each call in microseconds."""
    if progress is not None:
        progress(f"method {_count[0] + 1}: {len(targets)} targets")
        _count[0] += 1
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
             log=None, orientation: bool = False, hint: bool = False,
             train=None) -> tuple[dict, dict[str, MethodRun], np.ndarray]:
    """Score every method; returns the JSON-able results, the raw runs and the scored indices.

    With ``orientation`` / ``hint``, rows with each frame's true end-effector orientation and/or
    true first inner joint as the hint are added, and every row reports its orientation error
    against the true one.
    """
    from ..kinematics import frame_quaternion

    truth = np.concatenate([c.positions for c in clips])
    true_dofs = np.concatenate([c.dofs for c in clips])
    scored = evenly(len(truth), frames)
    runs = run_methods(model, truth[scored, -1], max_iterations, ikpy_frames, log, FrameDatabase.of(model, train))
    order = [name for name in METHODS if name in runs]
    true_orientations = None
    if orientation or hint:
        true_orientations = np.array([frame_quaternion(f) for f in model.limb.end_frames(true_dofs[scored])])
        extra = goal_runs(model, truth[scored, -1], true_orientations if orientation else None,
                          truth[scored, 1] if hint else None, max_iterations)
        runs.update(extra)
        order = order[:3] + list(extra) + order[3:]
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
            "limit_excess_deg_mean": float(limit_excess_deg(model, true_dofs[scored]).mean()),
            "targets_in_reach_grid_pct": float(model.workspace.contains(truth[scored, -1]).mean() * 100.0),
        },
        "methods": order,
    }
    results.update(methods)
    return results, runs, scored


def database_runs(model, solver, database, targets: np.ndarray, max_iterations: int) -> dict[str, MethodRun]:
    """The motion-database rows (:mod:`.database`): the nearest frame as it is, and the nearest
    frame and the k-nearest mean each refined by the model's own refinement."""
    every = np.arange(len(targets))
    space = model.space
    runs = {}
    found, micros = _timed(database.nearest_frame, targets)
    dofs = space.to_channels(np.array(found))
    runs["frame"] = MethodRun("frame", every, dofs, model.limb.forward(dofs), micros)
    for name, start in (("frame+refine", database.nearest_frame), ("knn-mean+refine", database.knn_mean)):
        found, micros = _timed(lambda t, start=start: solver.refine(t, space.to_channels(start(t)),
                                                                    max_iterations=max_iterations), targets)
        runs[name] = MethodRun(name, every, np.array([s.dofs for s in found]), np.array([s.positions for s in found]),
                               micros, np.array([s.iterations for s in found]))
    return runs
