"""``fields`` on WebSocket requests: answers holding only the Solution fields asked, against the
server under test over raw WebSocket frames.

A rig that needs only the dofs of each limb asks for ``["dofs"]`` and gets them, float for
float the dofs of the full answer, in at most 300 bytes a limb; a track asked with fields moves
on exactly as one asked without; candidates, refine and array messages take fields too; a bad
``fields`` is an error answer naming it, the connection kept.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from websockets.sync.client import connect

from iik_core.bvh import read_bvh

LEGS = ("cmu/right_leg", "deepmimic/right_leg")
ARM = "cmu/left_arm"
MAX_BYTES_A_LIMB = 300


@pytest.fixture(scope="module")
def hop(solvers, mocap_file) -> dict[str, np.ndarray]:
    """Per CMU model, its end effector over 131_03 (the hop), 40 frames at 30 Hz."""
    motion = read_bvh(mocap_file("cmu", "131_03.bvh"))
    out = {}
    for model_id in ("cmu/right_leg", ARM):
        limb = solvers[model_id].limb
        out[model_id] = limb.forward(limb.continuous_dofs(motion))[200:360:4, -1]
    return out


def open_ws(server):
    return connect(server.ws_url, max_size=None, compression=None, open_timeout=30)


def exchange(ws, message) -> tuple[dict | list, int]:
    ws.send(json.dumps(message))
    text = ws.recv(timeout=60)
    return json.loads(text), len(text.encode())


def frame(request_id, model, target, **more) -> dict:
    return {"id": request_id, "op": "solve", "model": model, "target": [float(v) for v in target], **more}


def test_tracked_dofs_only_are_the_full_answers_dofs_in_300_bytes(server, hop):
    path = hop["cmu/right_leg"]
    with open_ws(server) as full, open_ws(server) as compact:
        for i, target in enumerate(path):
            whole, _ = exchange(full, frame(i, "cmu/right_leg", target, track="foot"))
            small, size = exchange(compact, frame(i, "cmu/right_leg", target, track="foot", fields=["dofs"]))
            assert small == {"id": i, "result": {"dofs": whole["result"]["dofs"]}}
            assert size <= MAX_BYTES_A_LIMB, size
        assert whole["result"]["tracked"]


def test_four_limbs_a_message_with_dofs_only(server, hop, solvers):
    leg, arm = hop["cmu/right_leg"], hop[ARM]
    with open_ws(server) as full, open_ws(server) as compact:
        for i in range(len(leg)):
            limbs = [("cmu/right_leg", leg[i], "right_foot"), ("cmu/left_arm", arm[i], "left_hand"),
                     ("cmu/right_leg", leg[-1 - i], "left_foot"), ("cmu/left_arm", arm[-1 - i], "right_hand")]
            message = [frame(4 * i + k, m, t, track=name) for k, (m, t, name) in enumerate(limbs)]
            whole, _ = exchange(full, message)
            small, size = exchange(compact, [{**request, "fields": ["dofs"]} for request in message])
            assert [a["result"] for a in small] == [{"dofs": a["result"]["dofs"]} for a in whole]
            assert size <= 4 * MAX_BYTES_A_LIMB, size


def test_fields_are_kept_in_the_order_asked_each_once(server, hop):
    target = hop["cmu/right_leg"][5]
    asked = ["reachable", "dofs", "error", "dofs"]
    with open_ws(server) as ws:
        whole, _ = exchange(ws, frame(1, "cmu/right_leg", target, refine=True))
        small, _ = exchange(ws, frame(2, "cmu/right_leg", target, refine=True, fields=asked))
    result = small["result"]
    assert list(result) == ["reachable", "dofs", "error"]
    assert result == {name: whole["result"][name] for name in ("reachable", "dofs", "error")}


def test_a_track_asked_with_fields_moves_on_as_one_asked_without(server, hop):
    """Half the frames compact, half full, on one track: the same postures as a full track."""
    path = hop[ARM]
    with open_ws(server) as full, open_ws(server) as mixed:
        for i, target in enumerate(path):
            whole, _ = exchange(full, frame(i, ARM, target, track="hand"))
            fields = {"fields": ["dofs", "tracked"]} if i % 2 else {}
            answer, _ = exchange(mixed, frame(i, ARM, target, track="hand", **fields))
            expected = {"dofs": whole["result"]["dofs"], "tracked": whole["result"]["tracked"]} if i % 2 \
                else whole["result"]
            assert answer["result"] == expected


@pytest.mark.parametrize("model_id", LEGS)
def test_candidates_and_refine_take_fields(server, solvers, model_id):
    solver = solvers[model_id]
    target = solver.model.fk_table.end_effectors[3].tolist()
    dofs = solver.model.neuron_dofs[10].tolist()
    with open_ws(server) as ws:
        whole, _ = exchange(ws, {"id": 1, "op": "candidates", "model": model_id, "target": target, "max_candidates": 4})
        small, _ = exchange(ws, {"id": 2, "op": "candidates", "model": model_id, "target": target, "max_candidates": 4,
                                 "fields": ["dofs", "neuron"]})
        assert small["result"] == {"candidates": [{"dofs": c["dofs"], "neuron": c["neuron"]}
                                                  for c in whole["result"]["candidates"]]}
        whole, _ = exchange(ws, {"id": 3, "op": "refine", "model": model_id, "target": target, "dofs": dofs})
        small, _ = exchange(ws, {"id": 4, "op": "refine", "model": model_id, "target": target, "dofs": dofs,
                                 "fields": ["positions"]})
        assert small["result"] == {"positions": whole["result"]["positions"]}


def test_warnings_come_with_the_fields_asked(server):
    with open_ws(server) as ws:
        answer, _ = exchange(ws, frame(1, "cmu/right_leg", [60.0, 80.0, 10.0], fields=["dofs"]))
    assert set(answer["result"]) == {"dofs", "warnings"}
    assert "far outside the limb's reach" in answer["result"]["warnings"][0]


@pytest.mark.parametrize("fields, where", [
    (["dofs", "speed"], "fields[1]"), ([], "fields"), ("dofs", "fields"), ([["dofs"]], "fields[0]"), (None, "fields"),
])
def test_bad_fields_are_an_error_answer_naming_them(server, fields, where):
    with open_ws(server) as ws:
        answer, _ = exchange(ws, frame(9, "cmu/right_leg", [1.5, -14.0, 2.0], track="foot", fields=fields))
        assert answer["id"] == 9 and answer["error"]["code"] == "invalid_request"
        assert answer["error"]["fields"][0]["field"] == where, answer
        # The connection stays, and the track was not started by the refused frame.
        answer, _ = exchange(ws, frame(10, "cmu/right_leg", [1.5, -14.0, 2.0], track="foot"))
        assert "result" in answer and answer["result"]["tracked"] is False  # a track's first frame is stateless


def test_an_array_item_with_bad_fields_keeps_the_others(server):
    with open_ws(server) as ws:
        answers, _ = exchange(ws, [frame(1, "cmu/right_leg", [1.5, -14.0, 2.0], fields=["dofs"]),
                                   frame(2, "cmu/right_leg", [1.5, -14.0, 2.0], fields=["pose"]),
                                   frame(3, "cmu/right_leg", [1.5, -14.0, 2.0])])
    assert list(answers[0]["result"]) == ["dofs"]
    assert answers[1]["error"]["fields"][0]["field"] == "fields[0]"
    assert "joints" in answers[2]["result"]
