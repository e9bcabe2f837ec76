"""Start-up faults: each gives one log line naming the file or folder, and the other models serve.

A FIFO named ``*.iikm`` (it would block a plain read forever), a 30 GB file (sparse: it takes
no disk), a model whose weights are NaN under a valid checksum, an unreadable sub-folder and
an unreadable models directory. ``/readyz`` says whether any model is served.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest

from iik_core.model_file import load_model, save_model

SHIPPED = Path(__file__).resolve().parents[2] / "models"
LEG = "cmu/right_leg"
GOOD = ("cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg")  # what test_models_dir serves
# Without these capabilities root obeys file permissions like any user (tests run as root in CI).
NO_PERMISSION_OVERRIDE = ["setpriv", "--bounding-set=-dac_override,-dac_read_search",
                          "--inh-caps=-dac_override,-dac_read_search"]


def served(server) -> set[str]:
    return {m["id"] for m in httpx.get(f"{server.url}/v1/models", timeout=30).json()["models"]}


def warnings_about(server, name: str) -> list[str]:
    return [line for line in server.log().splitlines() if name in line and "WARNING" in line]


def test_readyz_with_models(http):
    response = http.get("/readyz")
    assert response.status_code == 200 and response.json() == {"status": "ready"}


def test_a_fifo_is_skipped_not_read(test_models_dir, launch):
    fifo = test_models_dir / "cmu" / "left_leg.iikm"
    os.mkfifo(fifo)
    started = launch(test_models_dir)
    assert served(started) == set(GOOD)
    lines = warnings_about(started, str(fifo))
    assert len(lines) == 1 and "not a regular file" in lines[0]


def test_a_huge_file_is_skipped_before_it_is_read(test_models_dir, launch):
    huge = test_models_dir / "cmu" / "left_leg.iikm"
    with huge.open("wb") as f:
        f.truncate(30 * 2**30)
    started = launch(test_models_dir)
    assert served(started) == set(GOOD)
    lines = warnings_about(started, str(huge))
    assert len(lines) == 1 and "32,212,254,720 bytes" in lines[0] and "limit" in lines[0]
    assert "MemoryError" not in started.log() and "Traceback" not in started.log()


def test_the_size_cap_is_a_setting(test_models_dir, launch):
    sizes = {model_id: (test_models_dir / f"{model_id}.iikm").stat().st_size for model_id in GOOD}
    cap = sorted(sizes.values())[1]  # the smallest two fit
    started = launch(test_models_dir, env={"IIK_MAX_MODEL_BYTES": str(cap)})
    assert served(started) == {m for m, size in sizes.items() if size <= cap}
    biggest = max(sizes, key=sizes.get)
    lines = warnings_about(started, f"{biggest}.iikm")
    assert len(lines) == 1 and f"{cap:,}-byte limit" in lines[0]


def test_a_model_with_nan_weights_is_refused(test_models_dir, launch):
    model = load_model(SHIPPED / "cmu" / "left_leg.iikm")
    model.posture_map.weights[3, 2] = np.nan
    bad = save_model(model, test_models_dir / "cmu" / "left_leg.iikm")  # a valid checksum over NaN
    started = launch(test_models_dir)
    assert served(started) == set(GOOD)
    lines = warnings_about(started, str(bad))
    assert len(lines) == 1 and "NaN" in lines[0]


def _launch_without_override(launch, models_dir):
    """``iik serve``, as root without the capabilities that let it ignore permissions."""
    prefix = ()
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.fail("setpriv (util-linux) is needed to run the server as root without CAP_DAC_OVERRIDE")
        prefix = NO_PERMISSION_OVERRIDE
    return launch(models_dir, prefix=prefix)


def test_an_unreadable_sub_folder_is_warned_about(test_models_dir, launch):
    hidden = test_models_dir / "deepmimic"
    hidden.chmod(0)
    try:
        started = _launch_without_override(launch, test_models_dir)
        assert served(started) == set(GOOD) - {"deepmimic/right_leg"}
        lines = warnings_about(started, str(hidden))
        assert len(lines) == 1 and "cannot read the folder" in lines[0]
    finally:
        hidden.chmod(0o755)


def test_an_unreadable_models_directory_is_not_ready(test_models_dir, launch):
    test_models_dir.chmod(0)
    try:
        started = _launch_without_override(launch, test_models_dir)
        assert httpx.get(f"{started.url}/healthz", timeout=10).status_code == 200  # alive
        ready = httpx.get(f"{started.url}/readyz", timeout=10)
        assert ready.status_code == 503 and ready.json()["error"]["code"] == "not_ready"
        assert len(warnings_about(started, f"cannot read the folder {test_models_dir}")) == 1
    finally:
        test_models_dir.chmod(0o755)


def test_an_empty_models_directory_is_not_ready(tmp_path, launch):
    empty = tmp_path / "empty"
    empty.mkdir()
    started = launch(empty)
    assert httpx.get(f"{started.url}/readyz", timeout=10).status_code == 503
