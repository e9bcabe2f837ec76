"""What the data's numbers mean: given at training, kept in the model file, stated in the model
detail's ``space`` with the chain's rest positions."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from iik_core.model import DataSource
from iik_core.model_file import load_model
from iik_core.serialize import model_detail

CHAIN = "RightHip,RightKnee,RightAnkle"


def iik(*args):
    return subprocess.run([sys.executable, "-m", "iik_core.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_train_keeps_the_source_and_the_detail_states_it(tmp_path, mocap_file):
    done = iik("train", mocap_file("cmu", "131_01.bvh"), "--skeleton", "cmu", "--limb", "leg", "--chain", CHAIN,
               "--end-effector", "RightToe", "--units", "centimetres", "--metres-per-unit", "0.01", "--up", "+Y",
               "--forward", "+Z", "--data", "a test capture", "--models-dir", tmp_path)
    assert done.returncode == 0, done.stderr
    model = load_model(tmp_path / "cmu" / "leg.iikm")
    space = model_detail(model)["space"]
    assert (space["units"], space["metres_per_unit"], space["up"], space["forward"]) == ("centimetres", 0.01, "+Y", "+Z")
    assert space["right"] == "-X"  # right-handed, facing +Z with +Y up: the right hand is at -X
    assert space["handedness"] == "right" and space["data"] == "a test capture"
    rest = np.array(space["rest_positions"])
    np.testing.assert_allclose(rest, model.limb.forward(np.zeros(model.limb.dof)))
    assert space["limb_length"] == pytest.approx(float(np.linalg.norm(np.diff(rest, axis=0), axis=1).sum()))
    json.dumps(model_detail(model), allow_nan=False)


def test_without_a_source_the_fields_are_null(tmp_path, mocap_file):
    done = iik("train", mocap_file("cmu", "131_01.bvh"), "--skeleton", "cmu", "--limb", "leg", "--chain", CHAIN,
               "--end-effector", "RightToe", "--models-dir", tmp_path)
    assert done.returncode == 0, done.stderr
    space = model_detail(load_model(tmp_path / "cmu" / "leg.iikm"))["space"]
    assert space["units"] is None and space["up"] is None and space["right"] is None
    assert len(space["rest_positions"]) == 4


@pytest.mark.parametrize("args, message", [
    (["--up", "Y"], "--up must be one of"),
    (["--up", "+Y", "--forward=-Y"], "lie on one line"),  # a negative axis needs the = form
    (["--metres-per-unit", "-1"], "--metres-per-unit must be a positive number"),
])
def test_bad_source_options_are_one_line_errors(tmp_path, mocap_file, args, message):
    done = iik("train", mocap_file("cmu", "131_01.bvh"), "--skeleton", "cmu", "--limb", "leg", "--chain", CHAIN,
               "--end-effector", "RightToe", *args, "--models-dir", tmp_path)
    assert done.returncode != 0
    assert message in done.stderr and "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "cmu" / "leg.iikm").exists()


def test_the_shipped_models_state_their_data():
    from pathlib import Path

    models = Path(__file__).resolve().parents[1] / "models"
    cmu = model_detail(load_model(models / "cmu" / "right_leg.iikm"))["space"]
    assert (cmu["up"], cmu["forward"], cmu["right"]) == ("+Y", "+Z", "-X")
    assert cmu["metres_per_unit"] == pytest.approx(0.0254 / 0.45, rel=1e-4)
    dm = model_detail(load_model(models / "deepmimic" / "right_leg.iikm"))["space"]
    assert (dm["units"], dm["up"], dm["forward"], dm["right"]) == ("metres", "+Y", "+X", "+Z")


def test_right_is_forward_cross_up():
    assert DataSource(up="+Z", forward="+X").right == "-Y"
    assert DataSource(up="+Y", forward="+X").right == "+Z"
