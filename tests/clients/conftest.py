"""Fixtures for the engine clients' tests: a real ``iik serve`` on loopback and the plan file (see support.py)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # support.py and checks.py

from support import make_plan, serve_with_the_arm  # noqa: E402


@pytest.fixture(scope="session")
def server(tmp_path_factory, request):
    yield from serve_with_the_arm(tmp_path_factory.mktemp("clients"), request)


@pytest.fixture(scope="session")
def http(server):
    import httpx

    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="session")
def plan(server) -> dict:
    return make_plan(server.url, server.ws_url)


@pytest.fixture(scope="session")
def plan_file(plan, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("plan") / "plan.json"
    path.write_text(json.dumps(plan))
    return path
