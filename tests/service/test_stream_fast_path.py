"""The stream's plain frame, ``{"id", "op": "solve", "model", "target": [x, y, z]}`` plus,
when tracked, ``"track"``, and nothing else, is checked by hand (``Session._plain_frame``): it
must answer exactly what the general path answers, and every other message must still take the
general path and get the answer it always got.

Over the running server, each frame of a real motion (the end effector of 131_03's frames,
through ``iik_core``'s forward kinematics) is sent on one connection in the plain form and on
others in forms that answer the same but take the general path (``"refine": true``,
``"reset": false``, ``"hint_weight": 1.0``, the last answer's dofs as ``previous``; untracked,
``"refine": false``, ``"hint_weight": 1.0``, a null track); the answers must be equal, float
for float. The unusual variants' answers are written out below as the server gave them before
the hand-checked path existed.
"""
from __future__ import annotations

import json
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from iik_core.bvh import read_bvh
from service import compute
from service.registry import ModelRegistry
from service.stream_protocol import Session
from service.settings import Settings

SHIPPED = Path(__file__).resolve().parents[2] / "models"
LEG, ARM = "cmu/right_leg", "cmu/left_arm"
MAX_TRACKS = 64
# Forms of a frame that answer as the plain one but are validated by the general path.
GENERAL_FORMS = {
    "refine true": {"refine": True},
    "refine false": {"refine": False},
    "reset false": {"reset": False},
    "hint_weight at its default": {"hint_weight": 1.0},
}
UNTRACKED_FORMS = {
    "refine false": {"refine": False},
    "hint_weight at its default": {"hint_weight": 1.0},
    "a null track": {"track": None},
}
TARGET = [1.6, -14.1, 2.1]


# --- helpers ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def paths(solvers, mocap_file) -> dict[str, np.ndarray]:
    """Per model, 131_03's end-effector path: 60 frames at 30 Hz, then a jump to 40 more."""
    motion = read_bvh(mocap_file("cmu", "131_03.bvh"))
    out = {}
    for model_id in (LEG, ARM):
        limb = solvers[model_id].limb
        ends = limb.forward(limb.continuous_dofs(motion))[:, -1]
        out[model_id] = np.concatenate([ends[200:440:4], ends[700:860:4]])
    return out


def open_ws(server):
    return connect(server.ws_url, max_size=64 * 2**20, compression=None, open_timeout=30)


def exchange(socket, message) -> dict:
    socket.send(message if isinstance(message, str) else json.dumps(message))
    return json.loads(socket.recv(timeout=60))


def plain(model: str, target, track: str = "foot", request_id=7) -> dict:
    return {"id": request_id, "op": "solve", "model": model, "target": [float(v) for v in target], "track": track}


def message(**changes) -> str:
    """The plain frame of TARGET on track "foot" with ``changes`` (``None`` drops a key)."""
    frame = plain(LEG, TARGET)
    for key, value in changes.items():
        if value is None:
            frame.pop(key)
        else:
            frame[key] = value
    return json.dumps(frame)


def error(message_text: str, fields: list | None = None, code: str = "invalid_request", request_id=7) -> dict:
    detail = {"code": code, "message": message_text}
    if fields is not None:
        detail["fields"] = fields
    return {"id": request_id, "error": detail}


def field_error(field: str, problem: str, request_id=7) -> dict:
    return error(f"{field}: {problem}", [{"field": field, "message": problem}], request_id=request_id)


# --- the same answers --------------------------------------------------------------------------

@pytest.mark.parametrize("model_id", [LEG, ARM])
def test_plain_frames_answer_as_the_general_path_frame_by_frame(server, paths, model_id):
    path = paths[model_id]
    with ExitStack() as sockets:
        fast, given = sockets.enter_context(open_ws(server)), sockets.enter_context(open_ws(server))
        others = {name: sockets.enter_context(open_ws(server)) for name in GENERAL_FORMS}
        last = None
        for i, target in enumerate(path):
            frame = plain(model_id, target, request_id=i)
            expected = exchange(fast, frame)
            assert "result" in expected, expected
            assert expected["result"]["tracked"] is (i > 0) and expected["result"]["refined"] is True
            for name, extra in GENERAL_FORMS.items():
                assert exchange(others[name], {**frame, **extra}) == expected, f"frame {i}, {name}"
            # The request's own previous (the last answer's dofs) gives the track's answer.
            with_previous = frame if last is None else {**frame, "previous": last}
            assert exchange(given, with_previous) == expected, f"frame {i}, previous given"
            last = expected["result"]["dofs"]


