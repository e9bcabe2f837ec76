"""Schemathesis against the server's own OpenAPI document, every check on, bounded.

The run is schemathesis's command line against the server under test (a few hundred examples
per operation, a fixed seed, so a failure reproduces). Every check is on: no 5xx, answers
that match their documented schema, schema-valid requests accepted (positive data),
schema-invalid ones refused (negative data), documented status codes and headers.

The generic ``/v1/models/{skeleton}/{limb}/...`` routes whose bodies hold a posture (``dofs``,
``previous``) are fuzzed through their per-model copies in the same document (service/openapi.py):
one schema cannot say that each model wants its own number of DOF.

A few more rules of the API cannot be written in JSON Schema: an orientation is a *unit*
quaternion, ``orientations`` and ``hints`` hold one entry per target, ``previous`` in a batch
needs ``sequence``, ``limb_length`` must not scale a coordinate past ±1e9, and a request's
work must fit the budget. Each is stated in its field's description and answered with a
422 / 413 naming it (tests/service/test_service_errors.py and test_abuse_work.py check those).
:func:`map_case` below, loaded by schemathesis as its hooks module, makes the *positive*
cases it generates keep those rules, so that the positive-data check tests everything else;
negative cases are sent as generated.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import schemathesis

HERE = Path(__file__).resolve().parent
EXAMPLES_PER_OPERATION = 200
SEED = "20261215"
WORK_BUDGET = 1_000_000  # the default setting, which the server under test runs with
LONGEST_LIMB = 20.0  # model units: more than any shipped limb's length (the CMU leg is 16.3)
MAX_MAGNITUDE = 1e9


def test_schemathesis_finds_nothing(server, tmp_path):
    schemathesis_cli = Path(sys.executable).with_name("schemathesis")
    command = [str(schemathesis_cli) if schemathesis_cli.exists() else "schemathesis", "run",
               f"{server.url}/openapi.json", "--checks", "all", "--max-examples", str(EXAMPLES_PER_OPERATION),
               "--seed", SEED, "--workers", "2", "--no-color", "--suppress-health-check", "all",
               # The viewer's clip routes read the capture library, which the test server has none of.
               # The generic compute routes whose bodies hold a posture are fuzzed through their
               # per-model copies: one schema cannot say that each model wants its own DOF count.
               "--exclude-path-regex", r"^/viewer/|\{skeleton\}/\{limb\}/(solve|solve/batch|refine)$"]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "test_openapi_fuzz",
           "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run(command, capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-12000:] + run.stderr[-3000:]


# --- the hooks module --------------------------------------------------------------------------

@schemathesis.hook
def map_case(context, case):
    meta = getattr(case, "meta", None)
    positive = meta is None or meta.generation.mode.is_positive
    if positive and isinstance(case.body, dict):
        keep_the_unwritten_rules(case.body)
    return case


def keep_the_unwritten_rules(body: dict) -> None:
    if _is_vector(body.get("orientation"), 4):
        body["orientation"] = _unit(body["orientation"])
    targets = body.get("targets")
    if isinstance(targets, list):
        for name in ("orientations", "hints"):
            values = body.get(name)
            if isinstance(values, list):
                values = (values + [None] * len(targets))[: len(targets)]
                if name == "orientations":
                    values = [_unit(q) if _is_vector(q, 4) else q for q in values]
                body[name] = values
        if body.get("previous") is not None:
            body["sequence"] = True
    if body.get("limb_length") is not None and _largest_coordinate(body) * LONGEST_LIMB / body["limb_length"] > MAX_MAGNITUDE:
        body["limb_length"] = None
    count = len(targets) if isinstance(targets, list) else 1
    iterations = body.get("max_iterations")
    if count and isinstance(iterations, (int, float)) and count * max(iterations, 1) > WORK_BUDGET:
        body["max_iterations"] = WORK_BUDGET // count


def _is_vector(value, size: int) -> bool:
    return isinstance(value, list) and len(value) == size and all(isinstance(v, (int, float)) for v in value)


def _unit(q: list) -> list:
    norm = math.sqrt(sum(float(v) ** 2 for v in q))
    if not math.isfinite(norm) or norm < 1e-150:
        return [1.0, 0.0, 0.0, 0.0]
    return [float(v) / norm for v in q]


def _largest_coordinate(body: dict) -> float:
    points = [body.get("target"), body.get("hint"), *(body.get("targets") or []), *(body.get("hints") or [])]
    values = [abs(v) for p in points if isinstance(p, list) for v in p if isinstance(v, (int, float))]
    return max(values, default=0.0)
