"""The ``iik`` command as a newcomer meets it: one default models directory for every command
(messages name it and --models-dir), End Site names in the API's form, the files ``serve`` skips,
blank --stdin lines, one-line argument errors, ``train`` replacing a model, --orientation/--hint,
and the far-target warning."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from iik_core import cli as iik_cli
from iik_core.model_file import load_model
from iik_core.solver import Solver

PROJECT = Path(__file__).resolve().parents[1]
SHIPPED = PROJECT / "models"
LEG = SHIPPED / "cmu" / "right_leg.iikm"
TIMEOUT = 300


def iik(*args, cwd, stdin: str | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "IIK_MODELS_DIR"}
    return subprocess.run([sys.executable, "-m", "iik_core.cli", *map(str, args)], input=stdin, capture_output=True,
                          text=True, cwd=cwd, env={**base, **(env or {})}, timeout=TIMEOUT)


def errors(proc) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.strip() and not line.startswith("iik: command ")]


@pytest.fixture(scope="module")
def leg():
    return load_model(LEG)


@pytest.fixture(scope="module")
def target(leg):
    return leg.fk_table.end_effectors[100].tolist()


def target_args(target):
    return [repr(float(v)) for v in target]


# --- one default models directory -----------------------------------------------------------


def test_without_a_local_models_directory_every_command_uses_the_shipped_models(tmp_path, target, monkeypatch):
    listing = iik("models", "--json", cwd=tmp_path)
    assert listing.returncode == 0, listing.stderr
    assert {m["id"] for m in json.loads(listing.stdout)["models"]} >= {"cmu/right_leg", "deepmimic/left_leg"}
    solved = iik("solve", "cmu/right_leg", *target_args(target), cwd=tmp_path)
    assert solved.returncode == 0, solved.stderr
    # `iik serve` resolves its default with the same function.
    from service.settings import Settings

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("IIK_MODELS_DIR", raising=False)
    assert list(Settings.from_env({}).models_dir) == iik_cli.default_models_dirs() == [SHIPPED]
    (tmp_path / "models").mkdir()
    assert list(Settings.from_env({}).models_dir) == iik_cli.default_models_dirs() == [Path("models")]


def test_no_model_messages_name_the_directory_and_the_option(tmp_path, target):
    empty = tmp_path / "models"
    empty.mkdir()
    listing = iik("models", cwd=tmp_path)
    assert listing.returncode == 0 and "no models in models" in listing.stdout and "--models-dir" in listing.stdout
    solved = iik("solve", "cmu/right_leg", *target_args(target), cwd=tmp_path)
    [line] = errors(solved)
    assert solved.returncode != 0 and "models" in line and "--models-dir" in line and "available: none" in line
    missing = iik("models", "--models-dir", tmp_path / "nowhere", cwd=tmp_path)
    [line] = errors(missing)
    assert missing.returncode != 0 and "nowhere" in line and "does not exist" in line


# --- End Sites --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def deepmimic_clip():
    path = PROJECT.parent / "shared" / "mocap" / "deepmimic" / "walk.bvh"
    if not path.is_file():
        pytest.fail(f"{path} is missing: the tests need ../shared/mocap beside the project")
    return path


def train_args(clip, end_effector, models):
    return ["train", clip, "--skeleton", "deepmimic", "--limb", "right_leg", "--chain", "right_hip,right_knee,right_ankle",
            "--end-effector", end_effector, "--models-dir", models]


def test_end_site_in_the_apis_form_is_accepted(tmp_path, deepmimic_clip):
    plain = iik(*train_args(deepmimic_clip, "end-site", tmp_path / "a"), cwd=tmp_path)
    api_form = iik(*train_args(deepmimic_clip, "right_ankle/end-site", tmp_path / "b"), cwd=tmp_path)
    assert plain.returncode == 0 and api_form.returncode == 0, api_form.stderr
    made = tmp_path / "b" / "deepmimic" / "right_leg.iikm"
    assert made.read_bytes() == (tmp_path / "a" / "deepmimic" / "right_leg.iikm").read_bytes()
    assert load_model(made).limb.end_effector_label == "right_ankle/end-site"
    listing = iik("models", "--json", "--models-dir", tmp_path / "b", cwd=tmp_path)
    assert json.loads(listing.stdout)["models"][0]["end_effector"] == "right_ankle/end-site"  # as the API says it


def test_end_site_of_another_joint_and_unknown_end_effectors_are_explained(tmp_path, deepmimic_clip):
    wrong = iik(*train_args(deepmimic_clip, "right_knee/end-site", tmp_path / "m"), cwd=tmp_path)
    [line] = errors(wrong)
    assert wrong.returncode != 0 and "right_knee" in line and "right_ankle" in line
    unknown = iik(*train_args(deepmimic_clip, "right_toe", tmp_path / "m"), cwd=tmp_path)
    [line] = errors(unknown)
    assert unknown.returncode != 0 and "right_toe" in line and "end-site" in line
    assert not (tmp_path / "m").exists()


# --- iik models reports what iik serve skips --------------------------------------------------


def test_models_reports_badly_named_and_misplaced_files(tmp_path):
    models = tmp_path / "models"
    (models / "cmu").mkdir(parents=True)
    shutil.copy(LEG, models / "cmu" / "right_leg.iikm")
    shutil.copy(LEG, models / "cmu" / "Bad Name.iikm")
    (models / "deep" / "er").mkdir(parents=True)
    shutil.copy(LEG, models / "deep" / "er" / "leg.iikm")
    proc = iik("models", cwd=tmp_path)
    assert proc.returncode == 0 and "cmu/right_leg" in proc.stdout
    lines = errors(proc)
    assert len(lines) == 2, lines
    assert any("Bad Name.iikm: cmu/Bad Name is not a valid model id" in line for line in lines)  # serve's words
    assert any("leg.iikm: not at SKELETON/LIMB.iikm" in line for line in lines)


# --- solve --stdin, argument errors ------------------------------------------------------------


def test_a_blank_stdin_line_gets_an_error_line(tmp_path, target):
    text = json.dumps(target) + "\n\n" + json.dumps(target) + "\n"
    proc = iik("solve", "cmu/right_leg", "--stdin", "--models-dir", SHIPPED, cwd=tmp_path, stdin=text)
    docs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(docs) == 3  # one answer per input line
    assert "dofs" in docs[0] and "dofs" in docs[2]
    assert docs[1]["error"]["line"] == 2 and "blank" in docs[1]["error"]["message"]
    assert proc.returncode != 0


@pytest.mark.parametrize("args, words", [
    (["solve"], ["S/L"]),
    (["solve", "cmu/right_leg", "1", "2", "x"], ["'x'"]),
    (["train", "a.bvh", "--skeleton", "s", "--limb", "l"], ["--chain"]),
    (["teleport"], ["teleport"]),
    (["solve", "cmu/right_leg", "1", "2", "3", "--orientation", "1", "0"], ["--orientation"]),
])
def test_argument_errors_are_one_line(tmp_path, args, words):
    proc = iik(*args, cwd=tmp_path)
    lines = errors(proc)
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("iik") and "usage:" not in proc.stderr
    for word in words:
        assert word in lines[0], lines[0]


# --- train replacing a model --------------------------------------------------------------------


def test_train_says_when_it_replaces_a_model(tmp_path, deepmimic_clip):
    first = iik(*train_args(deepmimic_clip, "end-site", tmp_path / "models"), cwd=tmp_path)
    assert first.returncode == 0 and errors(first) == []
    again = iik(*train_args(deepmimic_clip, "end-site", tmp_path / "models"), cwd=tmp_path)
    assert again.returncode == 0
    assert any("replacing the existing model" in line and "right_leg.iikm" in line for line in errors(again))


def test_train_without_models_dir_never_writes_into_the_shipped_models(tmp_path, deepmimic_clip):
    args = train_args(deepmimic_clip, "end-site", "x")[:-2]  # no --models-dir
    args[args.index("right_leg")] = "cli_default_check"
    proc = iik(*args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "models" / "deepmimic" / "cli_default_check.iikm").is_file()
    assert not (SHIPPED / "deepmimic" / "cli_default_check.iikm").exists()


# --- 6-DOF targets, hints and far targets -------------------------------------------------------


def test_solve_with_orientation_and_hint(tmp_path, leg, target):
    orientation = leg.fk_table.orientations[100].tolist()
    hint = [0.0, -8.0, 8.0]
    only = iik("solve", "cmu/right_leg", *target_args(target), "--refine", "--orientation", *map(repr, orientation),
               "--models-dir", SHIPPED, cwd=tmp_path)
    assert only.returncode == 0, only.stderr
    assert json.loads(only.stdout)["orientation_error_deg"] < 5.0  # a neuron's own foot rotation: met
    proc = iik("solve", "cmu/right_leg", *target_args(target), "--refine", "--orientation", *map(repr, orientation),
               "--hint", *map(repr, hint), "--models-dir", SHIPPED, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    expected = Solver(leg).solve(target, refine=True, orientation=orientation, hint=hint)
    assert doc["dofs"] == expected.dofs.tolist()  # the options reach the core as given
    assert doc["orientation_error_deg"] == expected.orientation_error_deg
    bad = iik("solve", "cmu/right_leg", *target_args(target), "--orientation", "1", "1", "1", "1",
              "--models-dir", SHIPPED, cwd=tmp_path)
    [line] = errors(bad)
    assert bad.returncode != 0 and "orientation" in line


def test_a_far_target_is_answered_with_a_warning(tmp_path, leg):
    far = (np.array([0.0, -1.0, 0.0]) * 3 * leg.limb.limb_length).tolist()
    proc = iik("solve", "cmu/right_leg", *target_args(far), "--models-dir", SHIPPED, cwd=tmp_path)
    assert proc.returncode == 0
    assert json.loads(proc.stdout)["reachable"] is False
    [line] = errors(proc)
    assert "far outside the limb's reach" in line and "limb space" in line and "units" in line
    near = iik("solve", "cmu/right_leg", *target_args(leg.fk_table.end_effectors[0]), "--models-dir", SHIPPED, cwd=tmp_path)
    assert errors(near) == []
