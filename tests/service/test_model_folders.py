"""``iik serve`` on several models folders: ``--models-dir A:B`` and ``IIK_MODELS_DIR`` alike,
the first folder winning on equal ids, each model's folder, file hash and load time in
``/v1/models``, a missing folder named at start."""
from __future__ import annotations

import os
import shutil
from datetime import datetime, timezone

import httpx
import pytest

import model_files
from model_files import SHIPPED, sha256_of

SEP = os.pathsep


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """``mine`` holds a cmu/right_leg of its own; ``shipped`` copies of the shipped right leg and left arm."""
    root = tmp_path_factory.mktemp("served-folders")
    [variant] = model_files.train_variants(root / "trained", count=1)
    mine, shipped = root / "mine", root / "shipped"
    model_files.put(variant, mine / "cmu" / "right_leg.iikm")
    for name in ("right_leg", "left_arm"):
        model_files.put(SHIPPED / "cmu" / f"{name}.iikm", shipped / "cmu" / f"{name}.iikm")
    return mine, shipped


def listed(url: str) -> dict:
    return {m["id"]: m for m in httpx.get(url + "/v1/models").json()["models"]}


def check_first_folder_wins(url: str, mine, shipped) -> None:
    rows = listed(url)
    assert sorted(rows) == ["cmu/left_arm", "cmu/right_leg"]
    assert rows["cmu/right_leg"]["folder"] == str(mine)
    assert rows["cmu/right_leg"]["sha256"] == sha256_of(mine / "cmu" / "right_leg.iikm")
    assert rows["cmu/left_arm"]["folder"] == str(shipped)
    assert rows["cmu/left_arm"]["sha256"] == sha256_of(shipped / "cmu" / "left_arm.iikm")
    for row in rows.values():
        loaded = datetime.fromisoformat(row["loaded_at"].replace("Z", "+00:00"))
        assert abs((datetime.now(timezone.utc) - loaded).total_seconds()) < 3600
    target = [-3.0, -14.0, 1.0]
    answer = httpx.post(url + "/v1/models/cmu/right_leg/solve", json={"target": target}).json()
    assert answer["dofs"] == model_files.solver_of(mine / "cmu" / "right_leg.iikm").solve(target).dofs.tolist()
    detail = httpx.get(url + "/v1/models/cmu/right_leg").json()
    assert (detail["folder"], detail["sha256"]) == (str(mine), rows["cmu/right_leg"]["sha256"])


def test_the_first_folder_wins_and_each_model_names_its_folder(launch, folders):
    mine, shipped = folders
    server = launch(mine, "--models-dir", f"{mine}{SEP}{shipped}")
    check_first_folder_wins(server.url, mine, shipped)
    log = server.log()
    assert f"{shipped / 'cmu' / 'right_leg.iikm'} is shadowed by {mine / 'cmu' / 'right_leg.iikm'}" in log


def test_every_worker_serves_every_folder(launch, folders):
    mine, shipped = folders
    server = launch(mine, "--workers", "2", "--models-dir", f"{mine}{SEP}{shipped}")  # the last --models-dir wins
    model_files.wait_for(lambda: server.log().count("model(s) ready from") >= 2, 180, "both workers loading")
    with httpx.Client(base_url=server.url) as client:
        for _ in range(12):  # new connections are spread over the workers
            rows = {m["id"]: m for m in client.get("/v1/models", headers={"connection": "close"}).json()["models"]}
            assert (rows["cmu/right_leg"]["folder"], rows["cmu/left_arm"]["folder"]) == (str(mine), str(shipped))
    assert f"model file(s) under {mine}{SEP}{shipped}" in server.log()  # what the parent checked


def test_the_environment_names_several_folders_alike(folders, tmp_path):
    mine, shipped = folders
    server = model_files.start(tmp_path, tmp_path / "server.log", env={"IIK_MODELS_DIR": f"{mine}{SEP}{shipped}"})
    try:
        check_first_folder_wins(server.url, mine, shipped)
    finally:
        model_files.stop(server)


def test_a_missing_folder_is_one_line(run_iik, folders, tmp_path):
    mine, _ = folders
    process = run_iik("serve", "--models-dir", f"{mine}{SEP}{tmp_path / 'nowhere'}", "--port", "0")
    lines = [line for line in process.stderr.splitlines() if line.strip()]
    assert process.returncode != 0 and len(lines) == 1, process.stderr
    assert "nowhere" in lines[0] and "does not exist" in lines[0]
