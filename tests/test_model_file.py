"""Model files: round trip, checksum, truncation, magic and version, atomic writes."""
from __future__ import annotations

import hashlib
import json
import os
import struct

import numpy as np
import pytest

from iik_core import model_file
from iik_core.model_file import (
    EXTENSION,
    MAGIC,
    ModelFileError,
    decode_model,
    encode_model,
    load_model,
    model_path,
    read_metadata,
    save_model,
)
from iik_core.solver import Solver

PREFIX = struct.Struct("<8sIQ")  # magic, version, header length (the documented layout)


@pytest.fixture(scope="module")
def encoded(cmu_model) -> bytes:
    return encode_model(cmu_model)


@pytest.fixture
def saved(tmp_path, cmu_model):
    return save_model(cmu_model, model_path(tmp_path, "cmu", "right_leg"))


def arrays_of(model) -> dict:
    return {
        "offsets": model.limb.offsets,
        "end_offset": model.limb.end_offset,
        "weights": model.posture_map.weights,
        "graph_indptr": model.posture_map.graph_indptr,
        "graph_indices": model.posture_map.graph_indices,
        "lo": model.ranges.lo,
        "hi": model.ranges.hi,
        "fk_positions": model.fk_table.positions,
        "fk_quaternions": model.fk_table.quaternions,
        "workspace_origin": model.workspace.origin,
        "workspace_occupied": model.workspace.occupied,
    }


def test_model_path_layout(tmp_path):
    assert model_path(tmp_path, "cmu", "right_leg") == tmp_path / "cmu" / f"right_leg{EXTENSION}"


def test_round_trip_keeps_everything(saved, cmu_model, heldout):
    assert saved.is_file()
    loaded = load_model(saved)
    for name, array in arrays_of(cmu_model).items():
        got = arrays_of(loaded)[name]
        assert got.dtype == array.dtype, name
        np.testing.assert_array_equal(got, array, err_msg=name)
    assert loaded.skeleton == "cmu" and loaded.limb_name == "right_leg" and loaded.model_id == "cmu/right_leg"
    assert loaded.limb.joint_names == cmu_model.limb.joint_names
    assert loaded.limb.channels == cmu_model.limb.channels
    assert loaded.limb.end_effector == cmu_model.limb.end_effector
    assert loaded.posture_map.params == cmu_model.posture_map.params
    assert loaded.ranges.source == cmu_model.ranges.source
    assert loaded.workspace.cell == cmu_model.workspace.cell
    assert loaded.clips == cmu_model.clips
    assert loaded.audit == cmu_model.audit
    assert encode_model(loaded) == encode_model(cmu_model)
    # A loaded model answers exactly like the one in memory.
    a, b = Solver(loaded), Solver(cmu_model)
    for target in heldout.targets[::20]:
        assert a.solve(target).neuron == b.solve(target).neuron
        np.testing.assert_array_equal(a.solve(target, refine=True).dofs, b.solve(target, refine=True).dofs)


def test_file_is_self_describing_without_pickle(saved, encoded, cmu_model):
    raw = saved.read_bytes()
    assert raw == encoded
    magic, version, length = PREFIX.unpack_from(raw)
    assert magic == MAGIC and version == model_file.FORMAT_VERSION
    header = json.loads(raw[PREFIX.size : PREFIX.size + length])
    meta = header["metadata"]
    assert meta["skeleton"] == "cmu" and meta["limb"] == "right_leg"
    assert meta["joints"] == ["RightHip", "RightKnee", "RightAnkle"]
    assert meta["limb_length"] == pytest.approx(cmu_model.limb.limb_length)
    assert meta["audit"]["neurons"] == cmu_model.posture_map.n_neurons
    assert [c["name"] for c in meta["clips"]] == ["131_01.bvh", "131_02.bvh"]
    assert raw[-32:] == hashlib.sha256(raw[:-32]).digest()
    assert b"pickle" not in raw[:PREFIX.size + length] and b"\x80\x04\x95" not in raw  # no pickle protocol frames
    assert read_metadata(saved) == meta


def test_saving_twice_gives_identical_files(tmp_path, cmu_model, saved):
    other = save_model(cmu_model, tmp_path / "again" / "x.iikm")
    assert other.read_bytes() == saved.read_bytes()


