"""Helpers for the engine clients' tests: the service suite's server helpers, tools, the plan.

The server is started with the service suite's own helpers (tests/service/conftest.py, loaded
by path: a conftest is not importable by name). Each client's test runs the engine's program
against it with the plan written to a file, and compares every printed answer with the
server's own HTTP answer for the same request (``checks.py``).
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.bvh import read_bvh
from iik_core.skeleton import Limb

HERE = Path(__file__).resolve().parent
PROJECT = HERE.parents[1]
MOCAP = PROJECT.parent / "shared" / "mocap"
MODEL = "cmu/right_leg"
LIMITS_MODEL = "cmu/right_arm"  # served beside the service suite's test models (see serve_with_the_arm)
# Directions out from the shoulder (limb space), tried in order for a target that only "soft"
# meets; the first few are where the captured arm (131_01/02: walking) never reached.
LIMITS_DIRECTIONS = [[1, 1, 0], [0, 1, 0], [1, 0.5, -0.5], [-1, 0, -0.5], [1, 0, 0], [0, 1, 1], [-1, -1, 0],
                     [0, 0, -1], [1, -0.5, 0.25], [-1, 1, 0]]
LIMITS_REACH = 0.8  # × limb length: well within the free limb's reach, so "soft" must meet it


def service_helpers():
    module = sys.modules.get("iik_service_fixtures")
    if module is None:
        spec = importlib.util.spec_from_file_location("iik_service_fixtures", PROJECT / "tests" / "service" / "conftest.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["iik_service_fixtures"] = module  # dataclasses look their module up while it loads
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules["iik_service_fixtures"]
            raise
    return module


def serve_with_the_arm(root: Path, request):
    """The service suite's test server (``serve_for_tests``), with ``LIMITS_MODEL`` in its models
    folder too: the arm is where the captured regions miss targets the limb reaches."""
    skeleton, limb = LIMITS_MODEL.split("/")
    folder = root / "models" / skeleton
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(PROJECT / "models" / skeleton / f"{limb}.iikm", folder / f"{limb}.iikm")
    yield from service_helpers().serve_for_tests(root, request)


def limits_case(url: str) -> dict:
    """A target of ``LIMITS_MODEL`` that the limb reaches but no posture inside the learned
    regions does: the first of ``LIMITS_DIRECTIONS`` at ``LIMITS_REACH`` × the limb's length
    that the server answers ``reachable: false`` with ``limits: "strict"``. The server finds
    it (the tests then check what each client is answered for it)."""
    import httpx

    base = f"/v1/models/{LIMITS_MODEL}"
    with httpx.Client(base_url=url, timeout=120) as http:
        detail = http.get(base).json()
        for direction in LIMITS_DIRECTIONS:
            unit = np.asarray(direction, float) / np.linalg.norm(direction)
            target = (unit * LIMITS_REACH * detail["limb_length"]).tolist()
            strict = http.post(base + "/solve", json={"target": target, "refine": True, "limits": "strict"}).json()
            if not strict["reachable"]:
                return {"model": LIMITS_MODEL, "target": target, "joints": [j["name"] for j in strict["joints"]]}
    pytest.fail(f"no direction of {LIMITS_DIRECTIONS} gives a target {LIMITS_MODEL} misses with strict limits")


def require_tool(name: str) -> str:
    """The tool's path; missing is a failure (ci-deps.sh installs it), never a skip."""
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is not installed: run `bash tests/clients/ci-deps.sh` (as root) first", pytrace=False)
    return path


GODOT_ADDON = PROJECT / "clients" / "godot" / "addons" / "iik"


def godot_project(root: Path, *scripts: Path) -> Path:
    """A throw-away Godot project holding the addon and the given scripts (at res://NAME)."""
    root.mkdir(parents=True, exist_ok=True)
    shutil.copytree(GODOT_ADDON, root / "addons" / "iik")
    for script in scripts:
        shutil.copy(script, root / script.name)
    (root / "project.godot").write_text("config_version=4\n")
    return root


