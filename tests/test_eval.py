"""Tests for ``iik eval``: the scores against the solvers, the hold-out warning and the report's PNGs.

A small real case: a right-leg model trained on 131_01 only, scored on 131_03 (start, hop, stop).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

MOCAP = Path(__file__).resolve().parents[1].parent / "shared" / "mocap"
CMU = MOCAP / "cmu"
TRAIN = CMU / "131_01.bvh"
HELDOUT = CMU / "131_03.bvh"
HINGE_LEG = MOCAP / "deepmimic" / "walk.bvh"

# The clips are part of the test set-up: their absence is a failure, not a reason to skip.
assert TRAIN.is_file() and HELDOUT.is_file(), f"CMU clips not found under {CMU}"

METHODS = ["iik", "iik+refine", "iik+refine strict", "frame", "frame+refine", "knn-mean+refine", "ccd_free",
           "ccd_limited", "fabrik"]
FRAMES = 300
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CHAIN = ["RightHip", "RightKnee", "RightAnkle"]

# Runs python with chosen modules made unimportable, then the iik command line.
BLOCKED_RUN = """
import sys
blocked = set(sys.argv[1].split(","))
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in blocked:
            raise ImportError(f"No module named {name!r} (blocked by the test)")
        return None
sys.meta_path.insert(0, Block())
from iik_core.cli import main
sys.exit(main(sys.argv[2:]))
"""


def iik(*args, blocked: str | None = None) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "iik_core.cli", *map(str, args)]
    if blocked:
        command = [sys.executable, "-c", BLOCKED_RUN, blocked, *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("models")
    done = iik("train", TRAIN, "--skeleton", "cmu", "--limb", "right_leg", "--chain", ",".join(CHAIN),
               "--end-effector", "RightToe", "--models-dir", root)
    assert done.returncode == 0, done.stderr
    return root


@pytest.fixture(scope="module")
def scores(models) -> tuple[dict, str]:
    done = iik("eval", "cmu/right_leg", HELDOUT, "--json", "--frames", FRAMES, "--ikpy-frames", 5,
               "--models-dir", models)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout), done.stderr


@pytest.fixture(scope="module")
def model(models):
    from iik_core.model_file import load_model

    return load_model(models / "cmu" / "right_leg.iikm")


@pytest.fixture(scope="module")
def truth(model):
    from iik_core.eval.heldout import evenly, load_heldout

    clips, warnings = load_heldout(model, [HELDOUT])
    assert warnings == []
    positions = clips[0].positions
    return positions[evenly(len(positions), FRAMES)]


# --- the table's numbers ------------------------------------------------------------------------

def test_json_is_one_document_with_methods_as_keys(scores):
    doc, _ = scores
    assert doc["methods"][:len(METHODS)] == METHODS
    for name in doc["methods"]:
        entry = doc[name]
        for key in ("end_effector_error_pct", "inner_joint_error_pct", "outside_limits_pct", "us_per_solve_median"):
            assert key in entry, (name, key)
        assert set(entry["inner_joint_error_pct"]["joints"]) == {"RightKnee", "RightAnkle"}
    assert doc["frames_scored"] == FRAMES and doc["frames_total"] > FRAMES
    assert doc["inner_joints"] == ["RightKnee", "RightAnkle"]
    assert doc["warnings"] == []


def test_ikpy_row_when_installed(scores):
    doc, _ = scores
    pytest.importorskip("ikpy")
    assert doc["methods"][-1] == "ikpy"
    assert doc["ikpy"]["frames"] == 5
    assert doc["ikpy"]["end_effector_error_pct"]["max"] < 0.1
    assert "5 of the 300 frames" in doc["ikpy"]["notes"][0]


def test_refined_answers_reach_the_targets_within_tolerance(scores):
    doc, _ = scores
    tolerance_pct = doc["tolerance"] / doc["limb_length"] * 100
    refined = doc["iik+refine"]["end_effector_error_pct"]
    assert refined["mean"] <= tolerance_pct
    assert refined["p95"] <= tolerance_pct * (1 + 1e-6)
    # the bare lookup is only as close as the nearest neuron
    assert doc["iik"]["end_effector_error_pct"]["mean"] > 10 * tolerance_pct


def test_shares_outside_the_joint_limits(scores):
    doc, _ = scores
    assert doc["iik"]["outside_limits_pct"] == 0.0
    assert doc["iik+refine strict"]["outside_limits_pct"] == 0.0
    assert doc["iik+refine strict"]["limit_excess_deg"]["max"] == 0.0
    # Soft limits leave a region only where the strict answer misses, and by less than the truth.
    strict_reached = doc["iik+refine strict"]["reached_within_tolerance_pct"]
    assert doc["iik+refine"]["reached_within_tolerance_pct"] >= strict_reached
    assert doc["iik+refine"]["outside_limits_pct"] <= 100.0 - strict_reached
    assert doc["iik+refine"]["limit_excess_deg"]["mean"] <= doc["heldout_truth"]["limit_excess_deg_mean"]
    # limited CCD never leaves the regions (its rest start is projected into them); free CCD and FABRIK do
    assert doc["ccd_limited"]["outside_limits_pct"] == 0.0
    assert doc["ccd_free"]["outside_limits_pct"] > doc["iik"]["outside_limits_pct"] + 5
    assert doc["fabrik"]["outside_limits_pct"] > doc["iik"]["outside_limits_pct"] + 5


def test_iik_puts_the_inner_joints_nearer_the_truth_than_ccd(scores):
    doc, _ = scores
    inner = {m: doc[m]["inner_joint_error_pct"]["mean"] for m in METHODS}
    assert inner["iik+refine"] < 0.7 * inner["ccd_free"]
    assert inner["iik+refine"] < 0.7 * inner["fabrik"]


def test_the_expected_posture_beats_a_database_of_the_training_frames(scores):
    """The same refinement from three starts: the nearest training frame, the mean of its 16
    nearest, and the map's expected posture."""
    doc, _ = scores
    inner = {m: doc[m]["inner_joint_error_pct"]["mean"] for m in METHODS}
    assert inner["iik+refine"] <= 0.85 * inner["frame+refine"]
    assert inner["iik+refine"] <= inner["knn-mean+refine"]
    assert inner["frame"] > inner["frame+refine"]  # refining the frame onto the target helps it too
    assert doc["frame+refine"]["reached_within_tolerance_pct"] > 90.0


