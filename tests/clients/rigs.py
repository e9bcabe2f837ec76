"""The rig every client plays in the reconnect tests, and what its run must show.

A rig follows two tracks of one model frame by frame: each frame it sends one request per track,
then waits for both answers (as an engine with one frame in flight per limb does). The relay
(faults.py) holds the client's ``HOLD_AT``-th message and the test kills or restarts the
replica there, so the frame held has no answer when its connection goes.

Every client reports the same way: its answers as ``{"id", "track", "tracked"}`` (or
``"error"``) in the order they arrived, its reconnects as ``{"attempts", "code", "resent"}``,
and, with reconnect off, the failure as ``{"code", "message"}``.
"""
from __future__ import annotations

from collections import Counter

MODEL = "cmu/right_leg"
TRACKS = ("left", "right")
FRAMES = 14  # per track
HOLD_AT = 11  # the 11th message: frame 5's first track, when both tracks are well under way
KEY = "rig-key-7Hq2"  # an API key, checked on every upgrade and HTTP request the relay sees
GIVE_UP_AFTER = 300.0  # seconds: longer than any restart on a busy machine (the tests count frames, never seconds)


def plan(url: str, path: list, *, reconnect: bool, give_up_after: float | None = GIVE_UP_AFTER,
         answer_timeout: float | None = None) -> dict:
    """What the engine clients' rig programs read (Godot, C#); ``answer_timeout`` None keeps the client's default."""
    return {"url": url, "model": MODEL, "tracks": list(TRACKS), "frames": FRAMES, "path": path,
            "api_key": KEY, "reconnect": reconnect, "give_up_after": give_up_after, "answer_timeout": answer_timeout}


def targets(path: list) -> list:
    return [path[frame % len(path)] for frame in range(FRAMES)]


def _ids_and_tracks(relay) -> dict:
    """Request id -> track name, from every message the client sent."""
    out = {}
    for connection in relay.websocket_connections():
        for index in range(len(connection.messages)):
            for request in connection.requests_of(index):
                out[request["id"]] = request.get("track")
    return out


def with_ids(relay, answers: list[dict]) -> list[dict]:
    """Answers reported by frame, track and target (the C# client keeps request ids to itself),
    given the id the client sent that frame with, as the relay saw it."""
    ids = {}
    for connection in relay.websocket_connections():
        for index in range(len(connection.messages)):
            for request in connection.requests_of(index):
                key = (request.get("track"), tuple(request["target"]))
                assert ids.setdefault(key, request["id"]) == request["id"], f"{key} sent with two ids"
    # A request the client failed before it reached the wire (the connection went first) has
    # no id there: its error answer is reported with id None. An answer always has one.
    return [{"id": ids[key] if "error" not in a else ids.get(key),
             **{k: v for k, v in a.items() if k not in ("frame", "target")}}
            for a in answers for key in [(a["track"], tuple(a["target"]))]]


def check_keys(relay) -> None:
    """Every request the relay saw (each WebSocket upgrade, reconnects included) carried the key."""
    seen = [r for c in relay.connections for r in c.requests]
    assert seen, "the relay saw no request"
    for request in seen:
        assert request["headers"].get("authorization") == f"Bearer {KEY}", (request["method"], request["path"],
                                                                            request["headers"])


def check_came_back(relay, answers: list[dict], reconnects: list[dict], *, close_code: int | None) -> None:
    """The stream came back: each frame answered exactly once, counted by id; the frames with no
    answer were sent again, first on the new connection, each track's first frame there with
    ``reset: true`` (and no other); its tracks then tracked again; the reconnect reported once,
    with ``close_code`` (1012, "service restart", when the server closed the stream on SIGTERM;
    None when the connection just ended)."""
    sockets = [c for c in relay.websocket_connections() if c.messages]
    assert len(sockets) == 2, f"expected the first connection and one reconnect, got {len(sockets)} with messages"
    first, second = sockets
    assert first.held_from == HOLD_AT - 1, first.held_from

    errors = [a for a in answers if "error" in a]
    assert not errors, errors
    counted = Counter(a["id"] for a in answers)
    sent = _ids_and_tracks(relay)
    assert set(counted) == set(sent) and len(sent) == FRAMES * len(TRACKS), (sorted(counted), sorted(sent))
    assert max(counted.values()) == 1, [i for i, n in counted.items() if n > 1]  # none answered twice

    [event] = reconnects
    assert event["attempts"] >= 1
    assert event["code"] == close_code, event
    resent = list(event["resent"])
    held = [r["id"] for i in range(first.held_from, len(first.messages)) for r in first.requests_of(i)]
    assert set(held) <= set(resent), (held, resent)  # what the relay held was surely unanswered
    opening = [r["id"] for i in range(len(second.messages)) for r in second.requests_of(i)][:len(resent)]
    assert opening == resent, (opening, resent)  # sent again first, in order, with the same ids

    # reset: true on each track's first frame after the reconnect, and nowhere else.
    assert not any(r.get("reset") for i in range(len(first.messages)) for r in first.requests_of(i))
    order = [r for i in range(len(second.messages)) for r in second.requests_of(i)]
    for track in TRACKS:
        frames = [r for r in order if r.get("track") == track]
        assert frames and frames[0].get("reset") is True, (track, frames[:1])
        assert not any(r.get("reset") for r in frames[1:]), track

    # The new connection's tracks start afresh and are tracked again from their second frame.
    tracked = {a["id"]: a["tracked"] for a in answers}
    for track in TRACKS:
        ids = [r["id"] for r in order if r.get("track") == track]
        assert [tracked[i] for i in ids] == [False] + [True] * (len(ids) - 1), (track, [tracked[i] for i in ids])
    check_keys(relay)


def check_failed(relay, answers: list[dict], reconnects: list[dict], failure: dict | None) -> None:
    """With reconnect off, the lost connection is reported as ``connection_lost``; nothing reconnects."""
    assert failure is not None and failure["code"] == "connection_lost", failure
    assert failure["message"], failure
    assert not reconnects, reconnects
    assert len(relay.connections) == 1, "a stream with reconnect off must not connect again"
    [connection] = relay.connections
    answered = Counter(a["id"] for a in answers if "error" not in a)
    assert max(answered.values(), default=1) == 1
    held = {r["id"] for i in range(connection.held_from, len(connection.messages)) for r in connection.requests_of(i)}
    assert not held & set(answered), "a held frame cannot have been answered"
    check_keys(relay)
