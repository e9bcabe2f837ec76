"""Crafted model files are skipped, each with one line naming it, and the others serve.

Each file below once either stopped the whole server at start (exit 1, a traceback, nothing
served: a header nested 100,000 deep, ``arrays`` as a list or a string, ``fk_quaternions`` with
5 rows or 1 joint) or loaded with a workspace cell no grid has (NaN, negative, 1e-300). They are
made here from a shipped model by rewriting its header or one array, with a right checksum, so
that only the field differs; one real server is started over them, over loopback.
"""
from __future__ import annotations

import hashlib
import json
import struct

import httpx
import numpy as np
import pytest

import wire

PREFIX = struct.Struct("<8sIQ")
GOOD = "cmu/right_leg"


def split(raw: bytes) -> tuple[bytes, int, dict, bytes]:
    magic, version, length = PREFIX.unpack_from(raw)
    start = PREFIX.size
    return magic, version, json.loads(raw[start:start + length]), raw[start + length:-32]


def build(magic: bytes, version: int, header: bytes, data: bytes) -> bytes:
    body = PREFIX.pack(magic, version, len(header)) + header + data
    return body + hashlib.sha256(body).digest()


def with_header(raw: bytes, change) -> bytes:
    magic, version, header, data = split(raw)
    text = change(header)
    return build(magic, version, text if isinstance(text, bytes) else json.dumps(text).encode(), data)


def with_array(raw: bytes, name: str, array: np.ndarray) -> bytes:
    """The file with array ``name`` replaced (appended at the end of the data)."""
    magic, version, header, data = split(raw)
    blob = np.ascontiguousarray(array).tobytes()
    header["arrays"][name] = {"dtype": array.dtype.str, "shape": list(array.shape), "offset": len(data),
                              "nbytes": len(blob)}
    return build(magic, version, json.dumps(header).encode(), data + blob)


def nested(header: dict) -> bytes:
    text = json.dumps(header)
    return text.replace('"audit": ', '"audit": ' + "[" * 100_000 + "]" * 100_000 + ', "x": ', 1).encode()


def metadata(field, value):
    def change(header):
        header["metadata"][field] = value
        return header
    return change


def replaced(field, value):
    def change(header):
        header[field] = value
        return header
    return change


def quaternions(raw: bytes, rows: int | None, joints: int | None) -> bytes:
    _, _, header, data = split(raw)
    entry = header["arrays"]["fk_quaternions"]
    table = np.frombuffer(data[entry["offset"]:entry["offset"] + entry["nbytes"]], dtype=entry["dtype"])
    table = table.reshape(entry["shape"])
    return with_array(raw, "fk_quaternions", np.ascontiguousarray(table[:rows, :joints]))


CRAFTED = {
    "nested": lambda raw: with_header(raw, nested),
    "arrays_list": lambda raw: with_header(raw, replaced("arrays", [])),
    "arrays_string": lambda raw: with_header(raw, replaced("arrays", "offsets")),
    "quaternions_5_rows": lambda raw: quaternions(raw, 5, None),
    "quaternions_1_joint": lambda raw: quaternions(raw, None, 1),
    "cell_nan": lambda raw: with_header(raw, metadata("workspace_cell", float("nan"))),
    "cell_negative": lambda raw: with_header(raw, metadata("workspace_cell", -0.4)),
    "cell_tiny": lambda raw: with_header(raw, metadata("workspace_cell", 1e-300)),
    "clips_not_a_list": lambda raw: with_header(raw, metadata("clips", 7)),
}


@pytest.fixture(scope="module")
def crafted(tmp_path_factory):
    helpers = wire.service_helpers()
    root = tmp_path_factory.mktemp("crafted")
    models = helpers.make_models_dir(root)
    good = (models / f"{GOOD}.iikm").read_bytes()
    # Each crafted file under its own skeleton, so that its path names the model it claims to be.
    for name, make in CRAFTED.items():
        (models / name).mkdir()
        (models / name / "right_leg.iikm").write_bytes(make(with_header(good, metadata("skeleton", name))))
    server = helpers.start_server(models, root / "server.log")
    try:
        yield server
    finally:
        helpers.stop_server(server)


def test_the_server_serves_the_good_models(crafted):
    listed = {m["id"] for m in httpx.get(f"{crafted.url}/v1/models", timeout=30).json()["models"]}
    assert GOOD in listed and not listed & {f"{name}/right_leg" for name in CRAFTED}
    answer = httpx.post(f"{crafted.url}/v1/models/{GOOD}/solve", json={"target": [1.5, -14.0, 2.0]}, timeout=30)
    assert answer.status_code == 200


@pytest.mark.parametrize("name", sorted(CRAFTED))
def test_each_crafted_file_is_skipped_with_one_line(crafted, name):
    log = crafted.log()
    lines = [line for line in log.splitlines() if f"/{name}/right_leg.iikm" in line]
    assert len(lines) == 1 and "skipped model file" in lines[0], lines
    assert "holds model" not in lines[0]  # refused for what it holds, not for its name
    assert "Traceback" not in log