def test_the_database_rows_come_from_train_clips_too(models):
    """A model file without its training frames: the rows are left out with a note, or computed
    from --train."""
    from iik_core.model_file import load_model, save_model

    bare = models.parent / "bare"
    model = load_model(models / "cmu" / "right_leg.iikm")
    import dataclasses

    save_model(dataclasses.replace(model, training_postures=None), bare / "cmu" / "right_leg.iikm")
    args = ("eval", "cmu/right_leg", HELDOUT, "--json", "--frames", 40, "--ikpy-frames", 0, "--models-dir", bare)
    left_out = iik(*args)
    assert left_out.returncode == 0, left_out.stderr
    doc = json.loads(left_out.stdout)
    assert "frame+refine" not in doc["methods"] and "--train" in " ".join(doc["notices"])
    given = iik(*args, "--train", TRAIN)
    assert given.returncode == 0, given.stderr
    doc = json.loads(given.stdout)
    assert {"frame", "frame+refine", "knn-mean+refine"} <= set(doc["methods"])


def test_numbers_match_the_solvers_run_directly(scores, model, truth):
    from iik_core.eval.peers import ccd, free_kinematics
    from iik_core.solver import Solver

    doc, _ = scores
    length = model.limb.limb_length
    targets = truth[:, -1]
    lookup = Solver(model).solve_batch(targets)
    ee = np.linalg.norm(lookup.positions[:, -1] - targets, axis=1) / length * 100
    assert doc["iik"]["end_effector_error_pct"]["mean"] == pytest.approx(ee.mean(), rel=1e-9)
    inner = np.linalg.norm(lookup.positions[:, 1:-1] - truth[:, 1:-1], axis=-1) / length * 100
    assert doc["iik"]["inner_joint_error_pct"]["mean"] == pytest.approx(inner.mean(), rel=1e-9)
    assert doc["iik"]["inner_joint_error_pct"]["p95"] == pytest.approx(np.percentile(inner, 95), rel=1e-9)

    kin = free_kinematics(Solver(model).kinematics)
    free = [ccd(kin, t, model.default_tolerance, 100) for t in targets]
    positions = np.array([r.positions for r in free])
    inner = np.linalg.norm(positions[:, 1:-1] - truth[:, 1:-1], axis=-1) / length * 100
    assert doc["ccd_free"]["inner_joint_error_pct"]["mean"] == pytest.approx(inner.mean(), rel=1e-6)


