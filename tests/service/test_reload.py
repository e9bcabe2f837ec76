"""Live reload of ``iik serve``: files added, replaced or removed in a served folder are picked
up by watching, by SIGHUP (models and API keys, one process or several workers, nothing dropped)
and by ``POST /v1/admin/reload`` / ``iik reload``. A request in flight finishes on the model it
started with; a tracked stream on a replaced model starts afresh and says so; a bad new file is
skipped with one log line while the old model serves on.

Against real servers on loopback; models are variants of the shipped right leg (model_files.py).
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import threading
import time

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

import model_files
import wire
from model_files import SHIPPED, put, sha256_of, solver_of, wait_for

LEG, ARM = "cmu/right_leg", "cmu/left_arm"
TARGET = [-3.0, -14.0, 1.0]
NO_WATCH = {"IIK_WATCH_INTERVAL": "0"}  # reloads only when asked: what a test asks, and nothing else


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    """Two cmu/right_leg files that answer differently (and both unlike the shipped leg)."""
    first, second = model_files.train_variants(tmp_path_factory.mktemp("variants"), count=2)
    assert solver_of(first).solve(TARGET).dofs.tolist() != solver_of(second).solve(TARGET).dofs.tolist()
    return first, second


@pytest.fixture
def folder(tmp_path, variants):
    """A served folder: the first variant as cmu/right_leg, and the shipped left arm."""
    models = tmp_path / "models"
    put(variants[0], models / "cmu" / "right_leg.iikm")
    put(SHIPPED / "cmu" / "left_arm.iikm", models / "cmu" / "left_arm.iikm")
    return models


def solve(url: str, model: str = LEG, target=TARGET, **options) -> httpx.Response:
    return httpx.post(f"{url}/v1/models/{model}/solve", json={"target": target, **options}, timeout=30)


def dofs_of(url: str, **options) -> list:
    answer = solve(url, **options)
    assert answer.status_code == 200, answer.text
    return answer.json()["dofs"]


def reload_lines(server, why: str) -> list[str]:
    return [line for line in server.log().splitlines() if f"reload done ({why})" in line]


def key_hash(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


# --- watching -----------------------------------------------------------------------------------

def test_a_model_trained_into_a_served_folder_answers_without_a_restart(launch, folder, mocap_file):
    server = launch(folder)
    walk = mocap_file("deepmimic", "walk.bvh")
    trained = subprocess.run([*wire.service_helpers().iik_command(), "train", str(walk), "--skeleton", "deepmimic",
                              "--limb", "right_leg", "--chain", "right_hip,right_knee,right_ankle",
                              "--end-effector", "end-site", "--models-dir", str(folder)],
                             capture_output=True, text=True, timeout=300)
    assert trained.returncode == 0, trained.stderr
    answer = wait_for(lambda: (r := solve(server.url, "deepmimic/right_leg", [0.1, -0.8, 0.1])).status_code == 200 and r,
                      30, "the trained model answering")
    expected = solver_of(folder / "deepmimic" / "right_leg.iikm").solve([0.1, -0.8, 0.1])
    assert answer.json()["dofs"] == expected.dofs.tolist()
    assert "model deepmimic/right_leg added" in server.log()
    ids = [m["id"] for m in httpx.get(server.url + "/v1/models").json()["models"]]
    assert "deepmimic/right_leg" in ids
    document = httpx.get(server.url + "/openapi.json").json()
    assert "/v1/models/deepmimic/right_leg/solve" in document["paths"]  # its own operations are documented


def test_a_replaced_model_serves_its_new_answers(launch, folder, variants):
    server = launch(folder)
    before = {m["id"]: m for m in httpx.get(server.url + "/v1/models").json()["models"]}[LEG]
    assert dofs_of(server.url) == solver_of(variants[0]).solve(TARGET).dofs.tolist()
    put(variants[1], folder / "cmu" / "right_leg.iikm")
    wait_for(lambda: model_files.served_sha(server.url, LEG) == sha256_of(variants[1]), 30, "the replacement")
    assert dofs_of(server.url) == solver_of(variants[1]).solve(TARGET).dofs.tolist()
    after = {m["id"]: m for m in httpx.get(server.url + "/v1/models").json()["models"]}[LEG]
    assert after["loaded_at"] > before["loaded_at"] and after["neurons"] != before["neurons"]
    detail = httpx.get(server.url + f"/v1/models/{LEG}").json()
    assert detail["sha256"] == after["sha256"] and detail["neurons"] == after["neurons"]
    space = httpx.get(server.url + f"/v1/models/{LEG}/space")
    assert space.status_code == 200 and space.json()["limb_length"] == pytest.approx(detail["limb_length"])
    [line] = [line for line in server.log().splitlines() if f"model {LEG} replaced" in line]
    assert sha256_of(variants[0])[:12] in line and sha256_of(variants[1])[:12] in line


def test_a_removed_model_is_no_longer_served(launch, folder):
    server = launch(folder)
    (folder / "cmu" / "left_arm.iikm").unlink()
    wait_for(lambda: solve(server.url, ARM, [0.0, -7.0, 0.5]).status_code == 404, 30, "the removal")
    assert solve(server.url, ARM, [0.0, -7.0, 0.5]).json()["error"]["code"] == "unknown_model"
    assert [m["id"] for m in httpx.get(server.url + "/v1/models").json()["models"]] == [LEG]
    put(SHIPPED / "cmu" / "left_arm.iikm", folder / "cmu" / "left_arm.iikm")  # put back: served again
    wait_for(lambda: solve(server.url, ARM, [0.0, -7.0, 0.5]).status_code == 200, 30, "the model's return")


def test_a_bad_new_file_is_skipped_once_and_the_old_model_serves_on(launch, folder, variants, tmp_path):
    server = launch(folder)
    served = dofs_of(server.url)
    broken = tmp_path / "broken.iikm"
    broken.write_bytes(variants[1].read_bytes()[:5000])  # truncated
    put(broken, folder / "cmu" / "right_leg.iikm")
    wait_for(lambda: "skipped model file" in server.log(), 30, "the skip being logged")
    time.sleep(2.0)  # several more looks at the folder: still one line
    lines = [line for line in server.log().splitlines() if "skipped model file" in line]
    assert len(lines) == 1, lines
    assert str(folder / "cmu" / "right_leg.iikm") in lines[0] and f"{LEG} goes on serving" in lines[0]
    assert dofs_of(server.url) == served
    assert model_files.served_sha(server.url, LEG) == sha256_of(variants[0])
    # The file fixed: served at once.
    put(variants[1], folder / "cmu" / "right_leg.iikm")
    wait_for(lambda: model_files.served_sha(server.url, LEG) == sha256_of(variants[1]), 30, "the fixed file")


# --- SIGHUP ---------------------------------------------------------------------------------

def test_sighup_reloads_models_and_keys_and_keeps_every_stream(launch, folder, variants, tmp_path):
    keys = tmp_path / "api-keys"
    keys.write_text(key_hash("old-key") + "\n")
    server = launch(folder, env={**NO_WATCH, "IIK_API_KEYS_FILE": str(keys)})
    old, new = {"Authorization": "Bearer old-key"}, {"Authorization": "Bearer new-key"}
    url = server.ws_url
    with connect(url, additional_headers=old) as stream:
        stream.send(json.dumps({"id": 1, "op": "solve", "model": LEG, "target": TARGET}))
        assert json.loads(stream.recv(timeout=30))["result"]["dofs"] == solver_of(variants[0]).solve(TARGET).dofs.tolist()
        put(variants[1], folder / "cmu" / "right_leg.iikm")
        keys.write_text(key_hash("new-key") + "\n")
        server.process.send_signal(signal.SIGHUP)
        wait_for(lambda: reload_lines(server, "SIGHUP"), 30, "the SIGHUP reload")
        # The stream opened before is still there, answering with the new model.
        stream.send(json.dumps({"id": 2, "op": "solve", "model": LEG, "target": TARGET}))
        assert json.loads(stream.recv(timeout=30))["result"]["dofs"] == solver_of(variants[1]).solve(TARGET).dofs.tolist()
    assert server.process.poll() is None
    assert httpx.get(server.url + "/v1/models", headers=new).status_code == 200
    assert httpx.get(server.url + "/v1/models", headers=old).status_code == 401
    assert "API keys reloaded: 1 API key(s)" in server.log()
    # A key file that cannot be used: one error line, the keys before still checked.
    keys.write_text("not a hash\n")
    server.process.send_signal(signal.SIGHUP)
    wait_for(lambda: "API keys not reloaded" in server.log(), 30, "the refused key file")
    assert httpx.get(server.url + "/v1/models", headers=new).status_code == 200
    assert "not a hash" not in server.log()  # a line of a key file is never logged: it may be a key
    assert server.process.poll() is None


def test_sighup_reloads_every_worker_in_place(launch, folder, variants, child_pids):
    server = launch(folder, "--workers", "2", env=NO_WATCH)
    wait_for(lambda: server.log().count("model(s) ready from") >= 2, 180, "both workers loading")
    workers = sorted(child_pids(server.process.pid))
    put(variants[1], folder / "cmu" / "right_leg.iikm")
    server.process.send_signal(signal.SIGHUP)
    wait_for(lambda: len(reload_lines(server, "SIGHUP")) >= 2, 30, "both workers reloading")
    assert "SIGHUP: asking 2 worker(s) to reload" in server.log()
    for _ in range(16):  # new connections, spread over the workers: every one has the new model
        assert model_files.served_sha(server.url, LEG) == sha256_of(variants[1])
    assert sorted(child_pids(server.process.pid)) == workers  # reloaded in place, not restarted


# --- the admin route and iik reload -----------------------------------------------------------

def test_iik_reload_asks_every_worker_and_needs_the_key(launch, folder, variants, tmp_path, run_iik):
    keys = tmp_path / "api-keys"
    keys.write_text(key_hash("admin-key") + "\n")
    server = launch(folder, "--workers", "2", env={**NO_WATCH, "IIK_API_KEYS_FILE": str(keys)})
    wait_for(lambda: server.log().count("model(s) ready from") >= 2, 180, "both workers loading")
    assert httpx.post(server.url + "/v1/admin/reload").status_code == 401
    put(variants[1], folder / "cmu" / "right_leg.iikm")
    done = run_iik("reload", "--url", server.url, env={"IIK_API_KEY": "admin-key"})
    assert done.returncode == 0, done.stderr
    assert "1 replaced (cmu/right_leg)" in done.stdout and "every worker told" in done.stdout, done.stdout
    wait_for(lambda: len(reload_lines(server, "SIGHUP")) >= 2, 30, "the other worker reloading")
    headers = {"Authorization": "Bearer admin-key"}
    for _ in range(16):
        assert model_files.served_sha(server.url, LEG, headers) == sha256_of(variants[1])
    # A bad file: iik reload says which and exits 1; the old model serves on.
    (folder / "cmu" / "left_arm.iikm").write_bytes(b"garbage")
    bad = run_iik("reload", "--url", server.url, env={"IIK_API_KEY": "admin-key"})
    assert bad.returncode == 1 and "left_arm.iikm" in bad.stderr and "bad magic" in bad.stderr, bad.stderr
    assert httpx.post(f"{server.url}/v1/models/{ARM}/solve", json={"target": [0.0, -7.0, 0.5]},
                      headers=headers).status_code == 200
    wrong = run_iik("reload", "--url", server.url, env={"IIK_API_KEY": "wrong"})
    assert wrong.returncode != 0 and "unauthorized" in wrong.stderr and "Traceback" not in wrong.stderr


def test_with_keys_off_the_route_answers_only_this_machine(launch, folder):
    server = launch(folder, env={**NO_WATCH, "IIK_FORWARDED_ALLOW_IPS": "127.0.0.1"})
    remote = httpx.post(server.url + "/v1/admin/reload", headers={"X-Forwarded-For": "203.0.113.9"})
    assert remote.status_code == 403 and remote.json()["error"]["code"] == "forbidden"
    here = httpx.post(server.url + "/v1/admin/reload")
    assert here.status_code == 200 and here.json()["models"]["served"] == [ARM, LEG]
    assert here.json()["keys"] == "off" and here.json()["workers"] == "this one"
    unreachable = subprocess.run([*wire.service_helpers().iik_command(), "reload", "--url", "http://127.0.0.1:9"],
                                 capture_output=True, text=True, timeout=60)
    assert unreachable.returncode != 0 and "cannot reach http://127.0.0.1:9" in unreachable.stderr
    assert "Traceback" not in unreachable.stderr


# --- work in flight, tracks ----------------------------------------------------------------------

def test_a_request_in_flight_finishes_on_the_model_it_started_with(launch, folder, variants):
    server = launch(folder, env=NO_WATCH)
    rng = np.random.default_rng(5)
    targets = (np.array(TARGET) + rng.uniform(-3, 3, size=(4000, 3))).tolist()
    body = {"targets": targets, "refine": True, "max_iterations": 200}
    result, times = {}, {}

    def batch() -> None:
        times["sent"] = time.monotonic()
        result["answer"] = httpx.post(f"{server.url}/v1/models/{LEG}/solve/batch", json=body, timeout=120)
        times["answered"] = time.monotonic()

    worker = threading.Thread(target=batch)
    worker.start()
    time.sleep(0.3)
    put(variants[1], folder / "cmu" / "right_leg.iikm")
    reloaded = httpx.post(server.url + "/v1/admin/reload", timeout=60)
    times["reloaded"] = time.monotonic()
    worker.join(120)
    assert reloaded.json()["models"]["replaced"] == [LEG]
    assert times["sent"] < times["reloaded"] < times["answered"], times  # the swap came while it was computed
    answer = result["answer"]
    assert answer.status_code == 200, answer.text
    got = np.array([s["dofs"] for s in answer.json()["solutions"]])
    old = solver_of(variants[0]).solve_batch(targets, refine=True, max_iterations=200).dofs
    new = solver_of(variants[1]).solve_batch(targets[:50], refine=True, max_iterations=200).dofs
    np.testing.assert_allclose(got, old, atol=1e-9)
    assert not np.allclose(got[:50], new, atol=1e-6)
    assert dofs_of(server.url) == solver_of(variants[1]).solve(TARGET).dofs.tolist()  # what comes after: the new one


def test_a_tracked_stream_on_a_replaced_model_starts_afresh_and_says_so(launch, folder, variants):
    server = launch(folder, env=NO_WATCH)
    path = [[-3.0, -14.0, 1.0 + 0.05 * i] for i in range(6)]
    with connect(server.ws_url) as stream:
        def frame(i: int) -> dict:
            stream.send(json.dumps({"id": i, "op": "solve", "model": LEG, "target": path[i], "track": "foot"}))
            answer = json.loads(stream.recv(timeout=30))
            assert "result" in answer, answer
            return answer["result"]

        assert frame(0)["tracked"] is False and frame(1)["tracked"] is True
        put(variants[1], folder / "cmu" / "right_leg.iikm")
        assert httpx.post(server.url + "/v1/admin/reload").json()["models"]["replaced"] == [LEG]
        fresh = frame(2)
        assert fresh["tracked"] is False
        assert any("replaced" in w and "started afresh" in w for w in fresh.get("warnings", [])), fresh.get("warnings")
        stateless = solve(server.url, target=path[2], refine=True).json()
        assert fresh["dofs"] == stateless["dofs"]  # the new model's answer, from nothing of the old one
        after = frame(3)
        assert after["tracked"] is True and not any("replaced" in w for w in after.get("warnings", []))


def test_nothing_fails_while_a_model_is_replaced_again_and_again(launch, folder, variants):
    """Four rigs streaming tracked frames and one HTTP client, while the leg is swapped six times."""
    server = launch(folder)
    stop, failures, counts = threading.Event(), [], {"ws": 0, "http": 0}

    def rig(n: int) -> None:
        try:
            with connect(server.ws_url) as stream:
                i = 0
                while not stop.is_set():
                    target = [-3.0 + 0.3 * np.sin(i / 9 + n), -14.0, 1.0 + 0.3 * np.cos(i / 9)]
                    stream.send(json.dumps([{"id": i, "op": "solve", "model": LEG, "target": target, "track": "leg"},
                                            {"id": -i, "op": "solve", "model": ARM, "target": [0.0, -7.0, 0.5]}]))
                    for answer in json.loads(stream.recv(timeout=30)):
                        if "result" not in answer:
                            failures.append(answer)
                    counts["ws"] += 1
                    i += 1
                    time.sleep(1 / 90)
        except Exception as err:  # noqa: BLE001 - a dropped stream is the failure this test looks for
            failures.append(repr(err))

    def http_client() -> None:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            while not stop.is_set():
                answer = client.post(f"/v1/models/{LEG}/solve", json={"target": TARGET, "refine": True})
                if answer.status_code != 200:
                    failures.append(answer.text)
                counts["http"] += 1

    threads = [threading.Thread(target=rig, args=(n,)) for n in range(4)] + [threading.Thread(target=http_client)]
    for thread in threads:
        thread.start()
    for swap in range(6):
        time.sleep(0.6)
        put(variants[(swap + 1) % 2], folder / "cmu" / "right_leg.iikm")
        wait_for(lambda s=swap: model_files.served_sha(server.url, LEG) == sha256_of(variants[(s + 1) % 2]), 30,
                 f"swap {swap + 1}")
    stop.set()
    for thread in threads:
        thread.join(60)
    assert failures == []
    assert counts["ws"] > 100 and counts["http"] > 20, counts
    assert len([line for line in server.log().splitlines() if f"model {LEG} replaced" in line]) == 6
