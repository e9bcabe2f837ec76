"""Model files for the tests of folders and reloads: variants of a shipped model that answer
differently under the same id, trained once per session from the shared clips, and ways to put
a file in a served folder as tools do (an atomic rename, as ``iik train`` writes; a copy in
place, as ``cp`` does).

Imported by the test modules of this folder (``import model_files``).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import time
from pathlib import Path

import httpx

import wire
from iik_core.model import load_training_data, train_model
from iik_core.model_file import load_model, save_model
from iik_core.posture_map import UPMParams
from iik_core.solver import Solver

PROJECT = Path(__file__).resolve().parents[2]
SHIPPED = PROJECT / "models"
MOCAP = PROJECT.parent / "shared" / "mocap"
LEG_CHAIN = ["RightHip", "RightKnee", "RightAnkle"]
LEG_END = "RightToe"


def train_variants(folder: Path, count: int = 2) -> list[Path]:
    """``count`` cmu/right_leg files of their own (one clip, few neurons, each its seed), under
    ``folder/N/cmu/right_leg.iikm``: same id as the shipped leg, other answers."""
    clip = MOCAP / "cmu" / "131_01.bvh"
    if not clip.is_file():
        raise FileNotFoundError(f"{clip} is missing: the tests need ../shared/mocap beside the project")
    data = load_training_data([clip], LEG_CHAIN, LEG_END)
    paths = []
    for n in range(count):
        model = train_model("cmu", "right_leg", data, UPMParams(max_neurons=150 + 50 * n, seed=11 + n), progress=False)
        paths.append(save_model(model, folder / str(n) / "cmu" / "right_leg.iikm"))
    return paths


def sha256_of(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def put(source: Path, target: Path) -> None:
    """``source`` at ``target`` in one rename (a reader sees the old file or the new one)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    shutil.copyfile(source, temporary)
    os.replace(temporary, target)


def solver_of(path: Path) -> Solver:
    return Solver(load_model(path))


def served_sha(url: str, model_id: str, headers: dict | None = None) -> str | None:
    """The sha256 the server lists for ``model_id`` (None when it lists none), on a new connection."""
    answer = httpx.get(url + "/v1/models", headers={"connection": "close", **(headers or {})}, timeout=30)
    answer.raise_for_status()
    for model in answer.json()["models"]:
        if model["id"] == model_id:
            return model["sha256"]
    return None


def wait_for(condition, timeout: float = 30.0, what: str = "the condition"):
    """Poll ``condition()`` until it is truthy (its value), failing after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not happen within {timeout:.0f} s")
        time.sleep(0.05)


def start(cwd: Path, log_path: Path, *options: str, env: dict | None = None, warm: bool = True):
    """``iik serve --port P OPTIONS`` run in ``cwd``, without the ``--models-dir`` the suite's
    ``launch`` always gives (to test the default and the environment); a conftest ``Server``.
    Stop it with :func:`stop`."""
    import subprocess

    helpers = wire.service_helpers()
    port = helpers.free_port()
    with log_path.open("wb") as log:
        process = subprocess.Popen([*helpers.iik_command(), "serve", "--port", str(port), *options], stdout=log,
                                   stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}, cwd=cwd)
    server = helpers.Server(f"http://127.0.0.1:{port}", process, log_path)
    helpers.wait_ready(server)
    if warm:
        helpers.wait_warm(server)
    return server


def stop(server) -> None:
    wire.service_helpers().stop_server(server)