def test_markdown_table_by_default(models):
    done = iik("eval", "cmu/right_leg", HELDOUT, "--frames", 40, "--ikpy-frames", 0, "--models-dir", models)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("| method | frames | end effector mean %")
    rows = [line for line in lines if line.startswith("| `")]
    assert [row.split("`")[1] for row in rows] == METHODS  # --ikpy-frames 0 leaves ikpy out
    assert "131_03.bvh" in done.stdout


# --- honest hold-out ----------------------------------------------------------------------------

def test_warns_when_a_heldout_clip_was_trained_on(models):
    done = iik("eval", "cmu/right_leg", HELDOUT, TRAIN, "--json", "--frames", 30, "--ikpy-frames", 0,
               "--models-dir", models)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)  # stdout holds only the JSON document
    assert len(doc["warnings"]) == 1 and "131_01.bvh" in doc["warnings"][0]
    assert "WARNING" in done.stderr and "131_01.bvh" in done.stderr

    done = iik("eval", "cmu/right_leg", TRAIN, "--frames", 30, "--ikpy-frames", 0, "--models-dir", models)
    assert done.returncode == 0
    assert "WARNING" in done.stderr
    assert "not a hold-out" in done.stdout


def test_no_warning_for_a_true_holdout(scores):
    _, stderr = scores
    assert "WARNING" not in stderr


# --- errors and the optional extra --------------------------------------------------------------

def test_errors_are_one_line(models, tmp_path):
    for args in (["cmu/nothing", HELDOUT], ["cmu/right_leg", tmp_path / "missing.bvh"],
                 ["cmu/right_leg", HINGE_LEG], ["cmu/right_leg", HELDOUT, "--frames", "0"]):
        done = iik("eval", *args, "--models-dir", models)
        assert done.returncode != 0, args
        assert "Traceback" not in done.stderr, done.stderr
        assert done.stdout == ""
        mine = [line for line in done.stderr.splitlines() if line.startswith("iik eval:")]
        assert len(mine) == 1, done.stderr


def test_report_without_the_extra_names_it(models, tmp_path):
    done = iik("eval", "cmu/right_leg", HELDOUT, "--report", tmp_path / "img", "--models-dir", models,
               blocked="matplotlib,minisom")
    assert done.returncode != 0
    assert "Traceback" not in done.stderr
    assert "'report' extra" in done.stderr and "pip install 'iik[report]'" in done.stderr
    assert not (tmp_path / "img").exists()


def test_eval_works_without_the_extra(models):
    done = iik("eval", "cmu/right_leg", HELDOUT, "--json", "--frames", 20, "--models-dir", models,
               blocked="matplotlib,minisom,ikpy")
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["methods"] == METHODS
    assert "ikpy is not installed" in done.stderr


# --- the report ---------------------------------------------------------------------------------

def test_report_writes_readable_pngs(models, tmp_path):
    pytest.importorskip("matplotlib")
    pytest.importorskip("minisom")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image

    out = tmp_path / "report"
    done = iik("eval", "cmu/right_leg", HELDOUT, "--json", "--frames", 100, "--ikpy-frames", 0,
               "--report", out, "--models-dir", models)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    names = {"fig6_sweep.png", "fig7_ccd_vs_iik.png", "upm_vs_som.png", "streaming.png"}
    assert {p.name for p in out.iterdir()} == names
    assert {f["file"] for f in doc["report"]["figures"]} == names
    for name in names:
        raw = (out / name).read_bytes()
        assert raw.startswith(PNG_SIGNATURE), name
        image = matplotlib.image.imread(out / name)
        assert image.ndim == 3 and image.shape[0] >= 400 and image.shape[1] >= 600, (name, image.shape)
        assert image.std() > 0.01, f"{name} is blank"

    maps = doc["report"]["upm_vs_som"]
    assert maps["training_files"] == [str(TRAIN)]  # the model's clip, found by sha256
    assert maps["upm"]["beyond_radius_pct"] == 0.0
    assert maps["upm"]["retrained"]["identical"] and maps["upm"]["same_as_model_map"]
    assert abs(maps["som"]["neurons"] - maps["upm"]["neurons"]) <= 0.01 * maps["upm"]["neurons"] + 1
    assert maps["som"]["retrained_seed_0_vs_1"]["identical"] is False
    stream = doc["report"]["streaming"]
    assert stream["frames"] == doc["heldout"][0]["frames"]
    assert stream["largest_jump"]["iik+refine"]["deg"] > 0
    assert doc["report"]["sweep"]["targets"] >= 5


