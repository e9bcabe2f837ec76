"""The ``iik`` command: train, solve, models (and commands that other packages register).

Further subcommands come from the ``iik.commands`` entry-point group: each entry is a
``register(subparsers)`` function that adds a parser with a ``handler`` default. That is how
``iik serve`` joins without the core importing any web code.

Errors are one line on standard error and a non-zero exit code, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from importlib.metadata import PackageNotFoundError, entry_points, version
from pathlib import Path

from . import folders
from .bvh import BVHError
from .limits import RangeFileError
from .model_file import EXTENSION, ModelFileError, load_model, model_path, read_metadata, save_model
from .posture_map import NEURON_BOUND, UPMParams

MODEL_PART = folders.MODEL_PART
END_SITE = "end-site"
SHIPPED_MODELS_DIR = folders.SHIPPED_MODELS_DIR
TRACK_NAME = re.compile(r"[A-Za-z0-9_.:-]{1,64}")  # as the stream's track names
MODELS_DIR_RULE = "$IIK_MODELS_DIR, else ./models if it exists, else the shipped models"
MODELS_DIR_FORM = f"DIR, or several as DIR{folders.SEPARATOR}DIR (the first folder wins on equal model ids)"


class UsageError(ValueError):
    """A problem with what the user asked for; printed as one line."""


def default_models_dirs() -> list[Path]:
    """The one default every command (``iik serve`` included) uses: see ``MODELS_DIR_RULE``."""
    env = os.environ.get("IIK_MODELS_DIR", "")
    if not env.replace(folders.SEPARATOR, "").strip():
        return [fallback_models_dir()]
    return folders.split(env, "IIK_MODELS_DIR")


def fallback_models_dir() -> Path:
    """Without ``$IIK_MODELS_DIR``: ``./models`` when it exists (the contract's default), else the shipped models."""
    local = Path("models")
    if local.is_dir() or not SHIPPED_MODELS_DIR.is_dir():
        return local
    return SHIPPED_MODELS_DIR


def add_models_dir(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--models-dir", default=None, metavar="DIR",
        help=f"models folder: {MODELS_DIR_FORM} (default: {MODELS_DIR_RULE})",
    )


def models_dir_of(args: argparse.Namespace) -> list[Path]:
    """The models folders a command reads, in order: ``--models-dir``, else the default."""
    try:
        if args.models_dir is not None:
            return folders.split(str(args.models_dir), "--models-dir")
        return default_models_dirs()
    except folders.FoldersError as err:
        raise UsageError(str(err)) from None


def _listed(models_dirs) -> str:
    return folders.join(_as_folders(models_dirs))


def _as_folders(models_dirs) -> list[Path]:
    return [Path(models_dirs)] if isinstance(models_dirs, (str, Path)) else [Path(d) for d in models_dirs]


def where(models_dirs, args: argparse.Namespace | None = None) -> str:
    """How a message names the models folders: which ones, and how to choose others."""
    named = _listed(models_dirs)
    if args is not None and getattr(args, "models_dir", None) is not None:
        return f"{named} (from --models-dir)"
    source = "$IIK_MODELS_DIR" if os.environ.get("IIK_MODELS_DIR", "").strip() else f"the default: {MODELS_DIR_RULE}"
    return f"{named} ({source}; choose another with --models-dir DIR)"


def check_folders_exist(models_dirs, args: argparse.Namespace | None = None) -> None:
    """A usage error naming the first folder that does not exist (a typo would otherwise serve nothing)."""
    dirs = _as_folders(models_dirs)
    for folder in dirs:
        if not folder.is_dir():
            if len(dirs) == 1:
                raise UsageError(f"models directory {where(dirs, args)} does not exist")
            raise UsageError(f"models folder {folder} does not exist (one of {where(dirs, args)})")


def parse_model_id(text: str) -> tuple[str, str]:
    parts = text.split("/")
    if len(parts) != 2 or not all(p and MODEL_PART.match(p) for p in parts):
        raise UsageError(f"model id {text!r} must be SKELETON/LIMB, each part matching [a-z0-9_-]{{1,64}}")
    return parts[0], parts[1]


def model_file_of(models_dirs, model_id: str, args: argparse.Namespace | None = None) -> Path:
    """The file answering for ``model_id``: the first folder's that holds it."""
    skeleton, limb = parse_model_id(model_id)
    dirs = _as_folders(models_dirs)
    for folder in dirs:
        path = model_path(folder, skeleton, limb)
        if path.is_file():
            return path
    if not any(folder.is_dir() for folder in dirs):
        if len(dirs) == 1:
            raise UsageError(f"no model {model_id}: models directory {where(dirs, args)} does not exist")
        raise UsageError(f"no model {model_id}: none of the models folders {where(dirs, args)} exists")
    known = ", ".join(sorted(m for m, _ in find_models(dirs))) or "none"
    raise UsageError(f"no model {model_id} in {where(dirs, args)}; available: {known}")


def open_model(models_dirs, model_id: str, args: argparse.Namespace | None = None):
    return load_model(model_file_of(models_dirs, model_id, args))


def find_models(models_dirs) -> list[tuple[str, Path]]:
    """``(model id, path)`` of the file answering for every model id (the first folder's)."""
    return [(f.model_id, f.path) for f in folders.resolve(_existing(models_dirs)).winners]


def scan_models(models_dirs) -> tuple[list[tuple[str, Path]], list[tuple[Path, str]]]:
    """The usable model files, and ``(path, reason)`` for every ``*.iikm`` that ``iik serve`` skips by its name or place."""
    resolution = folders.resolve(_existing(models_dirs))
    return [(f.model_id, f.path) for f in resolution.winners], [(m.path, m.reason) for m in resolution.misplaced]


def _existing(models_dirs) -> list[Path]:
    return [folder for folder in _as_folders(models_dirs) if folder.is_dir()]


def end_effector_of(name: str, chain: list[str]) -> str:
    """``end-site``, a joint name, or the API's form ``LASTJOINT/end-site`` (checked against the chain)."""
    head, slash, tail = name.rpartition("/")
    if not slash:
        return name
    if tail.lower() != END_SITE:
        raise UsageError(f"--end-effector {name!r}: give a joint name, {END_SITE}, or JOINT/{END_SITE}")
    if chain and head != chain[-1]:
        raise UsageError(f"--end-effector {name!r} names the End Site of {head}, but the chain ends at {chain[-1]}")
    return END_SITE


# --- train --------------------------------------------------------------------------------------

def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train a posture map from BVH files and write a model")
    p.add_argument("files", nargs="+", type=Path, metavar="FILE.bvh")
    p.add_argument("--skeleton", required=True)
    p.add_argument("--limb", required=True)
    p.add_argument("--chain", required=True, help="comma-separated joint names, first to last")
    p.add_argument("--end-effector", required=True, help="the last chain joint's child joint, or end-site")
    p.add_argument("--dof-ranges", type=Path, default=None,
                   help="JSON file limiting the named joints by channel ranges instead of their learned regions")
    p.add_argument("--skeleton-from", type=Path, default=None, metavar="FILE.bvh",
                   help="take the model's bones from this file (default: the first training file); clips of "
                        "other actors are replayed on them")
    add_models_dir(p)
    defaults = UPMParams()
    g = p.add_argument_group("UPM options (defaults: the paper's)")
    g.add_argument("--radius", type=float, default=defaults.radius, help="maximum neuron radius R, degrees")
    g.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    g.add_argument("--learning-rate-step", type=float, default=defaults.learning_rate_step)
    g.add_argument("--neighbourhood", type=int, default=defaults.neighbourhood)
    g.add_argument("--neighbourhood-step", type=int, default=defaults.neighbourhood_step)
    g.add_argument("--max-neurons", type=int, default=defaults.max_neurons,
                   help=f"cap on the map's size (default: one neuron per training frame, at most {NEURON_BOUND:,}; "
                        "see docs/training.md)")
    g.add_argument("--neighbour-decay", type=float, default=defaults.neighbour_decay)
    g.add_argument("--links-per-birth", type=int, default=defaults.links_per_birth)
    g.add_argument("--seed", type=int, default=defaults.seed)
    d = p.add_argument_group("what the data's numbers mean (BVH records neither; stated in the model detail)")
    d.add_argument("--units", default=None, metavar="NAME", help="length unit of the data, e.g. metres, centimetres")
    d.add_argument("--metres-per-unit", type=float, default=None, metavar="X")
    d.add_argument("--up", default=None, metavar="AXIS", help="the data's up axis: +X -X +Y -Y +Z -Z")
    d.add_argument("--forward", default=None, metavar="AXIS",
                   help="the way the character faces at rest (a negative axis as --forward=-X)")
    d.add_argument("--data", default=None, metavar="TEXT", help="where the data comes from")
    p.set_defaults(handler=_train)


def _train(args) -> int:
    from .model import DataSource, load_training_data, train_model

    skeleton, limb = parse_model_id(f"{args.skeleton}/{args.limb}")
    out_dir = train_models_dir(args)  # before the training: a refusal must not come minutes later
    chain = [name.strip() for name in args.chain.split(",") if name.strip()]
    params = UPMParams(
        radius=args.radius, learning_rate=args.learning_rate, learning_rate_step=args.learning_rate_step,
        neighbourhood=args.neighbourhood, neighbourhood_step=args.neighbourhood_step,
        max_neurons=args.max_neurons, neighbour_decay=args.neighbour_decay,
        links_per_birth=args.links_per_birth, seed=args.seed,
    )
    end_effector = end_effector_of(args.end_effector, chain)
    start = time.perf_counter()
    try:
        data = load_training_data(args.files, chain, end_effector, skeleton_from=args.skeleton_from)
    except BVHError as err:
        if end_effector != END_SITE and "unknown joint" in str(err) and end_effector in str(err):
            last = chain[-1] if chain else "JOINT"
            raise UsageError(f"{err}; an End Site is named {END_SITE} (or {last}/{END_SITE}, as the API reports it)") from None
        raise
    source = DataSource(args.units, args.metres_per_unit, args.up, args.forward, args.data)
    try:
        source.check()
    except ValueError as err:
        raise UsageError(str(err)) from None
    for warning in data.warnings:
        print(f"iik train: warning: {warning}", file=sys.stderr)
    model = train_model(skeleton, limb, data, params, range_override=args.dof_ranges, source=source,
                        progress=True)
    target = model_path(out_dir, skeleton, limb)
    if target.exists():
        # Say so: the default directory may be the shipped models, and a model is replaced whole.
        print(f"iik train: replacing the existing model {target}", file=sys.stderr)
    path = save_model(model, target)
    seconds = time.perf_counter() - start
    audit = model.audit
    validity = "all within R of a training posture" if audit["valid"] else (
        f"{audit['neurons_beyond_radius']} farther than R from every training posture")
    if audit.get("reached_cap"):
        print(f"iik train: warning: the map reached its cap of {audit['cap']:,} neurons, so part of the data is "
              f"covered more coarsely than --radius {params.radius:g} asks; pass a larger --max-neurons "
              f"(e.g. --max-neurons {2 * audit['cap']}) or a larger --radius", file=sys.stderr)
    skeleton_file = Path(args.skeleton_from or args.files[0]).name
    scales = ", ".join(f"{c.name} {c.bone_scale:.3f}" for c in model.clips)
    print(
        f"{model.model_id}: {data.frames} frames from {len(args.files)} file(s), "
        f"{model.posture_map.n_neurons} neurons ({validity}), {model.limb.dof} DOF, "
        f"{seconds:.2f} s -> {path}; bones of {skeleton_file}, bone scale per clip: {scales}"
    )
    return 0


def train_models_dir(args: argparse.Namespace) -> Path:
    """Where ``iik train`` writes: the first models folder that is not the shipped models (with
    no ``--models-dir`` nor ``$IIK_MODELS_DIR``, ``./models``, created if need be). The shipped
    models are written only when asked by path: ``--models-dir`` naming that folder alone."""
    explicit = args.models_dir is not None
    dirs = models_dir_of(args) if explicit or os.environ.get("IIK_MODELS_DIR", "").strip() else [Path("models")]
    mine = [folder for folder in dirs if not folders.is_shipped(folder)]
    if mine:
        if mine[0] != dirs[0]:
            print(f"iik train: writing into {mine[0]}, the first models folder that is not the shipped models "
                  f"({dirs[0]} is left as it is)", file=sys.stderr)
        return mine[0]
    if explicit and len(dirs) == 1:
        return dirs[0]
    shipped = dirs[0]
    raise UsageError(f"{shipped} is the shipped models folder ({SHIPPED_MODELS_DIR}): iik train writes there only when "
                     f"asked with --models-dir {shipped} alone; give a folder of your own, e.g. --models-dir my-models "
                     f"(iik serve --models-dir my-models{folders.SEPARATOR}{shipped} serves both)")


# --- solve --------------------------------------------------------------------------------------

def _add_solve(sub) -> None:
    p = sub.add_parser("solve", help="answer a limb-space target with a posture (JSON)")
    p.add_argument("model", metavar="S/L")
    p.add_argument("target", nargs="*", type=float, metavar="X Y Z")
    p.add_argument("--stdin", action="store_true", help="read one JSON [x, y, z] per line")
    p.add_argument("--track", default=None, metavar="NAME",
                   help="with --stdin: the lines are consecutive frames of one motion, each answered tracked from the "
                        "line before's answer, as the stream's track NAME (e.g. iik targets CLIP.bvh --model S/L | "
                        "iik solve S/L --stdin --track clip)")
    p.add_argument("--refine", action="store_true", help="pull the posture exactly onto the target")
    p.add_argument("--candidates", type=int, default=None, metavar="K", help="up to K distinct postures")
    p.add_argument("--max-distance", type=float, default=None, help="candidates: end-effector radius")
    p.add_argument("--tolerance", type=float, default=None)
    p.add_argument("--max-iterations", type=int, default=None)
    p.add_argument("--orientation", type=float, nargs=4, default=None, metavar=("W", "X", "Y", "Z"),
                   help="wanted limb-space rotation of the end-effector frame (unit quaternion)")
    p.add_argument("--hint", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="limb-space point toward which the knee or elbow should lie")
    p.add_argument("--limits", choices=("soft", "strict"), default="soft",
                   help="refined and tracked answers: soft (default) meets a reachable target just beyond the "
                        "learned joint regions where no posture inside does; strict stays inside")
    add_models_dir(p)
    p.set_defaults(handler=_solve)


def _solve(args) -> int:
    from .serialize import solution_to_dict
    from .solver import Solver

    if args.stdin == bool(args.target):
        raise UsageError("give either a target X Y Z or --stdin")
    if args.target and len(args.target) != 3:
        raise UsageError(f"a target needs 3 coordinates, got {len(args.target)}")
    if args.stdin and args.candidates is not None:
        raise UsageError("--candidates answers one target; it does not combine with --stdin")
    if args.candidates is not None and args.candidates < 1:
        raise UsageError("--candidates must be at least 1")
    if args.track is not None and not args.stdin:
        raise UsageError("--track replays frames read with --stdin; give --stdin too (one target alone is not tracked)")
    if args.track is not None and args.candidates is not None:
        raise UsageError("--track and --candidates do not combine: a track's frame has one answer")
    if args.track is not None and not TRACK_NAME.fullmatch(args.track):
        raise UsageError(f"--track {args.track[:80]!r}: a track name holds 1 to 64 characters of A-Z a-z 0-9 _ . : -")
    model = open_model(models_dir_of(args), args.model, args)
    solver = Solver(model)
    goal = {"limits": args.limits}
    if args.orientation is not None:
        goal["orientation"] = args.orientation
    if args.hint is not None:
        goal["hint"] = args.hint

    track = {"previous": None}  # the line before's dofs, with --track

    def answer(target) -> dict:
        if args.track is not None:
            # As the stream's tracked frames: the first refined, each later one from the last answer.
            solution = solver.solve(target, True, args.tolerance, args.max_iterations, previous=track["previous"], **goal)
            track["previous"] = solution.dofs  # only once answered: a bad line leaves the track as it was
            return _with_limit_warning(model, solution)
        if args.candidates is not None:
            found = solver.candidates(target, args.candidates, args.max_distance, **goal)
            return {"candidates": [solution_to_dict(model.limb, s) for s in found]}
        solution = solver.solve(target, args.refine, args.tolerance, args.max_iterations, **goal)
        return _with_limit_warning(model, solution)

    warn = _target_warner(model)
    if not args.stdin:
        out = answer(args.target)
        warn(args.target, out)
        print(json.dumps(out))
        return 0
    return _solve_lines(answer, warn)


def _with_limit_warning(model, solution) -> dict:
    """A Solution dict; one that soft limits let leave a joint's region carries the warning HTTP
    gives it."""
    from .serialize import limit_warning, solution_to_dict

    out = solution_to_dict(model.limb, solution)
    if solution.outside_joint >= 0:
        out["warnings"] = [limit_warning(model.limb, solution.outside_joint, solution.limit_excess_deg)]
    return out


def _target_warner(model):
    """``warn(target, answer)``: prints on standard error the warnings HTTP would give the same
    answer (a target far outside the reach, or in another unit). The words come from the
    ``iik.warnings`` entry point (the service's, so that both say the same); without one, nothing."""
    found = [entry for entry in entry_points(group="iik.warnings") if entry.name == "targets"]
    try:
        warnings_of = found[0].load() if found else None
    except ImportError:
        warnings_of = None

    def warn(target, out: dict, line: int | None = None) -> None:
        solution = out["candidates"][0] if out.get("candidates") else out
        if "reachable" not in solution:
            return
        at = f"line {line}: " if line is not None else ""
        for warning in solution.get("warnings", []):  # the answer's own (soft limits)
            print(f"iik solve: warning: {at}{warning}", file=sys.stderr)
        if warnings_of is None:
            return
        for warning in warnings_of(model, target, solution):
            print(f"iik solve: warning: {at}{warning}", file=sys.stderr)
    return warn


def _solve_lines(answer, warn) -> int:
    """One answer per input line, in order; a bad line gets an error object, the rest go on."""
    failures = 0
    for number, line in enumerate(sys.stdin, start=1):
        try:
            if not line.strip():
                # Still one answer per input line: pairing lines with answers must not shift.
                raise ValueError("blank line; expected a JSON array of 3 numbers")
            target = json.loads(line)
            if not (isinstance(target, list) and len(target) == 3
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in target)):
                raise ValueError("expected a JSON array of 3 numbers")
            out = answer(target)
            warn(target, out, number)
        except ValueError as err:
            failures += 1
            message = f"line {number}: {str(err).splitlines()[0][:200]}"
            print(f"iik solve: {message}", file=sys.stderr)
            out = {"error": {"line": number, "message": message}}
        print(json.dumps(out), flush=True)
    return 1 if failures else 0


