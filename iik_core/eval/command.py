"""``iik eval``: the command; what it scores is in the wing's other modules.

The truth, targets and scores: :mod:`.heldout` and :mod:`.scores`; the methods: :mod:`.methods`
(baselines in :mod:`.peers` and :mod:`.database`); ``--stream``: :mod:`.tracked`; ``--report``:
:mod:`.report`.

Heavy imports (the solvers, matplotlib, minisom, ikpy) happen inside the handler, so listing
the ``iik`` commands stays fast and works without the ``report`` extra.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..cli import UsageError, add_models_dir, models_dir_of, open_model
from .heldout import actor_notes, load_heldout
from .methods import DEFAULT_IKPY_FRAMES, DEFAULT_MAX_ITERATIONS, evaluate
from .scores import markdown_table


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
                   help="the training clips: the motion-database rows (default: the training frames the model "
                        "file keeps) and the report's UPM vs. SOM comparison (default: the model's training clips, "
                        "found by sha256)")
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
                   help="also score with each frame's true end-effector orientation as part of the target (with --stream: "
                        "stateless and tracked rows asked it every frame, as a VR hand is)")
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
    if args.stream and (args.hint or args.report is not None or args.frames is not None):
        raise UsageError("--stream scores whole clips in order; it does not combine with --hint, --report or "
                         "--frames")
    if any(k < 1 for k in args.steps):
        raise UsageError("--steps must be at least 1")
    if args.noise is not None and not (args.noise >= 0 and args.noise < 100):
        raise UsageError("--noise must be a percentage of the limb length in [0, 100)")
    model = open_model(models_dir_of(args), args.model)
    notices: list[str] = []

    def log(message: str) -> None:
        notices.append(message)
        print(f"iik eval: {message}", file=sys.stderr, flush=True)

    clips, warnings = load_heldout(model, args.heldout)
    for warning in warnings:
        print(f"iik eval: WARNING: {warning}", file=sys.stderr, flush=True)
    for note in actor_notes(clips):
        log(note)
    started = time.perf_counter()
    from . import methods

    methods.progress = lambda line: print(f"iik eval: {line}, {time.perf_counter() - started:.1f} s so far",
                                          file=sys.stderr, flush=True)
    if args.stream:
        return _run_stream(args, model, clips, warnings, notices, started)
    results, runs, scored = evaluate(model, clips, args.frames, args.ikpy_frames or 0, args.max_iterations, log,
                                     orientation=args.orientation, hint=args.hint, train=args.train)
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
    from .tracked import evaluate_stream, stream_table

    results = evaluate_stream(model, clips, tuple(args.steps), args.noise, args.seed, args.max_iterations,
                              orientation=args.orientation)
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
