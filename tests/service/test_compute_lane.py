"""The compute lane (service/lane.py) answers light solve, candidates and refine bodies exactly
as the routes answer them, and leaves every other body to the routes.

Over many variants of every field (valid ones, and the invalid ones the schemas refuse: wrong
types, bounds, lengths, nulls, unknown and missing fields, bad JSON):

* the whole application in process (``with_lane(create_app(...))``): each body sent whole with
  a Content-Length (the lane's form) and in two chunks without one (the lane never reads those,
  so the route answers): the same status, headers and bytes; and behind the lane alone, a
  recording application sees exactly the bodies the lane must leave (every error, heavy work,
  over the budget, during the warm-up, over the body limit) and none of the others;
* the real server over loopback: the same pairs, the metrics.
"""
from __future__ import annotations

import asyncio
import json
import math
import random
import re

import httpx
import pytest

from service import compute
from service.bodies import validate
from service.lane import MAX_BODY, ComputeLane
from service.schemas import CandidatesRequest, RefineRequest, SolveRequest

import wire

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
UNIT = [0.9681, 0.0357, -0.0811, 0.2343]  # |q| within 1e-3 of 1
NORM = math.sqrt(sum(v * v for v in UNIT))
HINT = [0.6, -6.8, 6.0]
DOFS = [26.3, -0.6, -20.4, -4.1, -12.3, 36.7, -0.7, 3.4, -14.0]
SCHEMAS = {"solve": SolveRequest, "candidates": CandidatesRequest, "refine": RefineRequest}
BASE = {"solve": {"target": TARGET}, "candidates": {"target": TARGET}, "refine": {"target": TARGET, "dofs": DOFS}}

# Values to try, per kind of field: what the schema accepts and what it refuses.
VECTORS = [TARGET, [1, -14, 2], [0, 0, 0], [1e9, 0, -1e9], [1000000000, 0, 0], [1.0000001e9, 0, 0],
           [1000000001, 0, 0], [2.0 ** 64, 0, 0], [-0.0, 0.0, 0.0], [1.5, -14.0], [1, 2, 3, 4], [], [True, 0, 0],
           ["1", 0, 0], [None, 0, 0], [[1], 0, 0], {"x": 1}, "1,2,3", 3, None, [0.3, 40.0, 0.1]]
QUATERNIONS = [UNIT, [1, 0, 0, 0], [v / NORM for v in UNIT], [1.0009, 0, 0, 0], [1.0011, 0, 0, 0], [0.9991, 0, 0, 0],
               [0.9989, 0, 0, 0], [-1, 0, 0, 0], [0.5, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0], [1, 0, 0, 0, 0],
               [True, 0, 0, 0], ["1", 0, 0, 0], [1, 0, 0, None], None, 1, [1e9, 0, 0, 0]]
WEIGHTS = [0, 1, 0.5, 1.0, 0.0, -0.0, 1.0000001, -0.1, 2, True, False, "0.5", None, [], 1e-300]
FLAGS = [True, False, 0, 1, "true", None, []]
DISTANCES = [0, 0.01, 5, 1e9, 1.1e9, -0.001, -0.0, True, "1", None, [], 1e-300]
ITERATIONS = [0, 1, 50, 50.0, 10000, 10000.0, 10001, 10000.5, 50.5, -1, -1.0, -0.0, 1e20, 2.0 ** 53, True, False,
              "50", None, []]
COUNTS = [1, 4, 8, 64, 4.0, 64.0, 65, 0, 4.5, -1, True, None, "4", []]
LENGTHS = [0.9, 1, 16.27, 1e-6, 9e-7, 1e9, 1.1e9, 0, -1, True, None, "1", []]
POSTURES = [DOFS, [0] * 9, [0.0] * 9, [0] * 8, [0] * 10, [], [True] + [0] * 8, ["0"] * 9, [1e10] * 9, [1e9] * 9,
            None, [[0]] * 9, 0, [0] * 12]