# --- models -------------------------------------------------------------------------------------

def _add_targets(sub) -> None:
    p = sub.add_parser("targets", help="a BVH clip's limb-space targets for a model, one JSON [x, y, z] per frame",
                       description="Plays the clip's rotations of the model's chain on the model's own bones and prints "
                                   "each frame's end-effector position in the model's limb space: the targets that "
                                   "iik solve --stdin (--track NAME) or a client would send for that motion.")
    p.add_argument("clip", metavar="CLIP.bvh")
    p.add_argument("--model", required=True, metavar="S/L", help="the model whose limb the clip drives")
    p.add_argument("--output", default=None, metavar="FILE", help="write there instead of standard output")
    add_models_dir(p)
    p.set_defaults(handler=_targets)


def _targets(args) -> int:
    from .bvh import read_bvh
    from .skeleton import Limb

    model = open_model(models_dir_of(args), args.model, args)
    limb = model.limb
    motion = read_bvh(args.clip)
    clip_limb = Limb.from_motion(motion, limb.joint_names, limb.end_effector)
    clip_limb.transfer_to(limb, f"clip {args.clip}")  # refuses a clip whose chain joints are of another kind
    ends = limb.replay(clip_limb, clip_limb.raw_dofs(motion))[:, -1, :]  # the clip's rotations on the model's bones
    lines = "".join(json.dumps(point) + "\n" for point in ends.tolist())
    if args.output is None:
        sys.stdout.write(lines)
    else:
        Path(args.output).write_text(lines)
        print(f"iik targets: {len(ends)} frames of {args.clip} for {model.model_id} -> {args.output}", file=sys.stderr)
    return 0


