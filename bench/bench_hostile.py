"""A hostile client against one public replica: what it costs the replica and another client.

Starts ``iik serve`` (the shipped models, default settings, one process) on a free port, and a
*victim*: one kept-alive HTTP connection sending a plain solve every 10 ms, each answer's latency
recorded. The attacks run in another process (so that they do not share the victim's
interpreter), one after the other:

1. **label flood**: 8 connections send solves for models that do not exist, each with a fresh
   4,000-character name, as fast as the server answers (``--flood-seconds``, 15 s);
2. **scrapes**: ``GET /metrics`` 20 times in a row, each one timed;
3. **stream flood**: one client address (127.0.0.2) opens up to ``--streams`` (15,000) idle
   WebSocket streams, 64 handshakes at a time, and holds them; then 60 more addresses do the
   same, 256 streams each, past the connection limit; every answer to an upgrade is counted by
   its status, and an HTTP request is sent while they are held.

Printed for each phase: the victim's p50, p99 and worst latency against the quiet run before
the attacks, and the server's resident memory against its start. The bars: memory at most
+20 MB, a scrape at most 100 ms, the victim's p99 within 2 ms of the quiet run.

    .venv/bin/python bench/bench_hostile.py [--flood-seconds 15] [--streams 15000]
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import multiprocessing
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

PROJECT = Path(__file__).resolve().parents[1]
IIK = Path(sys.executable).with_name("iik")
TARGET = b'{"target": [1.5, -14.0, 2.0]}'
VICTIM_PERIOD = 0.01


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def start_server(port: int, log: Path) -> subprocess.Popen:
    process = subprocess.Popen([str(IIK), "serve", "--models-dir", str(PROJECT / "models"), "--port", str(port)],
                               stdout=log.open("wb"), stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        try:
            ready = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2)
            if ready.status_code == 200 and "warming" not in ready.json():
                return process
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    process.kill()
    raise SystemExit(f"iik serve did not become ready; see {log}")


class Victim(threading.Thread):
    """One client's plain solves, every VICTIM_PERIOD, with each answer's (time, latency, status)."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url, self.samples, self.stop = url, [], threading.Event()

    def run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as client:
            while not self.stop.is_set():
                started = time.perf_counter()
                try:
                    status = client.post("/v1/models/cmu/right_leg/solve", content=TARGET,
                                         headers={"content-type": "application/json"}).status_code
                except httpx.HTTPError:
                    status = 0
                self.samples.append((started, time.perf_counter() - started, status))
                time.sleep(max(0.0, VICTIM_PERIOD - (time.perf_counter() - started)))

    def window(self, start: float, end: float) -> np.ndarray:
        return np.array([(latency, status) for t, latency, status in self.samples if start <= t < end])


def summary(rows: np.ndarray) -> str:
    if len(rows) == 0:
        return "no requests"
    ms = rows[:, 0] * 1000
    failed = int(np.sum(rows[:, 1] != 200))
    return (f"{len(rows)} solves, p50 {np.percentile(ms, 50):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms, "
            f"worst {ms.max():.1f} ms, {failed} not 200")


def p99(rows: np.ndarray) -> float:
    return float(np.percentile(rows[:, 0] * 1000, 99)) if len(rows) else float("nan")


# --- the attacker (another process) -------------------------------------------------------------

async def _flood_connection(port: int, until: float, counts: list) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        while time.monotonic() < until:
            name = secrets.token_hex(1000)  # 2,000 characters, twice: SKELETON/LIMB of 4,000
            writer.write(b"POST /v1/models/%s/%s/solve HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
                         b"content-length: %d\r\n\r\n%s" % (name.encode(), name.encode(), len(TARGET), TARGET))
            head = await reader.readuntil(b"\r\n\r\n")
            length = int(head.split(b"content-length: ", 1)[1].split(b"\r\n", 1)[0])
            await reader.readexactly(length)
            counts[0] += 1
    finally:
        writer.close()


def label_flood(port: int, seconds: float, result) -> None:
    counts = [0]

    async def main() -> None:
        until = time.monotonic() + seconds
        await asyncio.gather(*(_flood_connection(port, until, counts) for _ in range(8)))

    asyncio.run(main())
    result.put(counts[0])


async def _open_stream(port: int, address: str, held: list, statuses: dict) -> None:
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port, local_addr=(address, 0))
    except OSError as err:
        statuses[f"connect: {err.strerror}"] = statuses.get(f"connect: {err.strerror}", 0) + 1
        return
    key = base64.b64encode(os.urandom(16))
    writer.write(b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: " + key + b"\r\nSec-WebSocket-Version: 13\r\n\r\n")
    try:
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 30)
        status = head.split(b" ", 2)[1].decode()
    except (asyncio.IncompleteReadError, asyncio.TimeoutError, ConnectionError):
        status = "closed"
    statuses[status] = statuses.get(status, 0) + 1
    if status == "101":
        held.append(writer)
    else:
        writer.close()