KINDS = {
    "target": VECTORS, "hint": VECTORS, "orientation": QUATERNIONS, "orientation_weight": WEIGHTS,
    "hint_weight": WEIGHTS, "refine": FLAGS, "tolerance": DISTANCES, "max_distance": DISTANCES,
    "max_iterations": ITERATIONS, "max_candidates": COUNTS, "limb_length": LENGTHS, "previous": POSTURES,
    "dofs": POSTURES, "limits": ["soft", "strict", "Soft", "", None, 1, True, ["soft"]],
}
# Bodies an engine sends: the lane must answer every one of them itself.
ENGINE_BODIES = [
    ("solve", {"target": TARGET, "refine": True}),
    ("solve", {"target": TARGET, "refine": True, "tolerance": 0.005, "max_iterations": 50}),
    ("solve", {"target": TARGET, "orientation": UNIT}),
    ("solve", {"target": TARGET, "refine": True, "orientation": UNIT, "orientation_weight": 0.5}),
    ("solve", {"target": TARGET, "hint": HINT, "hint_weight": 0.5}),
    ("solve", {"target": TARGET, "refine": True, "hint": HINT, "hint_weight": 1}),
    ("solve", {"target": [1.6, -14.0, 2.1], "previous": DOFS}),
    ("solve", {"target": [1.6, -14.0, 2.1], "previous": DOFS, "orientation": UNIT, "hint": HINT}),
    ("solve", {"target": [0.083, -0.774, 0.111], "limb_length": 0.9}),
    ("solve", {"target": [0.083, -0.774, 0.111], "refine": True, "limb_length": 0.9, "tolerance": 0.0001}),
    ("solve", {"target": [1, -14, 2], "refine": False, "orientation": None, "hint": None, "previous": None}),
    ("solve", {"target": [400.0, 0.0, 0.0], "refine": True}),  # far out of reach: a warning
    ("solve", {"target": TARGET, "refine": True, "limits": "strict"}),
    ("solve", {"target": [1.6, -14.0, 2.1], "previous": DOFS, "limits": "soft"}),
    ("candidates", {"target": TARGET}),
    ("candidates", {"target": TARGET, "max_candidates": 4, "max_distance": 0.8}),
    ("candidates", {"target": TARGET, "max_candidates": 3.0, "hint": HINT, "hint_weight": 0.3}),
    ("candidates", {"target": [0.083, -0.774, 0.111], "orientation": UNIT, "limb_length": 0.9}),
    ("refine", {"target": TARGET, "dofs": DOFS}),
    ("refine", {"target": TARGET, "dofs": DOFS, "limits": "strict"}),
    ("refine", {"target": TARGET, "dofs": [0] * 9, "max_iterations": 30, "tolerance": 0.01}),
    ("refine", {"target": TARGET, "dofs": DOFS, "orientation": UNIT, "orientation_weight": 0.5}),
    ("refine", {"target": [0.083, -0.774, 0.111], "dofs": DOFS, "hint": HINT, "limb_length": 0.9}),
]


def field_variants(route: str) -> list[dict]:
    """The route's base body with each of its fields set to each value of its kind, and without
    each required field, with an unknown field, and a few bodies that are not objects."""
    schema, base = SCHEMAS[route], BASE[route]
    out = []
    for name in schema.model_fields:
        out += [{**base, name: value} for value in KINDS[name]]
    out += [{k: v for k, v in base.items() if k != name} for name in base]
    out += [{**base, "bogus": 1}, {**base, "track": "foot"}, {}, [TARGET], TARGET, "target", None, 1.5]
    return out


