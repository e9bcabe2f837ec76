"""Shared fixtures for the core test suite.

The motion-capture clips live beside the project (``../shared/mocap``) and are read in place.
Their absence is a failure of the test set-up, never a reason to skip.

Test modules never import this file (another conftest further down the tree would shadow the
name ``conftest``); everything they share comes through fixtures.

Expensive objects (trained models, solvers, the held-out truth) are session-scoped: every
module that needs the CMU right-leg map trained on 131_01 + 131_02 gets the same one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.bvh import Motion, read_bvh
from iik_core.model import IKModel, TrainingData, load_training_data, train_model
from iik_core.skeleton import Limb
from iik_core.solver import Solver

MOCAP = Path(__file__).resolve().parents[1].parent / "shared" / "mocap"
CMU_CHAIN = ("RightHip", "RightKnee", "RightAnkle")
CMU_END = "RightToe"
DM_CHAIN = ("right_hip", "right_knee", "right_ankle")
DM_END = "end-site"
HELDOUT_STEP = 10  # every 10th frame of 131_03


def mocap_path(*parts: str) -> Path:
    """A clip under ../shared/mocap; fails the test when it is missing."""
    path = MOCAP.joinpath(*parts)
    if not path.is_file():
        pytest.fail(f"motion-capture clip {path} is missing: the tests need ../shared/mocap beside the project")
    return path


def deepmimic_paths() -> list[Path]:
    paths = sorted((MOCAP / "deepmimic").glob("*.bvh"))
    if not paths:
        pytest.fail(f"no DeepMimic clips under {MOCAP / 'deepmimic'}")
    return paths


# --- an FK written independently of the library, on scipy's rotations ------------------------


def reference_fk(offsets, end_offset, axes, dofs) -> np.ndarray:
    """Limb-space positions ``(n, n_joints + 1, 3)`` with scipy rotations (intrinsic, upper case).

    ``axes`` is one string per joint (``"ZYX"``, ``"Z"``, ``""``), ``dofs`` ``(n, dof)`` degrees.
    """
    dofs = np.atleast_2d(np.asarray(dofs, dtype=float))
    n = dofs.shape[0]
    offsets = np.asarray(offsets, dtype=float)
    frame = np.tile(np.eye(3), (n, 1, 1))
    points = [np.zeros((n, 3))]
    start = 0
    for i, ax in enumerate(axes):
        if i > 0:
            points.append(points[-1] + frame @ offsets[i])
        if ax:
            angles = dofs[:, start : start + len(ax)]
            frame = frame @ Rotation.from_euler(ax, angles, degrees=True).as_matrix()
        start += len(ax)
    points.append(points[-1] + frame @ np.asarray(end_offset, dtype=float))
    return np.stack(points, axis=1)


def reference_quaternions(axes, dofs) -> np.ndarray:
    """Per joint ``(w, x, y, z)`` with ``w >= 0`` from scipy, ``(n_joints, 4)`` for one posture."""
    out, start = [], 0
    for ax in axes:
        if ax:
            q = Rotation.from_euler(ax, dofs[start : start + len(ax)], degrees=True).as_quat()
            q = np.array([q[3], q[0], q[1], q[2]])
        else:
            q = np.array([1.0, 0.0, 0.0, 0.0])
        out.append(-q if q[0] < 0 else q)
        start += len(ax)
    return np.array(out)


@pytest.fixture(scope="session")
def mocap_file():
    """``mocap_file("cmu", "131_01.bvh")``: the clip's path; the test fails when it is missing."""
    return mocap_path


@pytest.fixture(scope="session")
def deepmimic_files() -> list[Path]:
    return deepmimic_paths()


@pytest.fixture(scope="session")
def ref_fk():
    return reference_fk


@pytest.fixture(scope="session")
def ref_quaternions():
    return reference_quaternions


# --- the contract's Solution object --------------------------------------------------------