# --- peers --------------------------------------------------------------------------------------

def test_fabrik_conversion_reproduces_its_points(model, truth):
    from iik_core.eval.peers import Fabrik

    limb = model.limb
    fabrik = Fabrik(limb)
    for target in truth[::30, -1]:
        result = fabrik.solve(target, model.default_tolerance, 100)
        assert result.error < 0.01 * limb.limb_length  # FABRIK converges slowly near full stretch
        np.testing.assert_allclose(limb.forward(result.dofs), result.points, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(np.diff(result.points, axis=0), axis=1), limb.bone_lengths,
                                   rtol=1e-9)


def test_fabrik_on_a_hinge_knee():
    """DeepMimic knees have one channel: the rig's posture is fitted, and it is what gets scored."""
    from iik_core.bvh import read_bvh
    from iik_core.eval.peers import Fabrik
    from iik_core.skeleton import Limb

    motion = read_bvh(HINGE_LEG)
    limb = Limb.from_motion(motion, ["right_hip", "right_knee", "right_ankle"], "end-site")
    assert [len(c) for c in limb.channels] == [3, 1, 3]
    truth = limb.forward(limb.raw_dofs(motion))
    fabrik = Fabrik(limb)
    errors = []
    for target in truth[::5, -1]:
        result = fabrik.solve(target, 1e-4 * limb.limb_length, 100)
        errors.append(np.linalg.norm(limb.forward(result.dofs)[-1] - target))
        # the hip swing is exact, so the knee sits where FABRIK put it
        np.testing.assert_allclose(limb.forward(result.dofs)[1], result.points[1], atol=1e-9)
    assert np.isfinite(errors).all()


def test_ikpy_chain_matches_the_limb(model):
    pytest.importorskip("ikpy")
    from iik_core.eval.peers import IkpyPeer

    peer = IkpyPeer(model.limb)
    rng = np.random.default_rng(1)
    for dofs in rng.uniform(-60, 60, size=(5, model.limb.dof)):
        frame = peer.chain.forward_kinematics(np.concatenate([[0.0], np.radians(dofs), [0.0]]))
        np.testing.assert_allclose(frame[:3, 3], model.limb.forward(dofs)[-1], atol=1e-9)


def test_the_outside_share_forgives_notation(model):
    from iik_core.eval.scores import outside_limits_pct

    inside = model.neuron_dofs[:20]
    other = inside.copy()
    for s in model.limb.dof_slices:  # the other Tait-Bryan branch, one turn away
        a, b, c = other[:, s.start], other[:, s.start + 1], other[:, s.start + 2]
        other[:, s] = np.stack([a + 180 + 360, 180 - b, c - 180], axis=1)
    assert outside_limits_pct(model, inside) == 0.0
    assert outside_limits_pct(model, other) == 0.0
    np.testing.assert_allclose(model.limb.forward(other), model.limb.forward(inside), atol=1e-9)
    # a rotation no training posture comes near is outside, whatever its channels say
    assert outside_limits_pct(model, np.full((1, model.limb.dof), 170.0)) > 0.0


# --- streaming and 6-DOF rows ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def streamed(models) -> dict:
    done = iik("eval", "cmu/right_leg", HELDOUT, "--models-dir", models, "--stream", "--steps", "1", "4",
               "--noise", "0.25", "--json")
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_stream_scores_every_method_at_every_step(streamed):
    assert set(streamed["steps"]) == {"1", "4"}
    expected = {"capture", "iik+refine", "iik+track", "refine-from-last", "ccd-from-last", "fabrik-from-last"}
    assert expected <= set(streamed["steps"]["4"])
    assert "iik+track noisy" in streamed["steps"]["1"] and "iik+track noisy" not in streamed["steps"]["4"]
    one = streamed["steps"]["1"]
    assert one["capture"]["frames"] == 1102 and one["capture"]["transitions"] == 1101
    assert streamed["steps"]["4"]["capture"]["frames"] == 276


def test_stream_capture_row_is_the_truth(streamed):
    capture = streamed["steps"]["1"]["capture"]
    assert capture["end_effector_error_mean_pct"] == 0.0 and capture["inner_joint_error_mean_pct"] == 0.0
    assert 0 < capture["largest_change_deg"] < 30