def mixed_variants(route: str, count: int, seed: int) -> list[dict]:
    """Bodies mixing several fields at once, each drawn from its kind's values (mostly valid
    ones, so that whole bodies pass as often as they fail)."""
    rng = random.Random(seed)
    schema, base = SCHEMAS[route], BASE[route]
    names = list(schema.model_fields)
    out = []
    for _ in range(count):
        body = dict(base)
        for name in rng.sample(names, rng.randint(1, len(names))):
            values = KINDS[name]
            # The first four values of each kind are nearly all valid ones: favour them.
            body[name] = values[rng.randrange(4)] if rng.random() < 0.75 else rng.choice(values)
        out.append(body)
    return out


# --- the application in process ------------------------------------------------------------------

async def _post(app, route: str, body: bytes, whole: bool = True, model: str = LEG, timeout: float = 60):
    """(status, headers, body) of one POST through the ASGI ``app``: ``whole`` with a
    Content-Length in one message, else chunked (no length) in two."""
    headers = [(b"host", b"test"), (b"content-type", b"application/json")]
    if whole:
        headers.append((b"content-length", str(len(body)).encode()))
        parts = [body]
    else:
        headers.append((b"transfer-encoding", b"chunked"))
        parts = [body[: len(body) // 2], body[len(body) // 2:]]
    incoming = [{"type": "http.request", "body": p, "more_body": i < len(parts) - 1} for i, p in enumerate(parts)]
    gone = asyncio.Event()  # the client stays until its answer is sent

    async def receive():
        if incoming:
            return incoming.pop(0)
        await gone.wait()
        return {"type": "http.disconnect"}

    sent = []

    async def send(message):
        sent.append(message)

    path = f"/v1/models/{model}/{route}"
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
             "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "", "headers": headers,
             "client": ("127.0.0.1", 50000), "server": ("127.0.0.1", 8000)}
    try:
        await asyncio.wait_for(app(scope, receive, send), timeout)
    finally:
        gone.set()
    start = sent[0]
    return start["status"], dict(start["headers"]), b"".join(m.get("body", b"") for m in sent[1:])


def _encoded(body) -> bytes:
    return json.dumps(body).encode()


@pytest.fixture(scope="module")
def registry():
    """The shipped models, warmed up (every kernel compiled) as a server is after its warm-up."""
    from service.registry import ModelRegistry
    from service.settings import default_models_dir

    loaded = ModelRegistry.load(default_models_dir(), announce=False)
    loaded.warm_up()
    return loaded


def _application(registry, **settings):
    from service.app import create_app
    from service.lane import with_lane
    from service.settings import Settings

    return with_lane(create_app(Settings(**settings), registry))


def _lane(app, registry, max_body_bytes: int = 8 * 2**20, work_budget: int = 1_000_000) -> ComputeLane:
    return ComputeLane(app, registry, max_body_bytes, work_budget)


def _same_answer(lane_form, route_form, what) -> None:
    status, headers, body = lane_form
    assert (status, body) == route_form[0::2], f"{what}: {status} {body[:300]!r} != {route_form[0]} {route_form[2][:300]!r}"
    assert set(headers) == set(route_form[1]), what
    assert headers[b"content-type"] == route_form[1][b"content-type"], what
    if status == 200:
        assert re.fullmatch(rb"solve;dur=\d+\.\d{3}", headers[b"server-timing"]), what
    else:
        assert set(json.loads(body)) == {"error"}, what


OPERATIONS = {"solve": compute.solve, "candidates": compute.candidates, "refine": compute.refine}


def _left(entry, route: str, raw: bytes) -> bool:
    """Whether the lane must leave this body to the route: not JSON, refused by the validation
    or by the compute function, or heavier than the lane computes."""
    from service import codec

    try:
        req = validate(SCHEMAS[route], codec.loads(raw))
        compute.guarded(OPERATIONS[route], entry, req)
    except Exception:  # noqa: BLE001 - any refusal
        return True
    return compute.work_of(req) > compute.INLINE_WORK


@pytest.mark.parametrize("route", list(SCHEMAS))
def test_every_variant_is_answered_as_the_route_answers_it(registry, route):
    app = _application(registry)
    inner = wire.Recorder()
    lane = _lane(inner, registry)
    bodies = [_encoded(b) for b in field_variants(route) + mixed_variants(route, 300, seed=7)]
    bodies += [b"", b"   ", b"null", b"{", b"\xff\xfe", b'{"target": [1, 2, NaN]}', b'{"target": [1e400, 0, 0]}',
               b'{"target": [1, 2, 3], "target": [1, 2]}', b'{"target": [1.5, -14, 2], "target": [1.5, -14, 2.5]}',
               b'{"target" : [ 1.5 , -14 , 2 ] }', b'{"target": [1.5, -14.0, 2.0]} x']
    statuses, taken = set(), 0

    async def run():
        nonlocal taken
        for body in bodies:
            lane_form = await _post(app, route, body)
            route_form = await _post(app, route, body, whole=False)
            _same_answer(lane_form, route_form, body[:200])
            statuses.add(lane_form[0])
            seen = len(inner.bodies)
            await _post(lane, route, body)
            left = len(inner.bodies) > seen
            assert left is _left(registry.get(LEG), route, body), body[:200]
            taken += not left

    asyncio.run(run())
    assert statuses == {200, 422}  # both kinds were exercised
    assert taken > 100  # and the lane answered many itself


def test_an_unknown_model_is_answered_by_the_route(registry):
    app = _application(registry)

    async def run():
        for route, body in ENGINE_BODIES[:3] + ENGINE_BODIES[-2:]:
            got = await _post(app, route, _encoded(body), model="cmu/no_such_limb")
            assert got[0] == 404 and json.loads(got[2])["error"]["code"] == "unknown_model"

    asyncio.run(run())


@pytest.mark.parametrize("route, body", ENGINE_BODIES, ids=repr)
def test_the_lane_answers_engine_bodies_itself_with_the_routes_bytes(registry, route, body):
    inner = wire.Recorder()
    app = _application(registry)

    async def run():
        own = await _post(_lane(inner, registry), route, _encoded(body))
        through_route = await _post(app, route, _encoded(body), whole=False)
        return own, through_route

    own, through_route = asyncio.run(run())
    assert inner.bodies == []  # the application behind the lane never saw it
    _same_answer(own, through_route, body)
    assert own[0] == 200


@pytest.mark.parametrize("route, body, why", [
    ("solve", {"target": TARGET, "refine": True, "max_iterations": 601}, "heavy: the route's threads"),
    ("refine", {"target": TARGET, "dofs": DOFS, "max_iterations": 5000}, "heavy: the route's threads"),
    ("candidates", {"target": TARGET, "max_candidates": 31}, "heavy: the route's threads"),
    ("solve", {"target": TARGET, "previous": [0] * 8}, "the compute function refuses the posture"),
    ("refine", {"target": TARGET, "dofs": [0] * 12}, "the compute function refuses the posture"),
    ("solve", {"target": [5e8, 0, 0], "limb_length": 1e-3}, "the scaled target is out of bounds"),
    ("solve", {"target": TARGET, "refine": 1}, "the schema refuses it"),
    ("candidates", {"target": TARGET, "track": "foot"}, "an unknown field"),
])
def test_what_the_lane_must_leave_reaches_the_application_whole(registry, route, body, why):
    inner = wire.Recorder()
    raw = _encoded(body)
    status, _, _ = asyncio.run(_post(_lane(inner, registry), route, raw))
    assert inner.bodies == [raw], why
    assert status == 204


def test_over_the_work_budget_the_route_refuses_with_its_413(registry):
    app = _application(registry, work_budget=50)
    inner = wire.Recorder()

    async def run():
        for route, body in (("solve", {"target": TARGET, "refine": True}), ("refine", {"target": TARGET, "dofs": DOFS}),
                            ("candidates", {"target": TARGET, "max_candidates": 3})):
            raw = _encoded(body)
            got = await _post(app, route, raw)
            expected = await _post(app, route, raw, whole=False)
            _same_answer(got, expected, body)
            assert got[0] == 413 and json.loads(got[2])["error"]["code"] == "too_much_work"
            assert got[1][b"connection"] == b"close"
            await _post(_lane(inner, registry, work_budget=50), route, raw)
            assert inner.bodies[-1] == raw
        # Within the budget the lane answers.
        answered = await _post(_lane(inner, registry, work_budget=50), "solve",
                               _encoded({"target": TARGET, "refine": True, "max_iterations": 50}))
        assert answered[0] == 200

    asyncio.run(run())


def test_a_body_over_a_small_body_limit_is_left_to_the_route(registry):
    inner = wire.Recorder()
    raw = _encoded({"target": TARGET, "refine": True}).replace(b",", b"," + b" " * 1100, 1)
    assert 1024 < len(raw) < MAX_BODY
    asyncio.run(_post(_lane(inner, registry, max_body_bytes=1024), "solve", raw))
    assert inner.bodies == [raw]
    asyncio.run(_post(_lane(inner, registry), "solve", raw))  # within the default limit: answered
    assert inner.bodies == [raw]


def test_during_the_warm_up_the_lane_answers_only_what_is_compiled(registry):
    """While the warm-up runs, the lane answers a request only when every entry point it needs is
    compiled; every other body goes to the application, whose warm-up gate holds it until those
    entry points are ready (and only those)."""
    from service.bodies import validate
    from service.registry import ModelRegistry
    from service.settings import default_models_dir
    from service.warmup import BACKGROUND, Warming, needs

    warming = ModelRegistry(default_models_dir(), entries=registry.entries)
    warming.warming = Warming(BACKGROUND)
    warming.warming.started = True  # nothing warms it in the background: the test does
    inner = wire.Recorder()
    lane = _lane(inner, warming)
    # A deadline past the warm-up's estimate, so that the gate holds the request rather than refusing it.
    app = _application(warming, request_timeout=600.0)

    async def left_to_the_application(route, body) -> bool:
        before = len(inner.bodies)
        await _post(lane, route, _encoded(body))
        return len(inner.bodies) > before

    async def run():
        assert not await left_to_the_application("solve", {"target": TARGET})
        for route, body in ENGINE_BODIES:
            waits = bool(needs(validate(SCHEMAS[route], body)))
            assert await left_to_the_application(route, body) == waits, body
        # Through the whole application: the bare target is answered, a refined one waits for
        # refine alone, a hinted one for hints.
        assert (await _post(app, "solve", _encoded({"target": TARGET})))[0] == 200
        refined = asyncio.ensure_future(_post(app, "solve", _encoded({"target": TARGET, "refine": True})))
        hinted = asyncio.ensure_future(_post(app, "solve", _encoded({"target": TARGET, "refine": True, "hint": HINT})))
        await asyncio.sleep(0.5)
        assert not refined.done() and not hinted.done()
        warming.warming.step_done("refine", 1.0)
        status, _, body = await asyncio.wait_for(refined, 30)
        assert status == 200 and json.loads(body)["refined"] is True
        await asyncio.sleep(0.2)
        assert not hinted.done()
        # Now the lane takes a refined solve, not yet a hinted one.
        assert not await left_to_the_application("solve", {"target": TARGET, "refine": True})
        assert await left_to_the_application("solve", {"target": TARGET, "refine": True, "hint": HINT})
        warming.warming.finish()
        status, _, body = await asyncio.wait_for(hinted, 30)
        assert status == 200 and json.loads(body)["refined"] is True
        assert not await left_to_the_application("solve", {"target": TARGET, "refine": True, "hint": HINT})

    asyncio.run(run())


# --- the real server ---------------------------------------------------------------------------

def _over_the_wire(http, route: str, raw: bytes, chunked: bool) -> httpx.Response:
    content = iter([raw[: len(raw) // 2], raw[len(raw) // 2:]]) if chunked else raw
    return http.post(f"/v1/models/{LEG}/{route}", content=content, headers={"content-type": "application/json"})


@pytest.mark.parametrize("route", list(SCHEMAS))
def test_the_server_answers_each_variant_as_its_route(http, route):
    bodies = [body for r, body in ENGINE_BODIES if r == route] + field_variants(route) + mixed_variants(route, 60, 3)
    for body in bodies:
        raw = _encoded(body)
        whole, chunked = _over_the_wire(http, route, raw, False), _over_the_wire(http, route, raw, True)
        assert "transfer-encoding" not in whole.request.headers and "content-length" in whole.request.headers
        assert chunked.request.headers.get("transfer-encoding") == "chunked"
        assert (whole.status_code, whole.content) == (chunked.status_code, chunked.content), body
        assert set(whole.headers) == set(chunked.headers), body
        assert whole.status_code in (200, 422), body


def _answered(server, route: str) -> float:
    text = httpx.get(f"{server.url}/metrics", timeout=30).text
    found = re.search(rf'^iik_http_requests_total\{{model="{LEG}",route="{route}",status="200"\}} (\S+)$', text, re.M)
    return float(found[1]) if found else 0.0


def _timed(server, route: str) -> float:
    text = httpx.get(f"{server.url}/metrics", timeout=30).text
    found = re.search(rf'^iik_http_request_seconds_count\{{model="{LEG}",route="{route}"\}} (\S+)$', text, re.M)
    return float(found[1]) if found else 0.0


@pytest.mark.parametrize("route", list(SCHEMAS))
def test_lane_answers_are_counted_and_timed_as_the_routes(server, http, route):
    bodies = [body for r, body in ENGINE_BODIES if r == route][:3]
    before, timed = _answered(server, route), _timed(server, route)
    for body in bodies:
        got = _over_the_wire(http, route, _encoded(body), False)
        assert got.status_code == 200
        assert re.fullmatch(r"solve;dur=\d+\.\d{3}", got.headers["server-timing"])
    assert _answered(server, route) == before + len(bodies)
    assert _timed(server, route) == timed + len(bodies)


# --- the answers the lane and the routes share ---------------------------------------------------

@pytest.mark.parametrize("options", [
    {}, {"max_candidates": 3}, {"max_candidates": 64, "max_distance": 3.0}, {"orientation": UNIT},
    {"orientation": UNIT, "orientation_weight": 0.3}, {"hint": HINT, "hint_weight": 0.5},
    {"limb_length": 16.27}, {"limb_length": 0.9}, {"max_distance": 0.0},
], ids=repr)
@pytest.mark.parametrize("target", [TARGET, [0.0, -8.0, 3.0], [40.0, 0.0, 0.0], [0.0, 0.0, 0.0]], ids=repr)
def test_candidates_are_the_cores_solutions_byte_for_byte(registry, target, options):
    """Candidates are assembled from the neurons' ready-encoded postures: the bytes must be those of
    the core's own Solutions through solution_to_dict (the route's answer before that), in order."""
    from iik_core.serialize import solution_to_dict

    from service import codec

    entry = registry.get(LEG)
    request = CandidatesRequest.model_validate({"target": target, **options})
    body, _ = compute.encoded_timed(compute.candidates, entry, request)
    scale = compute.Scale.of(entry, request.limb_length)
    found = entry.solver.candidates(
        scale.point(request.target, "target"), request.max_candidates, scale.distance(request.max_distance),
        orientation=request.orientation, orientation_weight=request.orientation_weight,
        hint=scale.point(request.hint, "hint"), hint_weight=request.hint_weight)
    expected = {"candidates": scale.answers([solution_to_dict(entry.limb, s) for s in found])}
    got = json.loads(body)
    if "warnings" in got:
        expected["warnings"] = got["warnings"]
    assert body == codec.dumps(expected)