def run_godot(project: Path, script: str, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """``godot3-server --no-window`` running ``script`` (a res:// path) of ``project``; fails the
    test when it exits non-zero or a script did not compile (Godot still exits 0 then)."""
    godot = require_tool("godot3-server")
    env = {**os.environ, "HOME": str(project), **(env or {})}  # Godot writes its settings under HOME
    run = subprocess.run([godot, "--no-window", "--path", str(project), "-s", script],
                         capture_output=True, text=True, timeout=timeout, env=env)
    script_errors = [line for line in run.stderr.splitlines() if "SCRIPT ERROR" in line or "Parse Error" in line
                     or line.startswith(("ClientCheck", "ReconnectCheck", "KeyCheck"))]
    assert run.returncode == 0 and not script_errors, run.stdout[-3000:] + run.stderr[-3000:]
    return run


def wxyz_of(matrices) -> np.ndarray:
    """Unit quaternions (w, x, y, z), w >= 0, of rotation matrices (scipy, not the project's code)."""
    xyzw = Rotation.from_matrix(matrices).as_quat()
    wxyz = np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1)
    return np.where(wxyz[..., :1] < 0, -wxyz, wxyz)


def heldout_frames(step: int = 5, count: int = 12):
    """Consecutive frames of the held-out hop 131_03: (toe targets, end-effector quaternions)."""
    path = MOCAP / "cmu" / "131_03.bvh"
    if not path.is_file():
        pytest.fail(f"{path} is missing: the tests need ../shared/mocap beside the project")
    motion = read_bvh(path)
    limb = Limb.from_motion(motion, ["RightHip", "RightKnee", "RightAnkle"], "RightToe")
    dofs = limb.raw_dofs(motion)[300:300 + step * count:step]
    positions = limb.forward(dofs)
    return positions[:, -1, :], wxyz_of(limb.end_frames(dofs))


def axis_angle_wxyz(axis, degrees) -> list[float]:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    half = np.radians(degrees) / 2
    return [float(np.cos(half)), *(np.sin(half) * axis).tolist()]


# Known rigid transforms for the world <-> limb conversion, with the change of axes written out
# by hand (engine coordinates -> model coordinates), independent of the clients' axes tables.
CONVERSIONS = [
    {"engine": "unity", "model_axes": "cmu", "change": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]],
     "parent_axis_angle": ([0, 1, 0], 90.0), "origin": [1.0, 2.0, 3.0], "rest_axis_angle": ([1, 0, 0], 0.0)},
    {"engine": "godot", "model_axes": "deepmimic", "change": [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
     "parent_axis_angle": ([1, 2, 3], 40.0), "origin": [-0.5, 1.0, 0.2], "rest_axis_angle": ([0, 0, 1], 30.0)},
    {"engine": "unreal", "model_axes": "cmu", "change": [[0, -1, 0], [0, 0, 1], [1, 0, 0]],
     "parent_axis_angle": ([0, 0, 1], 0.0), "origin": [0.0, 0.0, 0.0], "rest_axis_angle": ([0, 1, 0], 0.0)},
    {"engine": "godot", "model_axes": "cmu", "change": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
     "parent_axis_angle": ([0, 1, 0], 180.0), "origin": [0.0, 10.0, 0.0], "rest_axis_angle": ([0, 1, 0], 0.0)},
]
POINTS = [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [-3.0, -14.0, 1.0], [0.25, -0.5, 7.0]]
ROTATIONS_AXIS_ANGLE = [([0, 1, 0], 0.0), ([1, 0, 0], 90.0), ([1, -2, 0.5], 33.0), ([0, 0, 1], -120.0)]


def make_plan(url: str, ws_url: str) -> dict:
    targets, orientations = heldout_frames()
    conversions = [{
        "engine": c["engine"], "model_axes": c["model_axes"], "change": c["change"],
        "parent_wxyz": axis_angle_wxyz(*c["parent_axis_angle"]), "origin": c["origin"],
        "rest_wxyz": axis_angle_wxyz(*c["rest_axis_angle"]),
        "points": POINTS, "rotations": [axis_angle_wxyz(*r) for r in ROTATIONS_AXIS_ANGLE],
    } for c in CONVERSIONS]
    return {
        "url": url, "ws_url": ws_url, "model": MODEL,
        # Three single targets: two real toe positions and one out of reach.
        "targets": [targets[0].tolist(), targets[6].tolist(), [40.0, -3.0, 5.0]],
        "track_path": targets.tolist(),
        "orientation_case": {"target": targets[3].tolist(), "orientation": orientations[3].tolist()},
        "conversions": conversions,
        # A target only "soft" meets (limits_case), for each client's limits option.
        "limits_case": limits_case(url),
    }
