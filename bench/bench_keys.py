"""What API keys cost a plain solve: server CPU per request, in process, over the ASGI application.

The application is built as ``iik serve`` builds it (service/edge.py around the plain-solve
lane around the FastAPI app), once without keys and once with a key file of 1, 10 and 100
hashes, and called directly with ASGI messages for ``POST /v1/models/cmu/right_leg/solve`` and
``{"target": [x, y, z]}`` (the lane answers it). Rounds of each setting alternate; a round is
``--requests`` calls, timed with the thread's CPU clock; the figure is the median over rounds
of (CPU per request with keys) - (CPU per request without), in the same round.

    .venv/bin/python bench/bench_keys.py [--rounds 9] [--requests 20000]
"""
from __future__ import annotations

import argparse
import asyncio
import hashlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT))

from service import edge  # noqa: E402
from service.app import create_app  # noqa: E402
from service.keys import Keys  # noqa: E402
from service.lane import with_lane  # noqa: E402
from service.registry import ModelRegistry  # noqa: E402
from service.settings import Settings  # noqa: E402

KEY = "bench-key-0123456789abcdef"
BODY = b'{"target": [1.5, -14.0, 2.0]}'


def keys_file(folder: Path, count: int) -> Path:
    path = folder / f"keys-{count}"
    lines = [hashlib.sha256(f"other-key-{i}".encode()).hexdigest() for i in range(count - 1)]
    path.write_text("\n".join([*lines, hashlib.sha256(KEY.encode()).hexdigest()]) + "\n")
    return path


def scope_of(with_key: bool) -> dict:
    headers = [(b"host", b"127.0.0.1:8000"), (b"user-agent", b"bench"), (b"accept", b"*/*"),
               (b"content-type", b"application/json"), (b"content-length", b"%d" % len(BODY))]
    if with_key:
        headers.append((b"authorization", b"Bearer " + KEY.encode()))
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
            "path": "/v1/models/cmu/right_leg/solve", "raw_path": b"/v1/models/cmu/right_leg/solve",
            "query_string": b"", "root_path": "", "headers": headers, "client": ("127.0.0.1", 50000),
            "server": ("127.0.0.1", 8000)}


async def cpu_per_request(app, with_key: bool, requests: int) -> float:
    template = scope_of(with_key)
    message = {"type": "http.request", "body": BODY, "more_body": False}
    statuses = []

    async def receive():
        return message

    async def send(event):
        if event["type"] == "http.response.start":
            statuses.append(event["status"])

    for _ in range(200):  # warm
        await app(dict(template), receive, send)
    statuses.clear()
    started = time.thread_time()
    for _ in range(requests):
        await app(dict(template), receive, send)
    seconds = time.thread_time() - started
    assert statuses == [200] * requests, set(statuses)
    return seconds / requests


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--requests", type=int, default=20_000)
    args = parser.parse_args()
    registry = ModelRegistry.load(PROJECT / "models", announce=False)
    with tempfile.TemporaryDirectory() as folder:
        plain = Settings(models_dir=PROJECT / "models")
        apps = {"no keys": (edge.wrap(with_lane(create_app(plain, registry)), None), False)}
        for count in (1, 10, 100):
            keyed = plain.model_copy(update={"api_keys_file": keys_file(Path(folder), count)})
            apps[f"{count} key(s)"] = (edge.wrap(with_lane(create_app(keyed, registry)), Keys.from_settings(keyed)), True)
        per_round = {name: [] for name in apps}
        loop = asyncio.new_event_loop()
        for _ in range(args.rounds):
            for name, (app, with_key) in apps.items():
                per_round[name].append(loop.run_until_complete(cpu_per_request(app, with_key, args.requests)))
        loop.close()
    print(f"plain solve over the ASGI app, in process: {args.rounds} rounds of {args.requests:,} requests; "
          f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    base = per_round["no keys"]
    print(f"  {'no keys':>10}: {statistics.median(base) * 1e6:6.2f} us CPU a request (median of rounds)")
    for name, values in per_round.items():
        if name == "no keys":
            continue
        extra = statistics.median(v - b for v, b in zip(values, base))
        print(f"  {name:>10}: {statistics.median(values) * 1e6:6.2f} us CPU a request, keys cost {extra * 1e6:+.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
