"""The pictures of ``iik eval --report DIR``: one PNG per picture, at the top of DIR.

* ``fig6_sweep.png`` (the paper's Fig. 6): a target swept along one horizontal limb-space axis
  through the reachable region, the IIK postures drawn in sequence, and the joint angles along
  the sweep.
* ``fig7_ccd_vs_iik.png`` (the paper's Fig. 7): CCD (no limits, from rest) and IIK (+ refine)
  for the same held-out targets, from three views, joints, targets and the captured posture
  marked.
* ``upm_vs_som.png`` (the paper's Fig. 4/5 claim): the UPM and a classic SOM (minisom) trained
  on the same postures with (about) the same neuron count: where their neurons lie, the share
  farther than R from every real posture, and how much each map changes between two trainings.
* ``streaming.png``: a held-out clip's end-effector path fed frame by frame (tracked and each frame
  alone), the solved joint
  angles against the captured ones, and the largest per-frame jump.

Views assume the BVH convention of Y up (the CMU and DeepMimic data); "front" looks along the
Z axis, "side" along X, "top" down Y.

matplotlib and minisom come from the ``report`` extra and are imported here only.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DPI = 110
UP = 1  # Y up
HORIZONTAL = (0, 2)
AXIS_NAME = "xyz"
VIEWS = (("front", 0, 1), ("side", 2, 1), ("top", 0, 2))
SOM_SIGMAS = (1.0, 3.0, 6.0)  # minisom's default first
SOM_EPOCHS = 10
SWEEP_STEP = 0.05  # of the limb length


def write_report(model, clips, results, runs, scored, out_dir, train=None, log=None,
                 max_iterations: int = 100) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = log or (lambda message: None)
    report = {"directory": str(out_dir), "figures": [], "notes": []}

    figure, details = sweep_figure(model, out_dir / "fig6_sweep.png", max_iterations)
    report["figures"].append(figure)
    report["sweep"] = details

    truth = np.concatenate([c.positions for c in clips])[scored]
    names = [(c.name, i) for c in clips for i in range(len(c.dofs))]
    labels = [f"{names[g][0]} frame {names[g][1]}" if len(clips) > 1 else f"frame {names[g][1]}" for g in scored]
    report["figures"].append(ccd_vs_iik_figure(model, runs, truth, labels, out_dir / "fig7_ccd_vs_iik.png"))

    paths, found_note = training_files(model, [c.path for c in clips], train)
    if found_note:
        report["notes"].append(found_note)
        log(found_note)
    if paths:
        figure, details = upm_vs_som_figure(model, paths, out_dir / "upm_vs_som.png", given=train is not None)
        report["figures"].append(figure)
        report["upm_vs_som"] = details
    else:
        report["upm_vs_som"] = None

    figure, details = streaming_figure(model, clips[0], out_dir / "streaming.png", max_iterations)
    report["figures"].append(figure)
    report["streaming"] = details
    return report


# --- drawing helpers ----------------------------------------------------------------------------

def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=DPI)
    import matplotlib.pyplot as plt

    plt.close(fig)


def _draw_limb(ax, positions, h, v, color, lw=2.2, style="-", alpha=1.0, label=None, joints=True, zorder=3):
    ax.plot(positions[:, h], positions[:, v], style, color=color, lw=lw, alpha=alpha, label=label, zorder=zorder)
    if joints:
        ax.scatter(positions[:-1, h], positions[:-1, v], s=22, color=color, alpha=alpha, zorder=zorder + 1,
                   edgecolors="white", linewidths=0.6)
        ax.scatter(positions[0, h], positions[0, v], s=40, marker="s", color="black", zorder=zorder + 2)


def _limits(points: np.ndarray, h: int, v: int, margin: float):
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo[h] - margin, hi[h] + margin), (lo[v] - margin, hi[v] + margin)


# --- Fig. 6: a target swept along one axis ------------------------------------------------------

def sweep_line(model, step_fraction: float = SWEEP_STEP):
    """Targets along the horizontal axis the map's end effectors spread most on, through their median."""
    ends = model.fk_table.end_effectors
    spread = [np.ptp(ends[:, a]) for a in HORIZONTAL]
    axis = HORIZONTAL[int(np.argmax(spread))]
    centre = np.median(ends, axis=0)
    length = model.limb.limb_length
    step = step_fraction * length
    values = np.arange(centre[axis] - length, centre[axis] + length + step / 2, step)
    line = np.repeat(centre[None], len(values), axis=0)
    line[:, axis] = values
    inside = model.workspace.contains(line)
    # the contiguous reachable run nearest the centre
    middle = int(np.argmin(np.abs(values - centre[axis])))
    if not inside[middle]:
        candidates = np.flatnonzero(inside)
        if candidates.size == 0:
            return axis, line[middle:middle + 1], step
        middle = int(candidates[np.argmin(np.abs(candidates - middle))])
    first = middle
    while first > 0 and inside[first - 1]:
        first -= 1
    last = middle
    while last < len(values) - 1 and inside[last + 1]:
        last += 1
    return axis, line[first:last + 1], step


