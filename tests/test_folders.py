"""Several models folders for every ``iik`` command: ``--models-dir A:B`` and ``IIK_MODELS_DIR``
alike, the first folder winning on equal model ids (the others' files listed as shadowed), a
missing folder named; and ``iik train`` never writing into the shipped models unless asked by
path."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from iik_core.model import load_training_data, train_model
from iik_core.model_file import load_model, save_model
from iik_core.posture_map import UPMParams
from iik_core.solver import Solver

PROJECT = Path(__file__).resolve().parents[1]
SHIPPED = PROJECT / "models"
TIMEOUT = 300
SEP = os.pathsep


def iik(*args, cwd, env: dict | None = None) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "IIK_MODELS_DIR"}
    return subprocess.run([sys.executable, "-m", "iik_core.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={**base, **(env or {})}, timeout=TIMEOUT)


def notes(proc) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.strip() and not line.startswith("iik: command ")]


@pytest.fixture(scope="module")
def folders(tmp_path_factory, mocap_file):
    """``mine``: a cmu/right_leg of its own (one clip, 300 neurons) and a cmu/extra_leg;
    ``shipped``: a copy of two shipped models, cmu/right_leg among them."""
    root = tmp_path_factory.mktemp("folders")
    data = load_training_data([mocap_file("cmu", "131_01.bvh")], ["RightHip", "RightKnee", "RightAnkle"], "RightToe")
    mine = root / "mine"
    save_model(train_model("cmu", "right_leg", data, UPMParams(max_neurons=300, seed=3), progress=False),
               mine / "cmu" / "right_leg.iikm")
    save_model(train_model("cmu", "extra_leg", data, UPMParams(max_neurons=200, seed=4), progress=False),
               mine / "cmu" / "extra_leg.iikm")
    shipped = root / "shipped"
    (shipped / "cmu").mkdir(parents=True)
    for name in ("right_leg", "left_arm"):
        shutil.copy(SHIPPED / "cmu" / f"{name}.iikm", shipped / "cmu" / f"{name}.iikm")
    return root, mine, shipped


def listing(proc) -> dict:
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_models_lists_every_folder_and_the_first_wins(folders):
    root, mine, shipped = folders
    doc = listing(iik("models", "--json", "--models-dir", f"{mine}{SEP}{shipped}", cwd=root))
    rows = {m["id"]: m for m in doc["models"]}
    assert sorted(rows) == ["cmu/extra_leg", "cmu/left_arm", "cmu/right_leg"]
    assert rows["cmu/right_leg"]["folder"] == str(mine) and rows["cmu/right_leg"]["neurons"] == 300
    assert rows["cmu/left_arm"]["folder"] == str(shipped)
    assert doc["shadowed"] == [{"id": "cmu/right_leg", "path": str(shipped / "cmu" / "right_leg.iikm"),
                                "by": str(mine / "cmu" / "right_leg.iikm")}]
    # The other order: the shipped file wins, and the table names each row's folder.
    other = iik("models", "--models-dir", f"{shipped}{SEP}{mine}", cwd=root)
    [leg] = [line for line in other.stdout.splitlines() if line.startswith("cmu/right_leg")]
    assert f"[{shipped}]" in leg and " 1009 " in leg, leg
    assert any("is shadowed by" in line and str(mine) in line for line in notes(other)), other.stderr


def test_the_environment_takes_several_folders_alike(folders):
    root, mine, shipped = folders
    from_env = listing(iik("models", "--json", cwd=root, env={"IIK_MODELS_DIR": f"{mine}{SEP}{shipped}"}))
    from_option = listing(iik("models", "--json", "--models-dir", f"{mine}{SEP}{shipped}", cwd=root))
    assert from_env == from_option


def test_a_missing_folder_is_named(folders):
    root, mine, _ = folders
    proc = iik("models", "--models-dir", f"{mine}{SEP}{root / 'nowhere'}", cwd=root)
    [line] = notes(proc)
    assert proc.returncode != 0 and "nowhere" in line and "does not exist" in line, line
    empty = iik("models", "--models-dir", SEP, cwd=root)
    [line] = notes(empty)
    assert empty.returncode != 0 and "names no folder" in line, line


def test_solve_answers_from_the_first_folder(folders):
    root, mine, shipped = folders
    own, theirs = Solver(load_model(mine / "cmu" / "right_leg.iikm")), Solver(load_model(SHIPPED / "cmu" / "right_leg.iikm"))
    target = [-3.0, -14.0, 1.0]
    for order, solver in ((f"{mine}{SEP}{shipped}", own), (f"{shipped}{SEP}{mine}", theirs)):
        proc = iik("solve", "cmu/right_leg", *map(str, target), "--models-dir", order, cwd=root)
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["dofs"] == solver.solve(target).dofs.tolist()
    assert own.solve(target).dofs.tolist() != theirs.solve(target).dofs.tolist()  # the two folders do differ
    missing = iik("solve", "cmu/no_such", "1", "2", "3", "--models-dir", f"{mine}{SEP}{shipped}", cwd=root)
    [line] = notes(missing)
    assert "no model cmu/no_such" in line and str(mine) in line and str(shipped) in line
    assert "cmu/extra_leg" in line  # what is available, from every folder


# --- iik train and the shipped models ----------------------------------------------------------

@pytest.fixture(scope="module")
def clip():
    path = PROJECT.parent / "shared" / "mocap" / "deepmimic" / "walk.bvh"
    if not path.is_file():
        pytest.fail(f"{path} is missing: the tests need ../shared/mocap beside the project")
    return path


def train_args(clip, limb: str) -> list:
    return ["train", clip, "--skeleton", "deepmimic", "--limb", limb, "--chain", "right_hip,right_knee,right_ankle",
            "--end-effector", "end-site"]


def shipped_files() -> list[Path]:
    return sorted(SHIPPED.rglob("*"))


def test_train_from_the_project_root_leaves_the_shipped_models_alone(clip):
    before = shipped_files()
    proc = iik(*train_args(clip, "folders_check"), cwd=PROJECT)
    [line] = notes(proc)
    assert proc.returncode != 0, proc.stdout
    assert "shipped models" in line and "--models-dir" in line, line
    assert shipped_files() == before


def test_train_writes_into_the_first_folder_that_is_not_shipped(clip, tmp_path):
    before = shipped_files()
    mine = tmp_path / "mine"
    proc = iik(*train_args(clip, "folders_check"), cwd=PROJECT, env={"IIK_MODELS_DIR": f"models{SEP}{mine}"})
    assert proc.returncode == 0, proc.stderr
    assert (mine / "deepmimic" / "folders_check.iikm").is_file()
    assert str(mine) in proc.stdout  # the summary names the file written
    assert any("not the shipped models" in line for line in notes(proc)), proc.stderr
    assert shipped_files() == before
    # Only the shipped folder, given by the environment: refused as well.
    refused = iik(*train_args(clip, "folders_check"), cwd=tmp_path, env={"IIK_MODELS_DIR": str(SHIPPED)})
    assert refused.returncode != 0 and "shipped models" in refused.stderr
    assert shipped_files() == before
