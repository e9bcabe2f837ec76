"""The DOF range table: learned min/max, the JSON override file in both forms, and its refusals."""
from __future__ import annotations

import json

import numpy as np
import pytest

from iik_core.limits import DofRanges, RangeFileError
from iik_core.model import train_model
from iik_core.posture_map import UPMParams
from iik_core.skeleton import Limb

# The CMU right leg's shape: three joints with Z, Y, X channels (9 DOF).
LIMB = Limb(
    joint_names=("RightHip", "RightKnee", "RightAnkle"),
    channels=(("Zrotation", "Yrotation", "Xrotation"),) * 3,
    offsets=np.array([[0, 0, 0], [0, -7, 0], [0, -7, 0]], dtype=float),
    end_offset=np.array([0, 0, 2.0]),
    end_effector="RightToe",
)


@pytest.fixture
def ranges():
    return DofRanges(np.arange(9.0) - 20, np.arange(9.0) + 20)


def write(tmp_path, document, name="ranges.json"):
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    return path


def test_from_data_is_min_and_max_per_dof():
    postures = np.array([[1.0, -5.0, 7.0], [3.0, 2.0, 7.0], [-2.0, 0.0, 7.5]])
    r = DofRanges.from_data(postures)
    np.testing.assert_array_equal(r.lo, [-2.0, -5.0, 7.0])
    np.testing.assert_array_equal(r.hi, [3.0, 2.0, 7.5])
    assert r.source == "data"
    assert r.as_list() == [[-2.0, 3.0], [-5.0, 2.0], [7.0, 7.5]]
    assert r.contains(postures).all()
    assert list(r.contains(np.array([[0, 0, 7.2], [3.1, 0, 7.2], [0, -5.1, 7.2]]))) == [True, False, False]
    assert r.outside_share(np.array([[4.0, 0.0, 7.0], [0.0, 0.0, 8.0]])) == pytest.approx(2 / 6)
    assert r.outside_share(postures) == 0.0


def test_model_ranges_are_the_training_postures_extremes(cmu_training, cmu_model):
    np.testing.assert_array_equal(cmu_model.ranges.lo, cmu_training.postures.min(axis=0))
    np.testing.assert_array_equal(cmu_model.ranges.hi, cmu_training.postures.max(axis=0))
    # The map's neurons are averages of real postures, so they lie inside the table as well.
    assert cmu_model.ranges.contains(cmu_model.posture_map.weights).all()


def test_override_full_list(tmp_path, ranges):
    pairs = [[-10.0 - i, 10.0 + i] for i in range(9)]
    out = ranges.with_override(write(tmp_path, {"dof_ranges": pairs}), LIMB)
    np.testing.assert_array_equal(out.lo, [p[0] for p in pairs])
    np.testing.assert_array_equal(out.hi, [p[1] for p in pairs])
    assert out.source == "data+ranges.json"
    np.testing.assert_array_equal(ranges.lo, np.arange(9.0) - 20)  # the original is unchanged


def test_override_per_joint_and_channel(tmp_path, ranges):
    out = ranges.with_override(write(tmp_path, {"joints": {"RightKnee": {"Xrotation": [0, 150]},
                                                           "RightHip": {"Zrotation": [-5, 5.5]}}}), LIMB)
    # RightKnee is joint 1 (DOFs 3..5); Xrotation is its third channel: DOF 5. RightHip Zrotation: DOF 0.
    expected_lo, expected_hi = ranges.lo.copy(), ranges.hi.copy()
    expected_lo[5], expected_hi[5] = 0.0, 150.0
    expected_lo[0], expected_hi[0] = -5.0, 5.5
    np.testing.assert_array_equal(out.lo, expected_lo)
    np.testing.assert_array_equal(out.hi, expected_hi)