def stream_flood(port: int, plan: list[tuple[str, int]], hold: float, result, ready) -> None:
    """Opens ``count`` streams from each ``address`` of ``plan``; holds them ``hold`` seconds."""
    held: list = []
    statuses: dict = {}

    async def main() -> None:
        started = time.monotonic()
        gate = asyncio.Semaphore(64)

        async def one(address: str) -> None:
            async with gate:
                await _open_stream(port, address, held, statuses)

        await asyncio.gather(*(one(address) for address, count in plan for _ in range(count)))
        ready.put((time.monotonic() - started, dict(statuses), len(held)))
        await asyncio.sleep(hold)
        for writer in held:
            writer.close()

    asyncio.run(main())
    result.put(statuses)


# --- the run --------------------------------------------------------------------------------------

def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--flood-seconds", type=float, default=15.0)
    parser.add_argument("--streams", type=int, default=15_000)
    args = parser.parse_args()
    port = free_port()
    log = Path(os.environ.get("TMPDIR", "/tmp")) / f"bench-hostile-{port}.log"
    server = start_server(port, log)
    url = f"http://127.0.0.1:{port}"
    victim = Victim(url)
    ctx = multiprocessing.get_context("spawn")
    try:
        victim.start()
        time.sleep(1.0)
        base_rss = rss_mb(server.pid)
        t0 = time.perf_counter()
        time.sleep(10.0)
        quiet = victim.window(t0, time.perf_counter())
        print(f"load average {Path('/proc/loadavg').read_text().split()[:3]}; server RSS at start {base_rss:.0f} MB")
        print(f"quiet:         {summary(quiet)}")

        results = ctx.Queue()
        t1 = time.perf_counter()
        flood = ctx.Process(target=label_flood, args=(port, args.flood_seconds, results))
        flood.start()
        flood.join()
        requests = results.get()
        t2 = time.perf_counter()
        print(f"label flood:   {requests} requests with 4,000-character model names in {t2 - t1:.1f} s; "
              f"victim {summary(victim.window(t1, t2))} (p99 {p99(victim.window(t1, t2)) - p99(quiet):+.2f} ms "
              f"against quiet); RSS {rss_mb(server.pid) - base_rss:+.1f} MB")

        scrapes = []
        with httpx.Client(base_url=url, timeout=120) as client:
            size = 0
            for _ in range(20):
                started = time.perf_counter()
                size = len(client.get("/metrics").content)
                scrapes.append(time.perf_counter() - started)
        t3 = time.perf_counter()
        print(f"scrapes:       20 of {size:,} bytes, slowest {max(scrapes) * 1000:.1f} ms, median "
              f"{np.median(scrapes) * 1000:.1f} ms; victim {summary(victim.window(t2, t3))} "
              f"(p99 {p99(victim.window(t2, t3)) - p99(quiet):+.2f} ms); RSS {rss_mb(server.pid) - base_rss:+.1f} MB")

        for name, plan in (("one address", [("127.0.0.2", args.streams)]),
                           ("61 addresses", [(f"127.0.1.{i}", 256) for i in range(1, 62)])):
            ready = ctx.Queue()
            t4 = time.perf_counter()
            attack = ctx.Process(target=stream_flood, args=(port, plan, 8.0, results, ready))
            attack.start()
            seconds, statuses, held = ready.get(timeout=600)
            t5 = time.perf_counter()
            rss_held = rss_mb(server.pid) - base_rss
            time.sleep(3.0)
            during = time.perf_counter()
            answer = httpx.get(f"{url}/v1/models", timeout=30)
            kind = answer.headers.get("content-type", "")
            attack.join()
            results.get()
            t6 = time.perf_counter()
            print(f"streams from {name}: {sum(n for _, n in plan):,} upgrades in {seconds:.1f} s: {statuses}; "
                  f"{held} held; RSS {rss_held:+.1f} MB while held; an HTTP request meanwhile: "
                  f"{answer.status_code} {kind}; victim {summary(victim.window(t4, t6))} while opening "
                  f"and holding (p99 {p99(victim.window(t4, t6)) - p99(quiet):+.2f} ms), "
                  f"{summary(victim.window(t5, during))} while held")
            time.sleep(2.0)
        print(f"RSS at the end {rss_mb(server.pid) - base_rss:+.1f} MB against the start")
    finally:
        victim.stop.set()
        server.terminate()
        server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