@pytest.mark.parametrize("model_id", [LEG, ARM])
def test_untracked_plain_frames_answer_as_the_general_path(server, paths, model_id):
    targets = [*paths[model_id][::5], [400.0, 0.0, 0.0]]  # the last far out of reach: a warning
    with ExitStack() as sockets:
        fast = sockets.enter_context(open_ws(server))
        others = {name: sockets.enter_context(open_ws(server)) for name in UNTRACKED_FORMS}
        for i, target in enumerate(targets):
            frame = {"id": i, "op": "solve", "model": model_id, "target": [float(v) for v in target]}
            expected = exchange(fast, frame)
            assert "result" in expected and expected["result"]["tracked"] is False, expected
            assert ("warnings" in expected["result"]) is (i == len(targets) - 1)
            for name, extra in UNTRACKED_FORMS.items():
                assert exchange(others[name], {**frame, **extra}) == expected, f"target {i}, {name}"


def test_integer_targets_and_any_key_order_answer_as_floats(server, paths):
    targets = np.round(paths[LEG][:20])
    with open_ws(server) as ints, open_ws(server) as floats:
        for i, target in enumerate(targets):
            reordered = {"track": "foot", "target": [int(v) for v in target], "model": LEG, "id": i, "op": "solve"}
            got = exchange(ints, reordered)
            assert "result" in got, got
            assert got == exchange(floats, {**plain(LEG, target, request_id=i), "reset": False}), f"frame {i}"


def test_a_string_id_and_an_array_of_frames_answer_as_single_int_id_frames(server, paths):
    path = paths[LEG][:12]
    with open_ws(server) as single, open_ws(server) as named, open_ws(server) as arrays:
        for i in range(0, len(path), 2):
            first, second = (exchange(single, plain(LEG, t, request_id=i + k)) for k, t in enumerate(path[i:i + 2]))
            labelled = exchange(named, plain(LEG, path[i], request_id=f"frame-{i}"))
            assert labelled == {**first, "id": f"frame-{i}"}
            exchange(named, plain(LEG, path[i + 1], request_id=i + 1))
            both = exchange(arrays, [plain(LEG, t, request_id=i + k) for k, t in enumerate(path[i:i + 2])])
            assert both == [first, second], f"frames {i}, {i + 1}"


def test_a_null_track_is_an_untracked_solve(server):
    with open_ws(server) as socket:
        untracked = exchange(socket, message(track=None))
        assert "result" in untracked and untracked["result"]["tracked"] is False
        assert exchange(socket, {**json.loads(message()), "track": None}) == untracked


def test_the_65th_track_is_refused_alike_on_either_path(server, paths):
    path = paths[LEG]
    with open_ws(server) as socket:
        for i in range(MAX_TRACKS):
            assert "result" in exchange(socket, plain(LEG, path[0], f"t{i}", i))
        refused = {"id": 64, "error": {"code": "too_many_tracks", "message": (
            "this connection already has 64 tracks, the most it may keep; reuse a track's name (with "
            "\"reset\": true to start it afresh) or open another connection")}}
        assert exchange(socket, plain(LEG, path[1], "t64", 64)) == refused
        assert exchange(socket, {**plain(LEG, path[1], "t64", 64), "reset": False}) == refused
        assert exchange(socket, {**plain(LEG, path[1], "t64", 64), "reset": True}) == refused
        assert exchange(socket, [plain(LEG, path[1], "t64", 64)]) == [refused]
        assert exchange(socket, plain(ARM, paths[ARM][0], "t0", 64)) == refused  # a new (model, track) pair
        assert exchange(socket, plain(LEG, path[1], "t0", 0))["result"]["tracked"] is True


def test_every_plain_frame_is_counted(server):
    def counts() -> tuple[float, float]:
        text = httpx.get(f"{server.url}/metrics", timeout=30).text
        found = {}
        for line in text.splitlines():
            if line.startswith(("iik_websocket_messages_total ", "iik_websocket_message_seconds_count ",
                                f'iik_websocket_requests_total{{model="{LEG}",op="solve"}} ')):
                name, value = line.rsplit(" ", 1)
                found[name.split("{")[0]] = float(value)
        return (found.get("iik_websocket_messages_total", 0.0), found.get("iik_websocket_message_seconds_count", 0.0),
                found.get("iik_websocket_requests_total", 0.0))

    before = counts()
    with open_ws(server) as socket:
        for i in range(25):
            assert "result" in exchange(socket, plain(LEG, [TARGET[0] + 0.01 * i, TARGET[1], TARGET[2]], "counted", i))
    after = counts()
    assert [b - a for a, b in zip(before, after)] == [25.0, 25.0, 25.0]