def test_stream_tracking_is_smooth_exact_and_natural(streamed):
    for step, methods in streamed["steps"].items():
        track, alone, capture = methods["iik+track"], methods["iik+refine"], methods["capture"]
        assert track["largest_change_deg"] <= 2 * capture["largest_change_deg"], step
        assert track["first_inner_step_max_pct"] <= 2 * capture["first_inner_step_max_pct"], step
        assert track["changes_over_30"] <= capture["changes_over_30"] + 0.005 * capture["transitions"], step
        assert track["inner_joint_error_mean_pct"] <= alone["inner_joint_error_mean_pct"], step
        assert track["end_effector_error_mean_pct"] <= 0.1 and track["reached_pct"] >= alone["reached_pct"], step
        assert track["outside_limits_pct"] == 0.0
        # The expected posture moves continuously with the target, so at the capture's own rate
        # even answers that know nothing of the last frame make no more large turns than it does.
        if step == "1":
            assert alone["changes_over_30"] <= capture["changes_over_30"] + 0.005 * capture["transitions"]


def test_stream_noise_is_not_amplified(streamed):
    one = streamed["steps"]["1"]
    noisy, clean = one["iik+track noisy"], one["iik+track"]
    assert noisy["mean_largest_change_deg"] <= 1.5 * clean["mean_largest_change_deg"]
    assert noisy["largest_change_deg"] <= 2 * one["capture"]["largest_change_deg"]
    assert noisy["end_effector_error_mean_pct"] <= 0.1


def test_stream_table(models):
    done = iik("eval", "cmu/right_leg", HELDOUT, "--models-dir", models, "--stream", "--steps", "2")
    assert done.returncode == 0, done.stderr
    assert "**Every 2nd frame**" in done.stdout and "| `iik+track` |" in done.stdout
    assert "changes > 30°" in done.stdout


def test_stream_refuses_what_it_cannot_combine(models):
    done = iik("eval", "cmu/right_leg", HELDOUT, "--models-dir", models, "--stream", "--hint")
    assert done.returncode != 0 and "--stream" in done.stderr and "Traceback" not in done.stderr
    done = iik("eval", "cmu/right_leg", HELDOUT, "--models-dir", models, "--stream", "--steps", "0")
    assert done.returncode != 0 and "--steps" in done.stderr


def test_orientation_and_hint_rows(models):
    done = iik("eval", "cmu/right_leg", HELDOUT, "--models-dir", models, "--orientation", "--hint",
               "--frames", "200", "--ikpy-frames", "0", "--json")
    assert done.returncode == 0, done.stderr
    results = json.loads(done.stdout)
    for name in ("iik+orientation", "iik+orientation+refine", "iik+hint", "iik+hint+refine",
                 "iik+orientation+hint+refine"):
        assert name in results["methods"], name
    plain, oriented = results["iik+refine"], results["iik+orientation+refine"]
    assert oriented["orientation_error_deg"]["mean"] < 1.0 < plain["orientation_error_deg"]["mean"]
    assert oriented["position_and_orientation_met_pct"] >= 95.0
    assert oriented["inner_joint_error_pct"]["mean"] <= 0.3 * plain["inner_joint_error_pct"]["mean"]
    assert results["iik+hint+refine"]["inner_joint_error_pct"]["mean"] <= 0.4 * plain["inner_joint_error_pct"]["mean"]
    assert oriented["outside_limits_pct"] == 0.0


def test_stream_with_the_orientation_every_frame(models):
    """The VR-hand figure: stateless and tracked rows asked each frame's true orientation."""
    done = iik("eval", "cmu/right_leg", HELDOUT, "--models-dir", models, "--stream", "--orientation", "--steps", "4",
               "--json")
    assert done.returncode == 0, done.stderr
    four = json.loads(done.stdout)["steps"]["4"]
    for name in ("iik+refine+orientation", "iik+track+orientation"):
        row = four[name]
        assert row["position_and_orientation_met_pct"] > 50.0 and row["orientation_error_mean_deg"] < 5.0
        assert row["inner_joint_error_mean_pct"] < 0.5 * four["iik+refine"]["inner_joint_error_mean_pct"]
    assert "position_and_orientation_met_pct" not in four["iik+track"]
