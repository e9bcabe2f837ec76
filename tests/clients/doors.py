"""The HTTP retry and API key cases every client plays, through a relay (faults.py) in front of
the tests' server: what the relay answers each attempt, and what the client must end with.

A client program runs the cases in order, one solve each (with retries on or off as the case
says), then opens a stream and solves once on it, and prints one JSON line per case:
``{"kind": "http", "case", "ok", "answer"}`` or ``{..., "ok": false, "status", "code"}``, then
``{"kind": "stream", "answer"}``.
"""
from __future__ import annotations

from faults import PASS, deadline_503, http_503

KEY = "door-key-Zq81"
# name, retry on, what the relay answers each attempt in turn (PASS: the server's answer), outcome
CASES = [
    ("dropped", True, [None, PASS], "ok"),  # the connection dropped without an answer
    ("draining", True, [http_503(retry_after="1"), PASS], "ok"),
    ("wait_too_long", True, [http_503(retry_after="30")], (503, "http_error")),  # more than the client waits
    ("deadline", True, [deadline_503()], (503, "deadline_exceeded")),  # the work itself is too long: not retried
    ("still_unavailable", True, [http_503(), http_503()], (503, "http_error")),  # retried once, not more
    ("retry_off", False, [None], (None, "connection_error")),
]
RETRY_AFTER_CASE = "draining"


def plan(url: str, model: str, target: list) -> dict:
    return {"url": url, "model": model, "target": target, "api_key": KEY,
            "cases": [{"name": name, "retry": retry} for name, retry, _, _ in CASES]}


def arm(relay) -> None:
    """Queue the relay's answers for every case's attempts, in order."""
    for _, _, answers, _ in CASES:
        relay.answer_next(*answers)


def check(relay, lines: list[dict], expected_answer, same) -> None:
    """Each case ended as it should, with exactly the attempts the case allows, each one carrying
    the key; the retry after a Retry-After came no sooner than asked; the stream's upgrade
    carried the key too."""
    got = {line["case"]: line for line in lines if line["kind"] == "http"}
    assert list(got) == [name for name, *_ in CASES], list(got)
    requests = relay.http_requests()
    assert len(requests) == sum(len(answers) for _, _, answers, _ in CASES), [r["relay_answered"] for r in requests]
    at = 0
    for name, _, answers, outcome in CASES:
        attempts = requests[at:at + len(answers)]
        at += len(answers)
        line = got[name]
        if outcome == "ok":
            assert line["ok"], (name, line)
            same(line["answer"], expected_answer, name)
        else:
            assert not line["ok"] and (line["status"], line["code"]) == outcome, (name, line)
        assert all(r["method"] == "POST" and r["path"].endswith("/solve") for r in attempts), name
        if name == RETRY_AFTER_CASE:
            assert attempts[1]["at"] - attempts[0]["at"] >= 1.0, "the retry did not wait for Retry-After: 1"
    for request in [r for c in relay.connections for r in c.requests]:
        assert request["headers"].get("authorization") == f"Bearer {KEY}", (request["path"], request["headers"])
    upgrades = [c for c in relay.connections if c.upgraded]
    assert len(upgrades) == 1
    [stream] = [line for line in lines if line["kind"] == "stream"]
    same(stream["answer"], expected_answer, "stream solve")