def _add_models(sub) -> None:
    p = sub.add_parser("models", help="list the models in the models folders")
    p.add_argument("--json", action="store_true", help="print a JSON document")
    add_models_dir(p)
    p.set_defaults(handler=_models)


def _models(args) -> int:
    models_dirs = models_dir_of(args)
    check_folders_exist(models_dirs, args)
    resolution = folders.resolve(models_dirs)
    rows, problems = [], [f"{m.path}: {m.reason}" for m in resolution.misplaced]
    for found in resolution.winners:
        try:
            meta = read_metadata(found.path)
        except (ModelFileError, OSError, ValueError) as err:
            problems.append(f"{found.path}: {err}")
            continue
        rows.append({
            "id": found.model_id, "joints": meta["joints"], "end_effector": _end_effector_label(meta),
            "dof": sum(len(c) for c in meta["channels"]), "neurons": meta["audit"]["neurons"],
            "limb_length": meta["limb_length"], "path": str(found.path), "folder": str(found.folder),
        })
    shadowed = [{"id": other.model_id, "path": str(other.path), "by": str(winner.path)}
                for other, winner in resolution.shadowed]
    for problem in problems:
        print(f"iik models: skipped {problem}", file=sys.stderr)
    for entry in shadowed:
        print(f"iik models: {entry['path']} is shadowed by {entry['by']} (the first folder wins on equal model ids)",
              file=sys.stderr)
    if args.json:
        print(json.dumps({"models": rows, "shadowed": shadowed}))
    elif not rows:
        print(f"no models in {where(models_dirs, args)}")
    else:
        several = len(models_dirs) > 1
        print(f"{'model':<24} {'dof':>4} {'neurons':>8} {'limb length':>12}  joints -> end effector"
              + ("  [folder]" if several else ""))
        for r in rows:
            print(f"{r['id']:<24} {r['dof']:>4} {r['neurons']:>8} {r['limb_length']:>12.4g}  "
                  f"{', '.join(r['joints'])} -> {r['end_effector']}" + (f"  [{r['folder']}]" if several else ""))
    return 0