# --- the same errors ---------------------------------------------------------------------------

TRACK_NAME = "must be a name of 1 to 64 letters, digits or _ . : -, got "
NAN_ERROR = error("the message holds NaN or Infinity (in target), which are not JSON numbers; send finite numbers",
                  [{"field": "target", "message": "must hold finite numbers (got NaN or Infinity)"}], "invalid_json",
                  None)
UNKNOWN_OP = "op must be one of solve, candidates, refine, got "
NO_MODEL = error("model must be a string SKELETON/LIMB")
VARIANTS = [
    ("an unknown key", message(bogus=1), field_error("bogus", "is not a known field")),
    ("reset not a boolean", message(reset="yes"), field_error("reset", 'must be true or false, got "yes"')),
    ("reset without a track", message(track=None, reset=True),
     field_error("reset", "only applies to a request naming a track")),
    ("an empty track name", message(track=""), field_error("track", TRACK_NAME + '""')),
    ("a track name with a space", message(track="bad name"), field_error("track", TRACK_NAME + '"bad name"')),
    ("a track name too long", message(track="x" * 65), field_error("track", TRACK_NAME + "a string of 65 characters")),
    ("a track that is a number", message(track=5), field_error("track", TRACK_NAME + "5")),
    ("a target of 2", message(target=[1.0, 2.0]), field_error("target", "must hold exactly 3 numbers, got 2")),
    ("a target of 4", message(target=[1.0, 2.0, 3.0, 4.0]), field_error("target", "must hold exactly 3 numbers, got 4")),
    ("a target with a string", message(target=["1", 2.0, 3.0]), field_error("target[0]", 'must be a number, got "1"')),
    ("a target with a boolean", message(target=[True, 0.0, 0.0]), field_error("target[0]", "must be a number, got true")),
    ("a target with a null", message(target=[0.0, 0.0, None]), field_error("target[2]", "must be a number, got null")),
    ("a target out of range", message(target=[1e10, 0.0, 0.0]),
     field_error("target[0]", "must be at most 1e+09, got 10000000000.0")),
    ("a target just out of range", message(target=[0.0, -1.0000001e9, 0.0]),
     field_error("target[1]", "must be at least -1e+09, got -1000000100.0")),
    ("a target that is an object", message(target={"x": 1}), field_error("target", "must be an array, got an object")),
    ("a target that is a string", message(target="1,2,3"), field_error("target", 'must be an array, got "1,2,3"')),
    ("a null target", message(target="null").replace('"null"', "null"),
     field_error("target", "must be an array, got null")),
    ("no target", message(target=None, tgt=TARGET),
     error("target: is required; tgt: is not a known field",
           [{"field": "target", "message": "is required"}, {"field": "tgt", "message": "is not a known field"}])),
    ("a NaN in the target", message().replace(json.dumps(TARGET), "[NaN, 0, 0]"), NAN_ERROR),
    ("an Infinity in the target", message().replace(json.dumps(TARGET), "[0, -Infinity, 0]"), NAN_ERROR),
    ("a number overflowing to infinity", message().replace(json.dumps(TARGET), "[0, 0, 1e400]"),
     error("the message is not valid JSON: number is infinity when parsed as double: line 1 column 69 (char 68)",
           code="invalid_json", request_id=None)),
    ("an id nested too deeply", message(id=json.loads("[" * 300 + "]" * 300)),
     field_error("id", "is nested too deeply to be echoed; use a number or a short string", None)),
    ("an id too long", message(id="i" * 2000),
     field_error("id", "is 2002 bytes of JSON, over the 1024 an id may have; use a number or a short string", None)),
    ("op misspelt", message(op="Solve"), error(UNKNOWN_OP + '"Solve"', code="unknown_op")),
    ("op refine with a track", message(op="refine", dofs=[0.0] * 9),
     field_error("track", "only a solve request can name a track, not refine")),
    ("a null op", message(op="null").replace('"null"', "null"), error(UNKNOWN_OP + "null", code="unknown_op")),
    ("no op", message(op=None, opp="solve"), error(UNKNOWN_OP + "null", code="unknown_op")),
    ("a model that is a number", message(model=5), NO_MODEL),
    ("no model", message(model=None, modle=LEG), NO_MODEL),
    ("a previous of the wrong length", message(previous=[0.0]),
     error("previous: model cmu/right_leg has 9 DOF, got 1 values",
           [{"field": "previous", "message": "must hold 9 numbers, got 1"}])),
    ("refine not a boolean", message(refine="yes"), field_error("refine", 'must be true or false, got "yes"')),
    ("an orientation that is not a unit quaternion", message(orientation=[0.5, 0.0, 0.0, 0.0]),
     field_error("orientation", "must be a unit quaternion (norm 0.5)")),
    ("an array item that is not an object", json.dumps([[1, 2, 3]]),
     [error("a request must be a JSON object with id, op and model", request_id=None)]),
]