def check_solution_dict(doc: dict, joint_names, channels, target=None) -> None:
    """Assert ``doc`` has the contract's Solution fields, types and internal consistency."""
    expected = {"dofs", "joints", "positions", "end_effector", "error", "reachable", "neuron", "refined", "iterations"}
    assert expected <= set(doc), f"missing fields: {expected - set(doc)}"
    dof = sum(len(c) for c in channels)
    assert isinstance(doc["dofs"], list) and len(doc["dofs"]) == dof
    assert all(isinstance(v, float) and math.isfinite(v) for v in doc["dofs"])
    assert isinstance(doc["joints"], list) and len(doc["joints"]) == len(joint_names)
    start = 0
    for joint, name, chans in zip(doc["joints"], joint_names, channels):
        assert joint["name"] == name
        assert joint["channels"] == list(chans)
        assert joint["rotation_deg"] == doc["dofs"][start : start + len(chans)]
        quat = np.array(joint["quaternion_wxyz"], dtype=float)
        assert quat.shape == (4,) and quat[0] >= 0
        assert np.linalg.norm(quat) == pytest.approx(1.0, abs=1e-9)
        axes = "".join(c[0] for c in chans)
        expect = reference_quaternions([axes], np.array(joint["rotation_deg"]))[0]
        np.testing.assert_allclose(quat, expect, atol=1e-9)
        start += len(chans)
    positions = np.array(doc["positions"], dtype=float)
    assert positions.shape == (len(joint_names) + 1, 3)
    np.testing.assert_array_equal(positions[0], [0.0, 0.0, 0.0])
    assert doc["end_effector"] == doc["positions"][-1]
    assert isinstance(doc["error"], float) and doc["error"] >= 0
    assert isinstance(doc["reachable"], bool)
    assert doc["neuron"] is None or (isinstance(doc["neuron"], int) and not isinstance(doc["neuron"], bool))
    assert isinstance(doc["refined"], bool)
    assert isinstance(doc["iterations"], int) and doc["iterations"] >= 0
    if not doc["refined"]:
        assert doc["iterations"] == 0
    if target is not None:
        assert doc["error"] == pytest.approx(float(np.linalg.norm(positions[-1] - np.asarray(target))), rel=1e-9, abs=1e-12)


@pytest.fixture(scope="session")
def check_solution():
    return check_solution_dict


def inside_limits_of(model, dofs) -> np.ndarray:
    """Per posture of channel values ``dofs`` (any encoding): every joint inside its region."""
    dofs = np.asarray(dofs, dtype=float)
    return model.limits.contains(model.space, model.space.from_channels(dofs)).all(axis=-1)


@pytest.fixture(scope="session")
def inside_limits():
    return inside_limits_of


# --- data and trained models ---------------------------------------------------------------


@pytest.fixture(scope="session")
def cmu_paths() -> dict[str, Path]:
    return {name: mocap_path("cmu", f"{name}.bvh") for name in ("131_01", "131_02", "131_03")}


@pytest.fixture(scope="session")
def cmu_training(cmu_paths) -> TrainingData:
    """The right leg of 131_01 + 131_02 (walks)."""
    return load_training_data([cmu_paths["131_01"], cmu_paths["131_02"]], list(CMU_CHAIN), CMU_END)


@pytest.fixture(scope="session")
def cmu_model(cmu_training) -> IKModel:
    """A UPM with the paper's parameters, trained once per session on 131_01 + 131_02."""
    return train_model("cmu", "right_leg", cmu_training, progress=False)


@pytest.fixture(scope="session")
def cmu_solver(cmu_model) -> Solver:
    return Solver(cmu_model)


@dataclass(frozen=True)
class HeldOut:
    """Frames of 131_03 (hop), never seen in training: raw dofs and true limb-space positions."""

    motion: Motion
    limb: Limb
    dofs: np.ndarray  # (n, 9) as stored in the file
    positions: np.ndarray  # (n, 4, 3): hip, knee, ankle, toe

    @property
    def targets(self) -> np.ndarray:
        return self.positions[:, -1, :]