def sweep_figure(model, path: Path, max_iterations: int):
    import matplotlib.pyplot as plt
    from matplotlib import cm

    from ..solver import Solver

    limb = model.limb
    axis, targets, step = sweep_line(model)
    solver = Solver(model)
    solved = [solver.solve(t, refine=True, max_iterations=max_iterations) for t in targets]
    positions = np.array([s.positions for s in solved])
    dofs = _continuous(model.space, np.array([s.dofs for s in solved]))
    errors = np.array([s.error for s in solved]) / limb.limb_length * 100
    length = limb.limb_length

    fig, (left, right) = plt.subplots(1, 2, figsize=(15, 6.4), gridspec_kw={"width_ratios": [1.1, 1]})
    colours = cm.viridis(np.linspace(0, 1, len(targets)))
    for p, t, c in zip(positions, targets, colours):
        _draw_limb(left, p, axis, UP, c, lw=1.8)
        left.scatter(t[axis], t[UP], marker="x", s=50, color=c, zorder=6, linewidths=2)
    left.set_aspect("equal")
    (xl, yl) = _limits(np.vstack([positions.reshape(-1, 3), targets]), axis, UP, 0.06 * length)
    left.set_xlim(*xl)
    left.set_ylim(*yl)
    left.set_xlabel(f"{AXIS_NAME[axis]} (limb space, sweep axis)")
    left.set_ylabel(f"{AXIS_NAME[UP]} (limb space, up)")
    left.set_title(f"IIK + refine postures, target moved along {AXIS_NAME[axis]}\n"
                   f"{len(targets)} targets, steps of {step:.3g} units ({SWEEP_STEP:.0%} of limb length)")
    left.grid(alpha=0.3)
    sm = cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(targets[0, axis], targets[-1, axis]))
    fig.colorbar(sm, ax=left, label=f"target {AXIS_NAME[axis]}", shrink=0.8)
    handles = [plt.Line2D([], [], color="grey", marker="o", lw=1.8, label=f"limb: joints ●, {limb.joint_names[0]} ■"),
               plt.Line2D([], [], color="grey", marker="x", lw=0, markersize=8, label="target")]
    left.legend(handles=handles, loc="best", fontsize=9)

    x = targets[:, axis]
    styles = ("-", "--", ":")
    joint_colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")
    for j, (name, channels, s) in enumerate(zip(limb.joint_names, limb.channels, limb.dof_slices)):
        for n, channel in enumerate(channels):
            right.plot(x, dofs[:, s.start + n], styles[n % 3], color=joint_colours[j % 5], lw=1.6,
                       marker="os^"[n % 3], markersize=4, label=f"{name} {channel}")
    right.set_xlabel(f"target {AXIS_NAME[axis]} (limb space)")
    right.set_ylabel("joint angle (degrees)")
    right.set_title("Joint angles along the sweep")
    right.grid(alpha=0.3)
    right.legend(fontsize=8, ncol=1, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(f"Fig. 6 — {model.model_id}: one target swept through the reachable region", fontsize=13)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    _save(fig, path)

    jumps = model.space.rotation_changes(dofs).max() if len(dofs) > 1 else 0.0
    details = {
        "axis": AXIS_NAME[axis], "targets": int(len(targets)), "step": float(step),
        "from": float(targets[0, axis]), "to": float(targets[-1, axis]),
        "max_end_effector_error_pct": float(errors.max()),
        "largest_step_change_deg": float(jumps),
    }
    summary = (f"{len(targets)} targets along {AXIS_NAME[axis]} from {targets[0, axis]:.3g} to "
               f"{targets[-1, axis]:.3g} in steps of {step:.3g}; largest rotation of any joint between "
               f"neighbouring targets {jumps:.1f}°")
    return {"file": path.name, "title": "Fig. 6: target sweep, IIK postures in sequence", "summary": summary}, details


# --- Fig. 7: CCD vs IIK -------------------------------------------------------------------------

def ccd_vs_iik_figure(model, runs, truth, labels, path: Path, count: int = 3):
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    limb = model.limb
    length = limb.limb_length
    rows = [("ccd_free", "CCD (no limits, from rest)"), ("iik+refine", "IIK + refine")]
    picks = np.round(np.linspace(0, len(labels) - 1, count + 2)[1:-1]).astype(int)
    colours = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange")
    everything = np.vstack([truth[picks].reshape(-1, 3)] + [runs[m].positions[picks].reshape(-1, 3) for m, _ in rows])
    margin = 0.05 * length
    boxes = [_limits(everything, h, v, margin) for _, h, v in VIEWS]
    ratios = [(xl[1] - xl[0]) / (yl[1] - yl[0]) for xl, yl in boxes]

    fig, axes = plt.subplots(len(rows), len(VIEWS), figsize=(4.6 * sum(ratios) + 4.2, 10.5), squeeze=False,
                             gridspec_kw={"width_ratios": ratios})
    for r, (method, label) in enumerate(rows):
        run = runs[method]
        handles = []
        for k, i in enumerate(picks):
            inner = np.linalg.norm(run.positions[i, 1:-1] - truth[i, 1:-1], axis=-1).mean() / length * 100
            handles.append(Line2D([], [], color=colours[k % len(colours)], marker="o", lw=2.2,
                                  label=f"{labels[i]}: inner joints\n{inner:.1f} % of limb length off"))
        handles += [Line2D([], [], color="0.4", ls="--", lw=1.4, label="captured posture\n(same colour, dashed)"),
                    Line2D([], [], color="0.6", marker="X", lw=0, markersize=10, markeredgecolor="black",
                           label="target (captured\nend effector)"),
                    Line2D([], [], color="black", marker="s", lw=0, label=f"{limb.joint_names[0]} (origin)")]
        for c, ((view, h, v), (xl, yl)) in enumerate(zip(VIEWS, boxes)):
            ax = axes[r, c]
            for k, i in enumerate(picks):
                colour = colours[k % len(colours)]
                _draw_limb(ax, truth[i], h, v, colour, lw=1.3, style="--", alpha=0.55, joints=False, zorder=2)
                _draw_limb(ax, run.positions[i], h, v, colour)
                ax.scatter(truth[i, -1, h], truth[i, -1, v], marker="X", s=120, color=colour,
                           edgecolors="black", linewidths=0.8, zorder=8)
            ax.set_xlim(*xl)
            ax.set_ylim(*yl)
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
            ax.set_xlabel(f"{AXIS_NAME[h]} (limb space)")
            ax.set_ylabel(f"{AXIS_NAME[v]} (limb space)")
            ax.set_title(f"{label}\n{view} view", fontsize=11)
        axes[r, -1].legend(handles=handles, fontsize=9, loc="center left", bbox_to_anchor=(1.04, 0.5))
    fig.suptitle(
        f"Fig. 7 — {model.model_id}: the same held-out targets solved by CCD and by IIK\n"
        "frames picked evenly across the scored clip (not selected)", fontsize=13)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _save(fig, path)
    frames = ", ".join(labels[i] for i in picks)
    return {"file": path.name, "title": "Fig. 7: CCD vs IIK, three views",
            "summary": f"held-out {frames}: CCD (no limits, from rest) vs IIK + refine, front/side/top views"}


# --- UPM vs SOM ---------------------------------------------------------------------------------

def training_files(model, heldout_paths, train=None) -> tuple[list[Path], str | None]:
    """The postures' files: ``--train``, else the model's training clips found by name and sha256."""
    from ..model import file_sha256

    if train:
        return [Path(p) for p in train], None
    places = []
    for p in heldout_paths:
        places.append(Path(p).resolve().parent)
    places.append((Path.cwd() / ".." / "shared" / "mocap").resolve())
    places.append(Path(__file__).resolve().parents[2].parent / "shared" / "mocap")
    found, missing = [], []
    for clip in model.clips:
        hit = None
        for place in dict.fromkeys(places):
            if not place.is_dir():
                continue
            candidates = [place / clip.name] if (place / clip.name).is_file() else []
            candidates += [c for c in place.rglob(clip.name) if c.is_file()]
            for candidate in candidates:
                try:
                    if file_sha256(candidate) == clip.sha256:
                        hit = candidate
                        break
                except OSError:
                    continue
            if hit:
                break
        (found if hit else missing).append(hit or clip.name)
    if not found:
        return [], ("UPM vs. SOM picture left out: none of the model's training clips "
                    f"({', '.join(c.name for c in model.clips)}) was found next to the held-out files or in "
                    "../shared/mocap (give them with --train)")
    note = None
    if missing:
        note = (f"UPM vs. SOM uses {len(found)} of the model's {len(model.clips)} training clips; "
                f"not found (by name and sha256): {', '.join(missing)}")
    return found, note


def som_grid(neurons: int) -> tuple[int, int]:
    """A near-square grid holding ``neurons`` exactly when a factorisation of aspect ≤ 2 exists, else the closest."""
    best = None
    for rows in range(1, int(np.sqrt(neurons)) + 1):
        if neurons % rows == 0 and neurons // rows <= 2 * rows:
            best = (rows, neurons // rows)
    if best:
        return best
    rows = int(round(np.sqrt(neurons)))
    options = [(abs(r * round(neurons / r) - neurons), r, int(round(neurons / r))) for r in range(rows - 3, rows + 4) if r > 0]
    _, r, c = min(options)
    return r, c


def train_som(postures: np.ndarray, grid: tuple[int, int], sigma: float, seed: int) -> np.ndarray:
    from minisom import MiniSom

    som = MiniSom(grid[0], grid[1], postures.shape[1], sigma=sigma, learning_rate=0.5, random_seed=seed)
    som.random_weights_init(postures)
    som.train(postures, SOM_EPOCHS * len(postures), random_order=True)
    return som.get_weights().reshape(-1, postures.shape[1]).copy()


def _change(space, a: np.ndarray, b: np.ndarray) -> dict:
    from ..posture_map import nearest_distances

    same = float(space.distance(a, b).mean()) if a.shape == b.shape else None
    nearest = 0.5 * (nearest_distances(a, b, space).mean() + nearest_distances(b, a, space).mean())
    return {"same_neuron_mean_deg": same, "nearest_neuron_mean_deg": float(nearest),
            "identical": bool(a.shape == b.shape and np.array_equal(a, b))}


def upm_vs_som_figure(model, paths, path: Path, given: bool):
    import matplotlib.pyplot as plt

    from ..model import load_training_data
    from ..posture_map import nearest_distances, train_upm

    limb, space = model.limb, model.space
    data = load_training_data(paths, list(limb.joint_names), limb.end_effector)
    coords = data.coords
    # The classic SOM needs vectors: it is trained in the flat chart around the reference
    # posture, and its neurons are judged as postures like the UPM's.
    postures = space.tangent(coords)
    params = model.posture_map.params
    radius = params.radius
    first = train_upm(coords, space, params, progress=False)
    second = train_upm(coords, space, params, progress=False)
    upm_change = _change(space, first.weights, second.weights)
    upm_change["identical"] = bool(upm_change["identical"] and np.array_equal(first.graph_indices, second.graph_indices)
                                   and np.array_equal(first.graph_indptr, second.graph_indptr))
    same_as_model = bool(first.weights.shape == model.posture_map.weights.shape
                         and np.array_equal(first.weights, model.posture_map.weights))
    grid = som_grid(first.n_neurons)
    soms = {sigma: space.from_tangent(train_som(postures, grid, sigma, seed=0)) for sigma in SOM_SIGMAS}
    default_sigma = SOM_SIGMAS[0]
    som_again = space.from_tangent(train_som(postures, grid, default_sigma, seed=1))
    som_change = _change(space, soms[default_sigma], som_again)

    upm_d = nearest_distances(first.weights, coords, space)
    som_d = {sigma: nearest_distances(w, coords, space) for sigma, w in soms.items()}
    beyond = lambda d: float(np.mean(d > radius * (1 + 1e-9)) * 100)  # noqa: E731

    # a 2-D picture of the posture space: the training postures' two principal components
    mean = postures.mean(axis=0)
    _, _, vt = np.linalg.svd(postures - mean, full_matrices=False)
    project = lambda x: (space.tangent(x) - mean) @ vt[:2].T  # noqa: E731
    cloud = (postures - mean) @ vt[:2].T

    fig, axes = plt.subplots(2, 2, figsize=(14, 11))
    for ax, weights, distances, title in (
        (axes[0, 0], first.weights, upm_d, f"UPM: {first.n_neurons} neurons"),
        (axes[0, 1], soms[default_sigma], som_d[default_sigma],
         f"classic SOM (minisom, σ={default_sigma:g}): {grid[0]}×{grid[1]} = {grid[0] * grid[1]} neurons"),
    ):
        ax.scatter(cloud[:, 0], cloud[:, 1], s=4, color="0.75", label=f"training postures ({len(postures)})")
        p = project(weights)
        ok = distances <= radius * (1 + 1e-9)
        ax.scatter(p[ok, 0], p[ok, 1], s=12, color="tab:blue", label=f"neurons within R={radius:g}° of a real posture")
        ax.scatter(p[~ok, 0], p[~ok, 1], s=18, color="tab:red", marker="^",
                   label=f"neurons farther than R from every real posture: {np.count_nonzero(~ok)} ({beyond(distances):.1f} %)")
        ax.set_title(title)
        ax.set_xlabel("posture principal component 1 (degrees)")
        ax.set_ylabel("posture principal component 2 (degrees)")
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
    shared = (min(a.get_xlim()[0] for a in axes[0]), max(a.get_xlim()[1] for a in axes[0]))
    for a in axes[0]:
        a.set_xlim(*shared)

    ax = axes[1, 0]
    top = max(upm_d.max(), max(d.max() for d in som_d.values())) * 1.05
    for distances, label, colour in [(upm_d, "UPM", "tab:blue")] + [
            (som_d[s], f"SOM σ={s:g}" + (" (minisom default)" if s == default_sigma else ""), c)
            for s, c in zip(SOM_SIGMAS, ("tab:red", "tab:orange", "tab:brown"))]:
        ordered = np.sort(distances)
        ax.plot(ordered, np.arange(1, len(ordered) + 1) / len(ordered) * 100, color=colour, lw=2,
                label=f"{label}: {beyond(distances):.1f} % beyond R")
    ax.axvline(radius, color="black", ls="--", lw=1.2, label=f"R = {radius:g}°")
    ax.set_xlim(0, top)
    ax.set_xlabel("distance from a neuron to the nearest real posture (degrees, joint rotations)")
    ax.set_ylabel("neurons at most this far (%)")
    ax.set_title("Do the maps invent postures? (share of neurons beyond R)")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)

    ax = axes[1, 1]
    labels = ["UPM\ntrained twice", f"SOM σ={default_sigma:g}\nseeds 0 and 1"]
    same = [upm_change["same_neuron_mean_deg"], som_change["same_neuron_mean_deg"]]
    near = [upm_change["nearest_neuron_mean_deg"], som_change["nearest_neuron_mean_deg"]]
    xs = np.arange(2)
    bars1 = ax.bar(xs - 0.18, same, 0.36, color="tab:purple", label="same neuron: mean move")
    bars2 = ax.bar(xs + 0.18, near, 0.36, color="tab:cyan", label="nearest neuron of the other map:\nmean distance")
    for bars in (bars1, bars2):
        for b in bars:
            ax.annotate(f"{b.get_height():.2f}", (b.get_x() + b.get_width() / 2, b.get_height()),
                        ha="center", va="bottom", fontsize=9)
    ax.set_xticks(xs, labels)
    ax.set_xlim(-0.6, 1.6)
    ax.set_ylabel("change between the two trainings (degrees)")
    verdict = "bit-identical" if upm_change["identical"] else "NOT identical"
    ax.set_title(f"How much does a map change when trained again? (UPM: {verdict})")
    ax.legend(fontsize=9, loc="upper left")
    ax.grid(alpha=0.3, axis="y")
    source = "--train files" if given else "the model's training clips"
    fig.suptitle(f"UPM vs. classic SOM — {model.model_id}: same {len(postures)} postures ({source}: "
                 f"{', '.join(Path(p).name for p in paths)}), {SOM_EPOCHS} epochs for the SOM", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    _save(fig, path)
    details = {
        "training_files": [str(p) for p in paths],
        "postures": int(len(postures)),
        "radius": float(radius),
        "upm": {"neurons": int(first.n_neurons), "beyond_radius_pct": beyond(upm_d),
                "max_distance_deg": float(upm_d.max()), "retrained": upm_change,
                "same_as_model_map": same_as_model},
        "som": {"grid": list(grid), "neurons": int(grid[0] * grid[1]), "epochs": SOM_EPOCHS, "learning_rate": 0.5,
                "beyond_radius_pct": {f"sigma={s:g}": beyond(d) for s, d in som_d.items()},
                "max_distance_deg": {f"sigma={s:g}": float(d.max()) for s, d in som_d.items()},
                "retrained_seed_0_vs_1": {"sigma": default_sigma, **som_change}},
    }
    summary = (f"neurons farther than R={radius:g}° from every real posture: UPM {beyond(upm_d):.1f} %, SOM "
               + ", ".join(f"σ={s:g} {beyond(d):.1f} %" for s, d in som_d.items())
               + f"; retrained: UPM {verdict}, SOM (two seeds) neurons moved {som_change['same_neuron_mean_deg']:.1f}° "
               f"on average")
    return {"file": path.name, "title": "UPM vs. classic SOM", "summary": summary}, details


# --- streaming ----------------------------------------------------------------------------------

def _continuous(space, dofs: np.ndarray) -> np.ndarray:
    """Channel values to plot: frame to frame the encoding nearest the last (no turn or branch jumps)."""
    return space.continuous(space.from_channels(dofs)) if len(dofs) else dofs


def streaming_figure(model, clip, path: Path, max_iterations: int):
    import time

    import matplotlib.pyplot as plt

    from .peers import free_kinematics
    from ..refine import refine_ccd
    from ..solver import Solver

    limb, space = model.limb, model.space
    solver = Solver(model)
    targets = clip.targets
    solved, micros = [], []
    for t in targets:
        start = time.perf_counter_ns()
        solved.append(solver.solve(t, refine=True, max_iterations=max_iterations))
        micros.append((time.perf_counter_ns() - start) / 1000)
    refined = np.array([s.dofs for s in solved])
    lookup = solver.solve_batch(targets).dofs
    # for comparison, two solvers that remember the previous frame: the model's refinement and
    # CCD (no limits), each started from the previous frame's answer
    warm, previous = [], None
    for t in targets:
        answer = solver.solve(t, refine=True, max_iterations=max_iterations) if previous is None else \
            solver.refine(t, previous, max_iterations=max_iterations)
        previous = answer.dofs
        warm.append(answer.dofs)
    warm = np.array(warm)
    tracked, previous = [], None
    for t in targets:
        answer = solver.solve(t, refine=True, max_iterations=max_iterations) if previous is None else \
            solver.solve(t, previous=previous, max_iterations=max_iterations)
        previous = answer.dofs
        tracked.append(answer.dofs)
    tracked = np.array(tracked)
    kin = free_kinematics(solver.kinematics)
    previous = space.from_channels(np.zeros(limb.dof))
    streamed = []
    for t in targets:
        previous = refine_ccd(kin, previous, t, model.default_tolerance, max_iterations, polish=False).coords
        streamed.append(previous)
    streamed = space.continuous(np.array(streamed))

    def worst(dofs):
        jumps = space.rotation_changes(dofs)
        if jumps.size == 0:
            return {"deg": 0.0, "joint": None, "frame": None, "p99_deg": 0.0, "inner_joint_error_pct": None}
        frame, joint = np.unravel_index(int(np.argmax(jumps)), jumps.shape)
        positions = limb.forward(dofs)
        inner = np.linalg.norm(positions[:, 1:-1] - clip.positions[:, 1:-1], axis=-1)
        return {"deg": float(jumps[frame, joint]), "joint": limb.joint_names[joint], "frame": int(frame + 1),
                "p99_deg": float(np.percentile(jumps.max(axis=1), 99)),
                "inner_joint_error_pct": float(inner.mean() / limb.limb_length * 100) if inner.size else None}

    figures = {"capture": worst(clip.dofs), "iik+refine": worst(refined), "iik+track": worst(tracked),
               "iik": worst(lookup), "iik+refine warm-started": worst(warm), "ccd_free warm-started": worst(streamed)}
    shown = _continuous(space, refined)
    shown_tracked = _continuous(space, tracked)
    seconds = np.arange(len(targets)) * clip.frame_time
    fig, axes = plt.subplots(limb.n_joints, 1, figsize=(16, 3.0 * limb.n_joints + 1.4), sharex=True, squeeze=False)
    channel_colours = ("tab:blue", "tab:orange", "tab:green")
    r = figures["iik+refine"]
    for j, (name, channels, s) in enumerate(zip(limb.joint_names, limb.channels, limb.dof_slices)):
        ax = axes[j, 0]
        for n, channel in enumerate(channels):
            colour = channel_colours[n % 3]
            ax.plot(seconds, clip.dofs[:, s.start + n], "--", color=colour, lw=1.3, alpha=0.8,
                    label=f"{channel} captured")
            ax.plot(seconds, shown[:, s.start + n], "-", color=colour, lw=0.9, alpha=0.45,
                    label=f"{channel} IIK + refine, each frame alone")
            ax.plot(seconds, shown_tracked[:, s.start + n], "-", color=colour, lw=1.6,
                    label=f"{channel} IIK + track")
        if r["joint"] == name:
            ax.axvline(r["frame"] * clip.frame_time, color="red", lw=1.2, ls=":",
                       label=f"largest jump ({r['deg']:.1f}°,\nframe {r['frame']})")
        ax.set_ylabel(f"{name}\nangle (degrees)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0))
    axes[-1, 0].set_xlabel(f"time in {clip.name} (seconds; {len(targets)} frames streamed in order)")
    t, w, c = figures["capture"], figures["iik+refine warm-started"], figures["ccd_free warm-started"]
    k = figures["iik+track"]
    fig.suptitle(
        f"Streaming {clip.name} frame by frame into {model.model_id}: tracked and stateless joint angles vs. the "
        f"capture\nlargest per-frame change of a joint's rotation: IIK + track {k['deg']:.1f}°, capture "
        f"{t['deg']:.1f}°, IIK + refine alone {r['deg']:.1f}° ({r['joint']})  |  started from the previous "
        f"answer: IIK refine {w['deg']:.1f}°, CCD {c['deg']:.1f}°", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    _save(fig, path)
    details = {"clip": clip.name, "frames": int(len(targets)), "us_per_frame_median": float(np.median(micros)),
               "largest_jump": figures}
    summary = (f"{clip.name}, {len(targets)} frames one by one: largest per-frame joint rotation change "
               f"IIK + track {k['deg']:.1f}° vs {t['deg']:.1f}° in the capture; each frame alone: IIK + refine "
               f"{r['deg']:.1f}° ({r['joint']}, frame {r['frame']}; 99th percentile {r['p99_deg']:.1f}°), IIK lookup "
               f"{figures['iik']['deg']:.1f}°; started from the previous answer: IIK refine {w['deg']:.1f}°, "
               f"CCD {c['deg']:.1f}°")
    return {"file": path.name, "title": "Streaming smoothness", "summary": summary}, details
