"""VR soak of the pose service: many WebSocket rigs at frame rate, with and without a heavy client.

Started here: ``iik serve`` with default settings and the shipped models on a free loopback
port. Then, twice (without, then with the heavy client), for ``--seconds`` each:

* ``--clients`` WebSocket clients (default 32) each send one solve per frame at ``--hz``
  (default 90), one message in flight, half of them refined; a frame's deadline is one frame
  period (11.1 ms at 90 Hz). A client whose answer is late sends its next frame when the
  answer arrives (a rig does not queue frames);
* the heavy client: every ``--heavy-every`` seconds (default 5) the heaviest request the
  work budget allows, a refined batch with hints of budget / 10,000 targets at 10,000
  iterations and tolerance 0, over HTTP.

Printed per run: frames sent and answered, answers lost, round-trip p50 / p99 / max, the share
of frames over the deadline, the heavy requests' status and time, and the server's RSS before
and after.

Then the connections figure: ``--idle`` (default 20,000) TCP connections that send nothing are
opened against the same server, one after another; then a new client asks ``/healthz``. Printed:
how many connections were opened and how many of them the server had closed meanwhile, the new
client's status and time, and the size of the server's log.

Usage: ``python bench/bench_soak.py [--seconds 60]`` (the VR figure is 60 s; the default, 20 s,
keeps a run short). Loopback only; the script stops its server itself. Run as root, it raises
its own open-files limit so that it can hold ``--idle`` sockets.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import random
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from websockets.asyncio.client import connect

PROJECT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
MODELS = ("cmu/right_leg", "cmu/left_leg", "cmu/right_arm", "cmu/left_arm")
TARGETS = {"cmu/right_leg": (1.5, -14.0, 2.0), "cmu/left_leg": (-1.5, -14.0, 2.0),
           "cmu/right_arm": (-3.0, -5.0, 1.0), "cmu/left_arm": (3.0, -5.0, 1.0)}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


def start_server(port: int, log) -> subprocess.Popen:
    iik = Path(sys.executable).with_name("iik")
    command = [str(iik)] if iik.exists() else [sys.executable, "-m", "iik_core.cli"]
    process = subprocess.Popen([*command, "serve", "--models-dir", str(PROJECT / "models"), "--port", str(port)],
                               stdout=log, stderr=subprocess.STDOUT, cwd=PROJECT)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"iik serve exited with {process.returncode}")
        try:
            if httpx.get(f"http://{HOST}:{port}/healthz", timeout=2).status_code == 200:
                return process
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    process.kill()
    raise SystemExit("iik serve was not ready in 180 s")


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


async def rig(url: str, index: int, hz: float, seconds: float, results: dict) -> None:
    """One client: one solve per frame, refined for odd ``index``; round trips into ``results``."""
    model = MODELS[index % len(MODELS)]
    base = TARGETS[model]
    refined = index % 2 == 1
    period = 1.0 / hz
    rtts, sent = [], 0
    async with connect(url, max_size=None, compression=None) as ws:
        start = time.perf_counter()
        next_frame = start + random.random() * period  # rigs do not tick in step
        while True:
            now = time.perf_counter()
            if now - start >= seconds:
                break
            if next_frame > now:
                await asyncio.sleep(next_frame - now)
            phase = 2 * 3.14159 * sent / hz
            target = [base[0] + 0.5 * (phase % 1.0), base[1] + 0.3 * ((phase * 0.7) % 1.0), base[2]]
            message = {"id": sent, "op": "solve", "model": model, "target": target}
            if refined:
                message["refine"] = True
            t0 = time.perf_counter()
            await ws.send(json.dumps(message))
            sent += 1
            try:
                answer = json.loads(await asyncio.wait_for(ws.recv(), timeout=30))
            except TimeoutError:
                break  # counted as lost below
            rtts.append(time.perf_counter() - t0)
            if answer.get("id") != sent - 1 or "result" not in answer:
                results.setdefault("bad", 0)
                results["bad"] += 1
            next_frame = max(next_frame + period, time.perf_counter())
    results.setdefault("rtts", []).extend(rtts)
    results["sent"] = results.get("sent", 0) + sent


def heavy_client(base: str, every: float, seconds: float, budget: int, out) -> None:
    """Its own process (so that reading its big answers does not delay the rigs' measurements):
    the heaviest request the budget allows every ``every`` seconds; (status, seconds) to ``out``."""
    count = max(1, budget // 10_000)
    rng = random.Random(7)
    point = lambda: [rng.uniform(-16, 16), rng.uniform(-16, 16), rng.uniform(-16, 16)]  # noqa: E731
    body = {"targets": [point() for _ in range(count)], "hints": [point() for _ in range(count)],
            "refine": True, "max_iterations": 10_000, "tolerance": 0}
    done = []
    start = time.perf_counter()
    with httpx.Client(timeout=120) as client:
        while time.perf_counter() - start < seconds:
            t0 = time.perf_counter()
            response = client.post(f"{base}/v1/models/cmu/right_leg/solve/batch", json=body)
            done.append((response.status_code, time.perf_counter() - t0))
            time.sleep(max(0.0, every - (time.perf_counter() - t0)))
    out.put(done)


async def soak(port: int, args, heavy: bool) -> dict:
    results: dict = {}
    url = f"ws://{HOST}:{port}/v1/stream"
    tasks = [rig(url, i, args.hz, args.seconds, results) for i in range(args.clients)]
    process = None
    if heavy:
        out = multiprocessing.Queue()
        process = multiprocessing.Process(target=heavy_client, args=(
            f"http://{HOST}:{port}", args.heavy_every, args.seconds, args.budget, out))
        process.start()
    await asyncio.gather(*tasks)
    if process is not None:
        results["heavy"] = out.get(timeout=300)
        process.join(timeout=60)
    return results


def report(name: str, results: dict, deadline: float, rss: tuple[float, float]) -> None:
    rtts = sorted(results.get("rtts", []))
    sent = results.get("sent", 0)
    late = sum(1 for r in rtts if r > deadline)
    q = statistics.quantiles(rtts, n=100) if len(rtts) > 1 else [float("nan")] * 99
    heavy = results.get("heavy", [])
    heavy_text = ", ".join(f"{s} in {t:.2f}s" for s, t in heavy[:6]) + (" …" if len(heavy) > 6 else "")
    print(f"| {name} | {sent} | {len(rtts)} | {sent - len(rtts)} | {q[49] * 1e3:.2f} | {q[98] * 1e3:.2f} | "
          f"{rtts[-1] * 1e3 if rtts else float('nan'):.1f} | {100 * late / max(1, len(rtts)):.3f} % | "
          f"{results.get('bad', 0)} | {rss[0]:.0f} → {rss[1]:.0f} | {heavy_text or '-'} |")


def raise_own_fd_limit(wanted: int) -> int:
    """Open-files limit of this process (and of the server it starts), as high as allowed."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, wanted), max(hard, wanted)))
    except (ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    return resource.getrlimit(resource.RLIMIT_NOFILE)[0]


def idle_connections(port: int, count: int, log_path: Path) -> None:
    held: list[socket.socket] = []
    started = time.perf_counter()
    try:
        _hold_idle(port, count, log_path, held, started)
    finally:
        for sock in held:
            sock.close()


def _hold_idle(port: int, count: int, log_path: Path, held: list, started: float) -> None:
    refused = 0
    for _ in range(count):
        try:
            held.append(socket.create_connection((HOST, port), timeout=5))
        except OSError:
            refused += 1
    opened = time.perf_counter() - started
    closed = 0
    for sock in held:
        sock.setblocking(False)
        try:
            closed += sock.recv(1) == b""
        except BlockingIOError:
            pass
        except OSError:
            closed += 1
    t0 = time.perf_counter()
    try:
        status = httpx.get(f"http://{HOST}:{port}/healthz", timeout=10).status_code
    except httpx.HTTPError as err:
        status = type(err).__name__
    answered = time.perf_counter() - t0
    print(f"\n{len(held)} idle TCP connections opened in {opened:.1f} s ({refused} refused), "
          f"{closed} of them already closed by the server; a new client's /healthz: {status} in "
          f"{answered * 1e3:.1f} ms; server log {log_path.stat().st_size / 1024:.1f} KiB")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each run (the issue's figure: 60)")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--hz", type=float, default=90.0)
    parser.add_argument("--heavy-every", type=float, default=5.0)
    parser.add_argument("--budget", type=int, default=1_000_000, help="the server's IIK_WORK_BUDGET (default's)")
    parser.add_argument("--idle", type=int, default=20_000, help="idle TCP connections for the connections figure")
    args = parser.parse_args()
    limit = raise_own_fd_limit(args.idle + 1024)  # before the server starts: it inherits the limit
    if args.idle > limit - 1024:
        print(f"(open-files limit {limit}: --idle lowered from {args.idle} to {limit - 1024})")
        args.idle = limit - 1024
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(tmp) / "server.log"
        with log_path.open("wb") as log:
            server = start_server(port, log)
        try:
            deadline = 1.0 / args.hz
            print(f"{args.clients} WebSocket clients × {args.hz:g} Hz × {args.seconds:g} s, half refined; "
                  f"deadline {deadline * 1e3:.1f} ms; cores: {os.cpu_count()}\n")
            print("| run | frames sent | answered | lost | p50 ms | p99 ms | max ms | over deadline | bad answers "
                  "| server RSS MiB | heavy requests |")
            print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
            for name, heavy in (("without heavy client", False), ("with heavy client", True)):
                before = rss_mib(server.pid)
                results = asyncio.run(soak(port, args, heavy))
                report(name, results, deadline, (before, rss_mib(server.pid)))
            if args.idle:
                idle_connections(port, args.idle, log_path)
        finally:
            server.terminate()
            server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