def test_override_both_forms_joints_applied_after_the_list(tmp_path, ranges):
    document = {"dof_ranges": [[-1, 1]] * 9, "joints": {"RightAnkle": {"Yrotation": [-30, 40]}}}
    out = ranges.with_override(write(tmp_path, document), LIMB)
    np.testing.assert_array_equal(out.lo, [-1, -1, -1, -1, -1, -1, -1, -30, -1])
    np.testing.assert_array_equal(out.hi, [1, 1, 1, 1, 1, 1, 1, 40, 1])


def test_a_point_range_is_allowed(tmp_path, ranges):
    out = ranges.with_override(write(tmp_path, {"joints": {"RightKnee": {"Yrotation": [0, 0]}}}), LIMB)
    assert (out.lo[4], out.hi[4]) == (0.0, 0.0)


@pytest.mark.parametrize(
    "document, words",
    [
        ({"dof_ranges": [[-1, 1]] * 8}, ["dof_ranges", "9"]),  # wrong length
        ({"dof_ranges": [[-1, 1]] * 10}, ["dof_ranges"]),
        ({"dof_ranges": {"a": 1}}, ["dof_ranges"]),
        ({"joints": {"LeftKnee": {"Xrotation": [0, 1]}}}, ["LeftKnee"]),  # unknown joint
        ({"joints": {"RightKnee": {"Wrotation": [0, 1]}}}, ["RightKnee", "Wrotation"]),  # unknown channel
        ({"joints": {"RightKnee": {"Xposition": [0, 1]}}}, ["Xposition"]),  # not a DOF
        ({"joints": {"RightKnee": [0, 1]}}, ["RightKnee"]),
        ({"dof_ranges": [[5, 1]] + [[-1, 1]] * 8}, ["dof_ranges[0]", "lo"]),  # lo > hi
        ({"joints": {"RightKnee": {"Xrotation": [150, 0]}}}, ["RightKnee", "Xrotation"]),
        ('{"dof_ranges": [[NaN, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1]]}',
         ["dof_ranges[0]"]),  # NaN
        ('{"joints": {"RightHip": {"Zrotation": [-Infinity, 1]}}}', ["RightHip"]),
        ({"joints": {"RightHip": {"Zrotation": [0, 1, 2]}}}, ["RightHip"]),
        ({"joints": {"RightHip": {"Zrotation": ["0", 1]}}}, ["RightHip"]),
        ({"joints": {"RightHip": {"Zrotation": [False, True]}}}, ["RightHip"]),
        ('{"dof_ranges": [[-1, 1]', ["JSON"]),  # not JSON
        ("\xff\xfe not text", []),
        ("[[-1, 1]]", ["object"]),  # JSON, but not an object
        ({"dof_range": [[-1, 1]] * 9}, ["dof_range"]),  # a misspelt field is not silently ignored
    ],
)
def test_bad_override_files_are_named_in_the_error(tmp_path, ranges, document, words):
    path = write(tmp_path, document, name="limits-override.json")
    if isinstance(document, str) and document.startswith("\xff"):
        path.write_bytes(b"\xff\xfe\x00not text")
    with pytest.raises(RangeFileError) as err:
        ranges.with_override(path, LIMB)
    message = str(err.value)
    assert str(path) in message
    assert "\n" not in message
    for word in words:
        assert word in message
    assert isinstance(err.value, ValueError)


def test_missing_override_file_is_named(tmp_path, ranges):
    path = tmp_path / "nowhere.json"
    with pytest.raises(RangeFileError, match="nowhere.json"):
        ranges.with_override(path, LIMB)


def test_training_with_an_override_stores_it(tmp_path, cmu_training):
    path = write(tmp_path, {"joints": {"RightKnee": {"Xrotation": [0, 150]}}}, name="knee.json")
    small = UPMParams(radius=40.0, max_neurons=50)
    model = train_model("cmu", "right_leg", cmu_training, small, range_override=path, progress=False)
    assert (model.ranges.lo[5], model.ranges.hi[5]) == (0.0, 150.0)
    np.testing.assert_array_equal(model.ranges.lo[:5], cmu_training.postures.min(axis=0)[:5])
    assert model.ranges.source == "data+knee.json"
    assert model.training_info()["dof_ranges_source"] == "data+knee.json"