def _end_effector_label(meta: dict) -> str:
    """The end effector as the API reports it: a joint name, or ``LASTJOINT/end-site``."""
    end = meta["end_effector"]
    return f"{meta['joints'][-1]}/{END_SITE}" if end == END_SITE and meta.get("joints") else end


# --- entry point --------------------------------------------------------------------------------

class Parser(argparse.ArgumentParser):
    """Argument mistakes as one line naming the problem (not argparse's usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _installed_version() -> str:
    """The installed package's version (as ``pip show iik``), or say that it is not installed."""
    try:
        return version("iik")
    except PackageNotFoundError:
        return "(not installed as a package: run from a source tree)"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="iik", description="Natural-posture inverse kinematics from motion capture.")
    parser.add_argument("--version", action="version", version=f"iik {_installed_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_train(sub)
    _add_solve(sub)
    _add_models(sub)
    _add_targets(sub)
    for entry in entry_points(group="iik.commands"):
        try:
            register = entry.load()
        except ImportError as err:
            print(f"iik: command {entry.name!r} is unavailable ({err})", file=sys.stderr)
            continue
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (UsageError, BVHError, ModelFileError, RangeFileError) as err:
        print(f"iik {args.command}: {err}", file=sys.stderr)
    except (ValueError, OSError) as err:
        print(f"iik {args.command}: {str(err).splitlines()[0] if str(err) else type(err).__name__}", file=sys.stderr)
    except KeyboardInterrupt:
        print(f"iik {args.command}: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
