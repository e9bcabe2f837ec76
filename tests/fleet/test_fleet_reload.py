"""``deploy/fleet.sh reload``: every replica reloads its models and API keys in place while rigs
stream through HAProxy: each replica serves the new file afterwards, and no rig loses a frame,
gets an error or reconnects. A replica that is down is named and the others reload; a bad file
makes the command exit 1 naming it, while the old model serves on.
"""
from __future__ import annotations

import asyncio
import hashlib
import os
import shutil
import sys
import threading
from pathlib import Path

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import PROJECT, new_fleet  # noqa: E402
from rig import Rig  # noqa: E402

sys.path.insert(0, str(PROJECT / "tests" / "service"))
import model_files  # noqa: E402

REPLICAS = 2
LEG = "cmu/right_leg"


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def served(tmp_path_factory, request):
    """A fleet of 2 replicas on a folder of its own (a variant right leg, the shipped left leg),
    watching off: only ``fleet.sh reload`` makes the replicas look at it again."""
    root = tmp_path_factory.mktemp("fleet-reload")
    variants = model_files.train_variants(root / "variants", count=2)
    folder = root / "models"
    model_files.put(variants[0], folder / "cmu" / "right_leg.iikm")
    model_files.put(PROJECT / "models" / "cmu" / "left_leg.iikm", folder / "cmu" / "left_leg.iikm")
    fleet = new_fleet(root / "run", IIK_MODELS_DIR=str(folder), IIK_WATCH_INTERVAL="0")
    fleet.run("up", str(REPLICAS))
    try:
        yield fleet, folder, variants
    finally:
        fleet.run("down", check=False)
        if request.session.testsfailed:
            sys.stderr.write(f"\n{fleet.logs()}\n")


def replica_shas(fleet) -> list[str]:
    return [model_files.served_sha(fleet.replica_url(i), LEG) for i in range(1, REPLICAS + 1)]


async def _stream_while(fleet, action) -> list[Rig]:
    stop = asyncio.Event()
    rigs = [Rig(fleet.ws_url, f"rig{i}") for i in range(8)]
    tasks = [asyncio.create_task(rig.run(stop)) for rig in rigs]
    for rig in rigs:
        await asyncio.wait_for(rig.connected.wait(), timeout=60)
    await asyncio.sleep(1.0)
    result = await asyncio.to_thread(action)
    await asyncio.sleep(1.0)
    stop.set()
    await asyncio.gather(*tasks)
    return rigs, result


def test_reload_reaches_every_replica_and_no_rig_notices(served):
    fleet, folder, variants = served
    assert replica_shas(fleet) == [sha256_of(variants[0])] * REPLICAS
    failures, stop = [], threading.Event()

    def http_client() -> None:
        with httpx.Client(base_url=fleet.url, timeout=30) as client:
            while not stop.is_set():
                answer = client.post(f"/v1/models/{LEG}/solve", json={"target": [-3.0, -14.0, 1.0], "refine": True})
                if answer.status_code != 200:
                    failures.append(answer.text)

    def replace_and_reload():
        model_files.put(variants[1], folder / "cmu" / "right_leg.iikm")
        return fleet.run("reload")

    http = threading.Thread(target=http_client)
    http.start()
    try:
        rigs, done = asyncio.run(_stream_while(fleet, replace_and_reload))
    finally:
        stop.set()
        http.join(60)
    lines = done.stdout.splitlines()
    assert [":".join(line.split(":")[:2]) for line in lines] == [f"deploy/fleet.sh: replica {i}" for i in range(1, REPLICAS + 1)]
    assert all("1 replaced (cmu/right_leg)" in line for line in lines), lines
    assert replica_shas(fleet) == [sha256_of(variants[1])] * REPLICAS
    assert failures == []
    for rig in rigs:
        assert len(rig.first_sent) > 100, rig.name
        assert rig.lost() == [] and rig.duplicated() == [], rig.name
        assert [a for a in rig.answers if a.error] == [], rig.name
        assert rig.reconnects == [], rig.name  # reloaded in place: no connection was cut
    assert fleet.states() == {i: "ready" for i in range(1, REPLICAS + 1)}


def test_reload_names_a_bad_file_and_a_replica_that_is_down(served, tmp_path):
    fleet, folder, variants = served
    before = replica_shas(fleet)
    good = folder / "cmu" / "right_leg.iikm"
    saved = tmp_path / "right_leg.iikm"
    shutil.copy(good, saved)
    broken = tmp_path / "broken.iikm"
    broken.write_bytes(saved.read_bytes()[:4000])
    model_files.put(broken, good)
    try:
        done = fleet.run("reload", check=False)
        assert done.returncode == 1, done.stdout + done.stderr
        assert done.stderr.count("skipped model file") == REPLICAS and str(good) in done.stderr, done.stderr
        assert replica_shas(fleet) == before  # the old model serves on
        fleet.run("kill", "2")
        model_files.put(saved, good)
        partial = fleet.run("reload", check=False)
        assert partial.returncode == 0, partial.stdout + partial.stderr
        assert "replica 2 is down: not reloaded" in partial.stderr
        assert partial.stdout.startswith("deploy/fleet.sh: replica 1:") and "replica 2:" not in partial.stdout
    finally:
        model_files.put(saved, good)
        fleet.restore(REPLICAS)
