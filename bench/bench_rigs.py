"""Rigs beside a heavy client, and beside a ping flood: do frame-rate WebSocket clients stay on time?

Started here: ``iik serve`` with default settings and the shipped models on a free loopback
port (or ``--url`` of a running one). Then, for ``--seconds`` each (default 15):

* ``--rigs`` WebSocket rigs (default 8) each send one solve per frame at ``--hz`` (default 90),
  one message in flight, every other one refined (bench/bench_soak.py's rig); a frame is late
  when its answer comes more than one frame period (11.1 ms) after it was sent;
* beside them, in a process of its own, one of:
  - ``heavy``: a client that keeps sending the heaviest refined batch the work budget allows,
    over HTTP, one after another: ``--start-targets`` refined targets (default 20,000, at the
    default 100 iterations), halved after each 413 ``too_much_work``; with ``--deep`` instead
    budget / 10,000 hinted targets at 10,000 iterations, tolerance 0;
  - ``flood``: ``--flooders`` (default 4) WebSocket connections that send pings as fast as
    they can and never read; with ``--reconnect`` each is opened again whenever the server
    closes it (a connection flood as well), else it waits for the run's end.

Runs: one without anything beside the rigs, then ``--runs`` (default 3) of each kind, back to
back. Printed per run: frames, late frames (count and share), round-trip p50 / p99 / max, and
the heavy client's batches (answered, refused, their size) or the flood's connections closed;
the server's resident memory before and after; the load average when the run ended.

    .venv/bin/python bench/bench_rigs.py [--runs 3] [--seconds 15] [--only heavy|flood]
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import multiprocessing
import os
import random
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_soak import free_port, rig, rss_mib, start_server  # noqa: E402

HOST = "127.0.0.1"


def heavy_client(base: str, seconds: float, start_targets: int, deep: bool, budget: int, out) -> None:
    """The heaviest refined batch the budget allows, again and again; (status, targets, seconds) to ``out``."""
    rng = random.Random(11)
    point = lambda: [rng.uniform(-16, 16), rng.uniform(-16, 16), rng.uniform(-16, 16)]  # noqa: E731
    count = max(1, budget // 10_000) if deep else start_targets
    pool = [point() for _ in range(max(count, 1))]
    hints = [point() for _ in range(max(count, 1))]
    done = []
    started = time.perf_counter()
    with httpx.Client(timeout=300) as client:
        while time.perf_counter() - started < seconds:
            body = {"targets": pool[:count], "refine": True}
            if deep:
                body.update(hints=hints[:count], max_iterations=10_000, tolerance=0)
            t0 = time.perf_counter()
            response = client.post(f"{base}/v1/models/cmu/right_leg/solve/batch", json=body)
            response.read()
            done.append((response.status_code, count, time.perf_counter() - t0))
            if response.status_code == 413 and count > 1:
                count //= 2
    out.put(done)


def _ping_frame() -> bytes:
    mask = os.urandom(4)
    payload = b"p" * 125
    return bytes([0x89, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def flooder(url: str, seconds: float, reconnect: bool, out) -> None:
    """Pings as fast as the socket takes them, never reading; reconnects when closed if asked."""
    parts = urlsplit(url)
    frames = _ping_frame() * 256
    closed = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        try:
            sock = socket.create_connection((parts.hostname, parts.port), timeout=5)
        except OSError:
            time.sleep(0.05)
            continue
        with sock:
            key = base64.b64encode(os.urandom(16))
            sock.sendall(b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                         b"Sec-WebSocket-Key: " + key + b"\r\nSec-WebSocket-Version: 13\r\n\r\n")
            head = b""
            try:
                while b"\r\n\r\n" not in head:
                    head += sock.recv(4096)
                sock.settimeout(1.0)
                while time.perf_counter() - started < seconds:
                    sock.sendall(frames)
            except OSError:
                closed += 1
        if not reconnect:
            break
    out.put(closed)


async def run_once(url: str, args, beside: str | None, budget: int) -> dict:
    results: dict = {}
    ws_url = url.replace("http", "ws", 1) + "/v1/stream"
    out = multiprocessing.Queue()
    helpers = []
    if beside == "heavy":
        helpers = [multiprocessing.Process(target=heavy_client, args=(
            url, args.seconds, args.start_targets, args.deep, budget, out))]
    elif beside == "flood":
        helpers = [multiprocessing.Process(target=flooder, args=(ws_url, args.seconds, args.reconnect, out))
                   for _ in range(args.flooders)]
    for process in helpers:
        process.start()
    await asyncio.gather(*(rig(ws_url, i, args.hz, args.seconds, results) for i in range(args.rigs)))
    results["beside"] = [out.get(timeout=600) for _ in helpers]
    for process in helpers:
        process.join(timeout=60)
    return results


def report(name: str, results: dict, period: float, rss: tuple[float, float]) -> None:
    rtts = sorted(results.get("rtts", []))
    late = sum(1 for r in rtts if r > period)
    q = statistics.quantiles(rtts, n=1000) if len(rtts) > 1 else [float("nan")] * 999
    beside = results.get("beside") or []
    if beside and isinstance(beside[0], list):
        batches = beside[0]
        answered = [b for b in batches if b[0] == 200]
        sizes = sorted({b[1] for b in answered})
        text = (f"{len(answered)} batches answered ({', '.join(map(str, sizes)) or '-'} targets, "
                f"median {statistics.median([b[2] for b in answered]) if answered else float('nan'):.2f} s), "
                f"{sum(b[0] == 413 for b in batches)} refused 413, other {sum(b[0] not in (200, 413) for b in batches)}")
    elif beside:
        text = f"{sum(beside)} flooding connections closed by the server"
    else:
        text = "-"
    load = os.getloadavg()
    print(f"| {name} | {len(rtts)} | {late} ({100 * late / max(1, len(rtts)):.3f} %) | {q[499] * 1e3:.2f} | "
          f"{q[989] * 1e3:.2f} | {rtts[-1] * 1e3 if rtts else float('nan'):.1f} | {results.get('bad', 0)} | "
          f"{rss[0]:.0f} → {rss[1]:.0f} | {text} | {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} |", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", help="a running server (default: start one here)")
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--rigs", type=int, default=8)
    parser.add_argument("--hz", type=float, default=90.0)
    parser.add_argument("--only", choices=("heavy", "flood"), help="only this kind beside the rigs")
    parser.add_argument("--start-targets", type=int, default=20_000)
    parser.add_argument("--deep", action="store_true", help="budget / 10,000 hinted targets at 10,000 iterations")
    parser.add_argument("--flooders", type=int, default=4)
    parser.add_argument("--reconnect", action="store_true", help="flooders reconnect when closed")
    parser.add_argument("--budget", type=int, default=1_000_000, help="the server's IIK_WORK_BUDGET")
    args = parser.parse_args()
    period = 1.0 / args.hz
    kinds = [args.only] if args.only else ["heavy", "flood"]
    with tempfile.TemporaryDirectory() as tmp:
        server = None
        url = args.url
        if url is None:
            port = free_port()
            with (Path(tmp) / "server.log").open("wb") as log:
                server = start_server(port, log)
            url = f"http://{HOST}:{port}"
            while "warming" in httpx.get(url + "/readyz", timeout=30).json():
                time.sleep(0.5)
        try:
            print(f"{args.rigs} WebSocket rigs × {args.hz:g} Hz × {args.seconds:g} s, half refined; late: an answer "
                  f"after {period * 1e3:.1f} ms; cores: {os.cpu_count()}; beside them: "
                  f"{'the deep heavy batch' if args.deep else f'{args.start_targets:,} refined targets halved on 413'}"
                  f" / {args.flooders} ping flooders\n")
            print("| run | frames | late | p50 ms | p99 ms | max ms | bad | server RSS MiB | beside | load average |")
            print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
            plan = [("rigs alone", None)] + [(f"{kind} {i + 1}", kind) for kind in kinds for i in range(args.runs)]
            for name, beside in plan:
                before = rss_mib(server.pid) if server else float("nan")
                results = asyncio.run(run_once(url, args, beside, args.budget))
                report(name, results, period, (before, rss_mib(server.pid) if server else float("nan")))
        finally:
            if server is not None:
                server.terminate()
                server.wait(timeout=60)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