@pytest.fixture(scope="session")
def heldout(cmu_paths, cmu_training) -> HeldOut:
    motion = read_bvh(cmu_paths["131_03"])
    limb = Limb.from_motion(motion, list(CMU_CHAIN), CMU_END)
    # The comparison is only fair if the held-out leg has the training leg's bones.
    np.testing.assert_allclose(limb.offsets, cmu_training.limb.offsets, rtol=0, atol=1e-9)
    np.testing.assert_allclose(limb.end_offset, cmu_training.limb.end_offset, rtol=0, atol=1e-9)
    dofs = limb.raw_dofs(motion)[::HELDOUT_STEP]
    positions = reference_fk(limb.offsets, limb.end_offset, limb.axes, dofs)
    return HeldOut(motion, limb, dofs, positions)


@pytest.fixture(scope="session")
def dm_training() -> TrainingData:
    """The DeepMimic right leg (hip 3 channels, hinge knee 1 channel, ankle 3) from every clip."""
    return load_training_data(deepmimic_paths(), list(DM_CHAIN), DM_END)


@pytest.fixture(scope="session")
def dm_model(dm_training) -> IKModel:
    return train_model("deepmimic", "right_leg", dm_training, progress=False)


@pytest.fixture(scope="session")
def dm_solver(dm_model) -> Solver:
    return Solver(dm_model)


# --- command-line options --------------------------------------------------------------------


def pytest_addoption(parser) -> None:
    # Registered here, in the initial conftest, so the option exists whatever paths are given.
    parser.addoption(
        "--container", metavar="IMAGE", default=None,
        help="run the service suite against IMAGE started with podman (see the README's section on the service image), "
             "and collect tests/container; e.g. --container localhost/iik:test",
    )
    parser.addoption(
        "--tier", choices=TIERS, default="all",
        help="quick: the core and the service tests that fit a coffee break (the README's test command); "
             "rest: every other test; all (the default): both",
    )


# --- test tiers --------------------------------------------------------------------------------
# A test's tier follows from where it lives, so a new test needs no mark: one under tests/ or
# tests/service/ is quick unless its module is listed below; one in another folder (browser,
# engine clients, container, fleet: real Chromium, Godot, Mono, HAProxy) is in the rest. The
# slow service modules are those that start many servers of their own, each warming up
# (measured with --durations; see docs/testing.md). `--tier quick` then `--tier rest` together
# run every test once.

TIERS = ("quick", "rest", "all")
QUICK_FOLDERS = {"", "service"}  # relative to tests/
SLOW_MODULES = {  # seconds: measured with --durations on 2 shared cores (docs/testing.md)
    "service/test_startup.py",           # cold and warm starts, stops during the warm-up: ~300
    "service/test_heavy_work.py",        # servers with and without heavy-work processes, kills: ~420
    "service/test_draining.py",          # SIGTERM and grace periods, one server per case: ~70
    "service/test_openapi_fuzz.py",      # schemathesis over every route: 189
    "service/test_abuse_frames.py",      # a server per WebSocket abuse: 137
    "service/test_api_keys.py",          # servers with key files: 114
    "service/test_abuse_connections.py", # slow clients, descriptor limits: 92
    "service/test_abuse_work.py",        # budgets and deadlines on servers of their own: 71
    "service/test_abuse_headers.py",     # 32 MB headers, servers of their own: 65
    "service/test_serving_stack.py",     # h11/asyncio fallback, workers: 55
    "service/test_operations.py",        # workers, kills, shutdown: 53
    "service/test_service_cli.py",       # iik serve's options, several workers: 53
    "service/test_abuse_startup.py",     # servers that fail to start
    "service/test_scale.py",             # many connections
}
TESTS = Path(__file__).resolve().parent


def tier_of(path: Path) -> str:
    """``quick`` or ``rest`` for a test module at ``path``."""
    try:
        relative = path.resolve().relative_to(TESTS)
    except ValueError:
        return "rest"
    folder = relative.parent.as_posix()
    if folder == ".":
        folder = ""
    if folder not in QUICK_FOLDERS or relative.as_posix() in SLOW_MODULES:
        return "rest"
    return "quick"


def pytest_collection_modifyitems(config, items) -> None:
    tier = config.getoption("--tier")
    if tier == "all":
        return
    kept, dropped = [], []
    for item in items:
        (kept if tier_of(Path(str(item.path))) == tier else dropped).append(item)
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = kept