def flip(path, position):
    raw = bytearray(path.read_bytes())
    raw[position] ^= 0x01
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("where", ["header", "arrays", "end"])
def test_a_corrupted_byte_is_caught_by_the_checksum(saved, where):
    size = saved.stat().st_size
    position = {"header": PREFIX.size + 5, "arrays": size // 2, "end": size - 40}[where]
    flip(saved, position)
    with pytest.raises(ModelFileError) as err:
        load_model(saved)
    assert str(saved) in str(err.value) and "checksum" in str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("keep", ["half", "all-but-one", "30-bytes", "empty"])
def test_a_truncated_file_is_refused(saved, keep):
    raw = saved.read_bytes()
    cut = {"half": len(raw) // 2, "all-but-one": len(raw) - 1, "30-bytes": 30, "empty": 0}[keep]
    saved.write_bytes(raw[:cut])
    with pytest.raises(ModelFileError) as err:
        load_model(saved)
    assert str(saved) in str(err.value)
    assert "\n" not in str(err.value)


def test_wrong_magic_is_refused(saved, tmp_path):
    raw = saved.read_bytes()
    saved.write_bytes(b"\x89IIKX\r\n\x1a" + raw[8:])
    with pytest.raises(ModelFileError) as err:
        load_model(saved)
    assert str(saved) in str(err.value) and "magic" in str(err.value)
    text = tmp_path / "notes.iikm"
    text.write_text("just some text that is long enough to have a header and a checksum " * 3)
    with pytest.raises(ModelFileError, match="notes.iikm"):
        load_model(text)


def test_unsupported_version_is_refused(saved):
    raw = bytearray(saved.read_bytes())
    raw[8:12] = struct.pack("<I", model_file.FORMAT_VERSION + 1)
    body = bytes(raw[:-32])
    saved.write_bytes(body + hashlib.sha256(body).digest())
    with pytest.raises(ModelFileError) as err:
        load_model(saved)
    assert str(saved) in str(err.value) and "version" in str(err.value)


def reheader(raw: bytes, change) -> bytes:
    """The same file with its JSON header changed by ``change`` and a valid checksum."""
    _, version, length = PREFIX.unpack_from(raw)
    header = json.loads(raw[PREFIX.size : PREFIX.size + length])
    change(header)
    new = json.dumps(header, sort_keys=True).encode()
    body = PREFIX.pack(MAGIC, version, len(new)) + new + raw[PREFIX.size + length : -32]
    return body + hashlib.sha256(body).digest()


@pytest.mark.parametrize(
    "change",
    [
        lambda h: h["metadata"].pop("skeleton"),
        lambda h: h["arrays"].pop("weights"),
        lambda h: h["arrays"]["weights"].update(offset=10**9),
        lambda h: h["arrays"]["weights"].update(shape=[3, 3]),
        lambda h: h["metadata"].update(channels=[["Zrotation"]] * 3),
        lambda h: h["metadata"]["parameters"].update(radius=-1),
    ],
    ids=["no-skeleton", "no-weights", "weights-outside", "weights-shape", "channels", "bad-parameter"],
)
def test_consistent_checksum_but_inconsistent_contents(saved, change):
    saved.write_bytes(reheader(saved.read_bytes(), change))
    with pytest.raises(ModelFileError) as err:
        load_model(saved)
    assert str(saved) in str(err.value)


def test_missing_file_is_named(tmp_path):
    path = tmp_path / "cmu" / "nothing.iikm"
    with pytest.raises(ModelFileError, match="nothing.iikm"):
        load_model(path)


def test_decode_model_from_bytes(encoded, cmu_model):
    model = decode_model(encoded)
    np.testing.assert_array_equal(model.posture_map.weights, cmu_model.posture_map.weights)
    with pytest.raises(ModelFileError, match="checksum"):
        decode_model(encoded[:-1] + bytes([encoded[-1] ^ 0xFF]))


def test_read_metadata_errors_name_the_file(saved, tmp_path):
    flip(saved, saved.stat().st_size // 2)
    with pytest.raises(ModelFileError) as err:
        read_metadata(saved)
    assert str(saved) in str(err.value) and "checksum" in str(err.value)
    missing = tmp_path / "gone.iikm"
    with pytest.raises(ModelFileError, match="gone.iikm"):
        read_metadata(missing)


# --- atomic writes ------------------------------------------------------------------------


def test_save_leaves_no_temporary_file(tmp_path, cmu_model):
    path = save_model(cmu_model, tmp_path / "deep" / "er" / "leg.iikm")
    assert sorted(os.listdir(path.parent)) == ["leg.iikm"]
    assert path.stat().st_mode & 0o444 == 0o444  # readable like any model file, not a 0600 temporary


def test_failed_encode_keeps_the_existing_file(saved, cmu_model, monkeypatch):
    before = saved.read_bytes()

    def broken(model):
        raise RuntimeError("encode failed")

    monkeypatch.setattr(model_file, "encode_model", broken)
    with pytest.raises(RuntimeError):
        save_model(cmu_model, saved)
    assert saved.read_bytes() == before
    assert sorted(os.listdir(saved.parent)) == [saved.name]


def test_failed_write_keeps_the_existing_file_and_removes_the_temporary(saved, cmu_model, monkeypatch):
    before = saved.read_bytes()
    seen = []

    def refuse(src, dst):
        seen.append(src)
        assert os.path.exists(src)  # the complete payload sits in a temporary beside the target ...
        assert os.path.getsize(src) == len(before)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(model_file.os, "replace", refuse)
    with pytest.raises(OSError):
        save_model(cmu_model, saved)
    monkeypatch.undo()
    assert seen and os.path.dirname(seen[0]) == str(saved.parent)
    assert saved.read_bytes() == before  # ... and the old file is untouched
    assert sorted(os.listdir(saved.parent)) == [saved.name]


def test_failed_write_midway_leaves_nothing_behind(tmp_path, cmu_model, monkeypatch):
    target = tmp_path / "cmu" / "new.iikm"
    real_fsync = os.fsync

    def failing_fsync(fd):
        raise OSError(5, "I/O error")

    monkeypatch.setattr(model_file.os, "fsync", failing_fsync)
    with pytest.raises(OSError):
        save_model(cmu_model, target)
    monkeypatch.setattr(model_file.os, "fsync", real_fsync)
    assert not target.exists()
    assert os.listdir(target.parent) == []


def rewrite_array(raw: bytes, name: str, change) -> bytes:
    """The same file with array ``name`` changed by ``change`` (same shape and dtype) and a valid checksum."""
    _, version, length = PREFIX.unpack_from(raw)
    header = json.loads(raw[PREFIX.size : PREFIX.size + length])
    entry = header["arrays"][name]
    start = PREFIX.size + length + entry["offset"]
    array = np.frombuffer(raw[start : start + entry["nbytes"]], dtype=np.dtype(entry["dtype"])).reshape(entry["shape"])
    new = np.ascontiguousarray(change(array.copy()), dtype=array.dtype).tobytes()
    body = raw[:start] + new + raw[start + len(new) : -32]
    return body + hashlib.sha256(body).digest()


@pytest.mark.parametrize("name, change, words", [
    ("weights", lambda w: w * 1e300, ["neuron", "out of range"]),  # a checksum proves a file whole, not sane
    ("weights", lambda w: w * 2.0, ["neuron", "rotation"]),  # quaternions of norm 2
    ("reference_dofs", lambda r: r + 1e6, ["reference"]),
    ("limit_kinds", lambda k: k + 7, ["region"]),
    ("limit_start", lambda s: s[::-1], ["region"]),
])
def test_a_whole_file_whose_postures_are_no_rotations_is_refused(saved, name, change, words):
    saved.write_bytes(rewrite_array(saved.read_bytes(), name, change))
    with pytest.raises(ModelFileError) as err:
        load_model(saved)
    message = str(err.value)
    assert str(saved) in message and "\n" not in message
    for word in words:
        assert word in message


def test_a_file_of_the_euler_format_names_the_command_that_rebuilds_it(saved):
    raw = saved.read_bytes()
    _, _, length = PREFIX.unpack_from(raw)
    body = PREFIX.pack(MAGIC, 1, length) + raw[PREFIX.size : -32]
    saved.write_bytes(body + hashlib.sha256(body).digest())
    with pytest.raises(ModelFileError) as err:
        load_model(saved)
    message = str(err.value)
    assert str(saved) in message and "version 1" in message and "models/build.sh" in message and "iik train" in message
    assert "\n" not in message


def test_round_trip_keeps_the_posture_space_and_the_regions(saved, cmu_model):
    loaded = load_model(saved)
    np.testing.assert_array_equal(loaded.space.reference, cmu_model.space.reference)
    for got, want in zip(loaded.limits.arrays, cmu_model.limits.arrays):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(loaded.limits.centers, cmu_model.limits.centers)
    np.testing.assert_array_equal(loaded.neuron_dofs, cmu_model.neuron_dofs)
    np.testing.assert_array_equal(loaded.motion_rates.joint_step, cmu_model.motion_rates.joint_step)