# The same variants without the track: the same answers, but for the two about tracks.
UNTRACKED_VARIANTS = [
    (f"untracked, {label}", text.replace(', "track": "foot"', ""), expected) for label, text, expected in VARIANTS
    if ', "track": "foot"' in text and label not in ("reset not a boolean", "op refine with a track")
]


@pytest.fixture(scope="module")
def tracked_socket(server):
    """A connection whose track "foot" has moved on a few frames."""
    with open_ws(server) as socket:
        for i in range(3):
            assert "result" in exchange(socket, plain(LEG, [TARGET[0] + 0.1 * i, TARGET[1], TARGET[2]], request_id=i))
        yield socket


@pytest.mark.parametrize("text, expected", [v[1:] for v in VARIANTS + UNTRACKED_VARIANTS],
                         ids=[v[0] for v in VARIANTS + UNTRACKED_VARIANTS])
def test_unusual_variants_get_their_error_answers(tracked_socket, text, expected):
    assert exchange(tracked_socket, text) == expected


def test_an_unknown_model_gets_its_error_answer(server, http, tracked_socket):
    served = ", ".join(model["id"] for model in http.get("/v1/models").json()["models"])
    assert exchange(tracked_socket, message(model="cmu/nope")) == error(
        f"no model 'cmu/nope' is loaded (available: {served})", code="unknown_model")


def test_an_error_answer_leaves_the_track_where_it_was(server, paths):
    path = paths[LEG][:6]
    with open_ws(server) as interrupted, open_ws(server) as straight:
        for i, target in enumerate(path):
            frame = plain(LEG, target, request_id=i)
            for text, _ in [v[1:] for v in VARIANTS[:8]]:
                exchange(interrupted, text)
            assert exchange(interrupted, frame) == exchange(straight, frame), f"frame {i}"


# --- which path a message takes -----------------------------------------------------------------

@pytest.fixture(scope="module")
def session() -> Session:
    """A stream session over the shipped models, in this process (no server)."""
    return Session(ModelRegistry.load(SHIPPED, announce=False), Settings(models_dir=SHIPPED))


def test_only_the_plain_frames_take_the_hand_checked_path(session):
    frame = json.loads(message())
    untracked = {k: v for k, v in frame.items() if k != "track"}
    for plain_frame in (frame, untracked):
        assert session._plain_frame(plain_frame) is not None
        assert session._plain_frame({**plain_frame, "id": "a-name"}) is not None
        assert session._plain_frame({**plain_frame, "target": [1, -14, 2]}) is not None
        assert session._plain_frame({**plain_frame, "previous": [0.0] * 9}) is None
    assert session._plain_frame(untracked).operation is compute.solve
    for extra in GENERAL_FORMS.values():
        assert session._plain_frame({**frame, **extra}) is None
    for extra in UNTRACKED_FORMS.values():
        assert session._plain_frame({**untracked, **extra}) is None
    for _, text, _ in VARIANTS + UNTRACKED_VARIANTS:  # Python's parser reads NaN, Infinity and 1e400: refused too
        assert session._plain_frame(json.loads(text)) is None, text[:80]
    assert session._plain_frame({**frame, "model": "cmu/nope"}) is None
    assert session._plain_frame({**frame, "id": 7.0}) is None
    assert session._plain_frame({**frame, "id": True}) is None
    assert session._plain_frame({**frame, "id": "i" * 257}) is None
