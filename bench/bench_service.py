"""Load benchmark of the pose service against the floor of its stack, in one run.

Started here, each as its own process on loopback:

* the service as users start it: ``iik serve`` with default settings and the shipped models
  (only the port is chosen, so the run does not collide with a server already running, and the
  batch limit raised to 100,000 for the clip);
* the HTTP floor: a bare FastAPI app (no middleware, no access log) whose one POST validates
  a 3-vector and answers ``{"ok": true}``;
* the WebSocket floor: a bare WebSocket echo;
* each floor twice: on uvicorn's default install (h11, asyncio) and on httptools + uvloop (what
  the service itself runs on where they are installed), so that the service is compared both
  with what a default install gives and with the fastest stack a user could run.

Measured:

* HTTP throughput and latency (wrk with a Lua POST script when ``wrk`` is installed, else a
  raw asyncio keep-alive client) of each request shape an engine sends (:data:`HTTP_SHAPES`: a
  bare target; ``refine``, ``orientation``, ``hint``, ``previous``, ``limb_length``,
  ``tolerance`` and ``max_iterations``; candidates; refine) against the no-op floors, at 1 and
  8 connections. Within a round the default-install floor is measured before the first shape
  and after every shape, and each shape's ratio is taken against the floor measured just before
  and just after it (this shared machine's speed drifts within seconds); the table gives the
  median round's requests/s and the median and lowest of the rounds' ratios;
* WebSocket round trip (sequential, one message in flight): one solve vs the echo of the
  same message, plus the four limbs of one VR frame in one array message; a tracked solve (a
  ``track`` following a smoothly moving target, frame after frame) and a 6-DOF solve
  (position and orientation, refined), each against the echo floor of the same run (and
  against the fast echo measured just before and after it in its own round); for
  reference, a bare endpoint in the echo's process that parses, calls the core and encodes
  (what the answer costs without any of the service's code);
* the server's CPU time per tracked WebSocket message (every thread's, from
  ``/proc/PID/task/*/schedstat``): one process serves both the service's stream and the bare
  endpoint calling the core for the same frames (the service's application with that endpoint
  added), pinned with the bench's client to one CPU meanwhile; the difference is what the
  service's own code costs a frame;
* batches: 1,000 targets as full JSON Solutions, as ``dofs`` only and as ``.npy``; a clip of
  100,000 targets, ``dofs`` only, as JSON and as ``.npy``: the ``Server-Timing`` solve time
  and the whole HTTP answer (request sent to last byte received);
* start-up, first, with nothing else running: from starting ``iik serve`` to its first plain
  solve answer (a POST polled every 20 ms) cold, with ``NUMBA_CACHE_DIR`` a fresh empty
  directory (numba then reads and writes only there, never the checkout's ``__pycache__``, so
  no stale cache helps), and until its background warm-up is over (``/readyz`` lists nothing
  warming); then warm, the same again with the cache that run filled; the resident memory
  (VmRSS) of the single process and, with ``--workers 2``, of the parent and of each worker,
  once every process has finished its warm-up.

Usage (from the project root):
``python bench/bench_service.py [--quick] [--start-only | --ws-only | --http-only]``;
``--ws-only`` runs only the WebSocket round trips and CPU times (the service, once its
background warm-up is over, and the two echo floors), ``--http-only`` only the HTTP request
shapes, without the start-up and batch sections.
Loopback only; every loop is bounded and the script stops its servers by itself.
"""

import argparse
import asyncio
import json
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
MODEL = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
SOLVE_BODY = json.dumps({"target": TARGET})
FRAME_MODELS = ("cmu/right_leg", "cmu/left_leg", "cmu/right_arm", "cmu/left_arm")

# The figures the service is held to (ratios to the floors of the same run).
HTTP_VS_DEFAULT_MIN = 1.5  # every request shape's requests/s over the default-install no-op
HTTP_VS_FAST_MIN = 0.9  # the bare target's requests/s over the httptools + uvloop no-op
TRACKED_CPU_OVER_CORE_US_MAX = 15.0  # server CPU per tracked message, service minus bare core endpoint
WS_VS_DEFAULT_ECHO_MAX = 0.85  # one solve's round trip p50 over the default-install echo
FRAME_VS_DEFAULT_ECHO_MAX = 1.0  # four limbs in one message
TRACKED_VS_ECHO_MAX = 1.3  # a tracked solve
BATCH_WHOLE_MS_MAX = 8.0  # 1,000 full Solutions, request sent to last byte received
CLIP_WHOLE_MS_MAX = 1000.0  # 100,000 targets, dofs only
CLIP_FRAMES = 100_000
COLD_START_S_MAX = 15.0  # `iik serve` to its first answer, empty numba cache
WARM_START_S_MAX = 2.0  # the same with the cache filled
PARENT_RSS_MB_MAX = 80.0  # the parent of `--workers 2`
WORKER_RSS_VS_SINGLE_MAX = 1.1  # each worker near the single process
START_TIMEOUT = 300.0  # seconds any start-up wait may take (a cold compile on a busy machine)

# How each floor is served: uvicorn's default install, and its fast parts.
FLOOR_STACKS = {
    "default": ["--http", "h11", "--loop", "asyncio", "--ws", "websockets-sansio"],
    "fast": ["--http", "httptools", "--loop", "uvloop", "--ws", "websockets-sansio"],
}


# --- the floor apps (imported by uvicorn from this file) --------------------------------------

def floor_http_app():
    from typing import Annotated

    from fastapi import FastAPI
    from pydantic import BaseModel, Field

    class Target(BaseModel):
        target: Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=3, max_length=3)]

    app = FastAPI()

    @app.post("/noop")
    async def noop(body: Target):
        return {"ok": True}

    return app


def floor_ws_app():
    from fastapi import FastAPI, WebSocket, WebSocketDisconnect

    from iik_core.model_file import load_model
    from iik_core.solver import Solver

    skeleton, limb = MODEL.split("/")
    solver = Solver(load_model(PROJECT / "models" / skeleton / f"{limb}.iikm"))
    solver.solve(TARGET)  # compile / load the kernels before the first message
    app = FastAPI()

    @app.websocket("/echo")
    async def echo(websocket: WebSocket):
        await websocket.accept()
        try:
            while True:
                await websocket.send_text(await websocket.receive_text())
        except WebSocketDisconnect:
            pass

    _add_core_endpoints(app, solver)
    return app


def service_and_core_app():
    """The service's application (default settings, the shipped models, behind its lane) with
    the bare core endpoints added: in one process, the CPU time per message of its stream and
    of the bare endpoint differ only by the service's own code (the process, its heap, its
    settings and its stack are the same)."""
    from service.app import create_app
    from service.lane import with_lane
    from service.settings import Settings

    app = create_app(Settings(models_dir=PROJECT / "models"))
    _add_core_endpoints(app, app.state.registry.get(MODEL).solver)
    return with_lane(app)


def _add_core_endpoints(app, solver) -> None:
    from fastapi import WebSocket, WebSocketDisconnect

    from iik_core.serialize import solution_to_dict
    from service import codec

    @app.websocket("/core")
    async def core_only(websocket: WebSocket):
        """Not a floor, a reference: the core's cost per answer without any service code."""
        await websocket.accept()
        try:
            while True:
                request = codec.loads(await websocket.receive_text())
                result = solution_to_dict(solver.limb, solver.solve(request["target"]))
                await websocket.send_text(codec.dumps({"id": request["id"], "result": result}).decode())
        except WebSocketDisconnect:
            pass

    @app.websocket("/core-tracked")
    async def core_tracked(websocket: WebSocket):
        """The same for a tracked frame: each answer moves on from the last one's dofs."""
        await websocket.accept()
        previous = None
        try:
            while True:
                request = codec.loads(await websocket.receive_text())
                solution = solver.solve(request["target"], True, previous=previous)
                previous = solution.dofs
                result = solution_to_dict(solver.limb, solution)
                await websocket.send_text(codec.dumps({"id": request["id"], "result": result}).decode())
        except WebSocketDisconnect:
            pass


# --- processes -------------------------------------------------------------------------------

@dataclass
class Process:
    name: str
    url: str
    popen: subprocess.Popen
    log: Path

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=5)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


def clean_env() -> dict:
    """The environment without IIK_* settings: the service runs with its defaults."""
    return {k: v for k, v in os.environ.items() if not k.startswith("IIK_")}


def start(name: str, command: list[str], port: int, logs: Path, cwd: Path, env: dict | None = None) -> Process:
    log = logs / f"{name}.log"
    with log.open("wb") as out:
        popen = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, cwd=cwd,
                                 env={**clean_env(), **(env or {})})
    return Process(name, f"http://{HOST}:{port}", popen, log)


def start_service(logs: Path) -> Process:
    port = free_port()
    iik = Path(sys.executable).with_name("iik")
    command = [str(iik)] if iik.exists() else [sys.executable, "-m", "iik_core.cli"]
    # The one setting changed: a clip of 100,000 frames is over the default batch limit (10,000).
    return start("service", [*command, "serve", "--port", str(port)], port, logs, PROJECT,
                 {"IIK_BATCH_LIMIT": str(CLIP_FRAMES)})


def start_floor(name: str, factory: str, stack: str, logs: Path) -> Process:
    port = free_port()
    command = [sys.executable, "-m", "uvicorn", f"bench_service:{factory}", "--factory", "--app-dir",
               str(Path(__file__).resolve().parent), "--host", HOST, "--port", str(port),
               "--no-access-log", "--log-level", "warning", "--ws-per-message-deflate", "false",
               *FLOOR_STACKS[stack]]
    return start(name, command, port, logs, PROJECT)


def wait_listening(process: Process, timeout: float = 180.0) -> None:
    port = int(process.url.rsplit(":", 1)[1])
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.popen.poll() is not None:
            raise SystemExit(f"{process.name} exited early:\n{process.log.read_text(errors='replace')}")
        try:
            with socket.create_connection((HOST, port), timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise SystemExit(f"{process.name} did not start listening in {timeout:.0f} s")


# --- HTTP load -------------------------------------------------------------------------------

@dataclass
class Load:
    rps: float
    p50_ms: float
    p99_ms: float


WRK_SCRIPT = """wrk.method = "POST"
wrk.body = '%s'
wrk.headers["Content-Type"] = "application/json"
"""
_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


def wrk_load(url: str, connections: int, seconds: float, script: Path) -> Load:
    out = subprocess.run(
        ["wrk", "-t1", f"-c{connections}", f"-d{seconds:.0f}s", "--latency", "-s", str(script), url],
        capture_output=True, text=True, timeout=seconds + 30,
    ).stdout
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))

    def percentile(p: str) -> float:
        value, unit = re.search(rf"^\s+{p}%\s+([\d.]+)(us|ms|s)\s*$", out, re.M).groups()
        return float(value) * _UNITS[unit]

    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    if errors:
        raise SystemExit(f"wrk saw {errors.group(1)} error answers from {url}")
    return Load(rps, percentile("50"), percentile("99"))


async def _client_loop(host: str, port: int, request: bytes, stop_at: float, latencies: list) -> None:
    reader, writer = await asyncio.open_connection(host, port)
    try:
        while time.perf_counter() < stop_at:
            start_time = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            if not head.startswith(b"HTTP/1.1 200"):
                raise SystemExit(f"error answer: {head[:80]!r}")
            length = int(re.search(rb"content-length: (\d+)", head, re.I).group(1))
            await reader.readexactly(length)
            latencies.append((time.perf_counter() - start_time) * 1000)
    finally:
        writer.close()


def asyncio_load(url: str, connections: int, seconds: float, body: str) -> Load:
    """Fallback when wrk is missing: raw keep-alive HTTP/1.1 on asyncio streams."""
    host, port, path = re.match(r"http://([^:/]+):(\d+)(/.*)", url).groups()
    request = (f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
               f"Content-Length: {len(body)}\r\n\r\n{body}").encode()

    async def run() -> list[float]:
        latencies: list[float] = []
        stop_at = time.perf_counter() + seconds
        await asyncio.gather(*(_client_loop(host, int(port), request, stop_at, latencies) for _ in range(connections)))
        return latencies

    latencies = asyncio.run(run())
    latencies.sort()
    return Load(len(latencies) / seconds, latencies[len(latencies) // 2], latencies[int(len(latencies) * 0.99)])


def http_shapes() -> list[tuple[str, str, dict]]:
    """(label, route, body) of each request shape measured over HTTP, all for cmu/right_leg.

    The values are the schemas' documented examples: ``ORIENTATION_EXAMPLE`` and
    ``PREVIOUS_EXAMPLE`` are the leg's own refined answer for TARGET (the foot's orientation
    and the dofs), ``HINT_EXAMPLE`` puts the knee forward of where that answer has it, and the
    ``limb_length`` target is TARGET for a leg of 0.9 (metres, say).
    """
    from service.schemas import HINT_EXAMPLE, ORIENTATION_EXAMPLE, PREVIOUS_EXAMPLE

    near = [1.6, -14.0, 2.1]  # the next frame of a foot that was at TARGET
    scaled = [0.083, -0.774, 0.111]
    return [
        ("solve: target only", "solve", {"target": TARGET}),
        ("solve: refine", "solve", {"target": TARGET, "refine": True}),
        ("solve: refine, tolerance, max_iterations", "solve",
         {"target": TARGET, "refine": True, "tolerance": 0.005, "max_iterations": 50}),
        ("solve: orientation", "solve", {"target": TARGET, "orientation": ORIENTATION_EXAMPLE}),
        ("solve: refine, orientation, orientation_weight", "solve",
         {"target": TARGET, "refine": True, "orientation": ORIENTATION_EXAMPLE, "orientation_weight": 0.5}),
        ("solve: hint, hint_weight", "solve", {"target": TARGET, "hint": HINT_EXAMPLE, "hint_weight": 0.5}),
        ("solve: refine, hint, hint_weight", "solve",
         {"target": TARGET, "refine": True, "hint": HINT_EXAMPLE, "hint_weight": 0.5}),
        ("solve: previous (tracked)", "solve", {"target": near, "previous": PREVIOUS_EXAMPLE}),
        ("solve: previous, orientation", "solve",
         {"target": near, "previous": PREVIOUS_EXAMPLE, "orientation": ORIENTATION_EXAMPLE}),
        ("solve: limb_length", "solve", {"target": scaled, "limb_length": 0.9}),
        ("solve: refine, limb_length", "solve", {"target": scaled, "refine": True, "limb_length": 0.9}),
        ("candidates", "candidates", {"target": TARGET}),
        ("candidates: max_candidates 4", "candidates", {"target": TARGET, "max_candidates": 4}),
        ("refine", "refine", {"target": near, "dofs": PREVIOUS_EXAMPLE}),
        ("refine: orientation", "refine", {"target": near, "dofs": PREVIOUS_EXAMPLE, "orientation": ORIENTATION_EXAMPLE}),
    ]


@dataclass
class ShapeLoad:
    """One shape's runs over the rounds, and each run's ratio to the floors of its own round."""

    loads: list[Load]
    vs_default: list[float]  # to the default-install floor measured just before and just after it
    vs_fast: list[float]  # to the httptools + uvloop floor measured at the start of its round

    @property
    def median(self) -> Load:
        return _median_round(self.loads)


def http_rounds(floors: dict[str, Process], service: Process, connections: int, seconds: float, rounds: int,
                work: Path, shapes: list[tuple[str, str, dict]]) -> dict:
    """Each round: the fast floor, then the default floor, then each shape followed by the
    default floor again. Returns the floors' runs and each shape's :class:`ShapeLoad`."""
    use_wrk = shutil.which("wrk") is not None

    def load(url: str, body: str, name: str) -> Load:
        if not use_wrk:
            return asyncio_load(url, connections, seconds, body)
        script = work / f"post-{name}.lua"
        if not script.exists():
            script.write_text(WRK_SCRIPT % body)
        return wrk_load(url, connections, seconds, script)

    floor_urls = {name: floor.url + "/noop" for name, floor in floors.items()}
    found = {"floors": {name: [] for name in floors},
             "shapes": {label: ShapeLoad([], [], []) for label, _, _ in shapes}}
    for _ in range(rounds):
        fast = load(floor_urls["fast"], SOLVE_BODY, "floor")
        before = load(floor_urls["default"], SOLVE_BODY, "floor")
        found["floors"]["fast"].append(fast)
        found["floors"]["default"].append(before)
        for i, (label, route, body) in enumerate(shapes):
            got = load(f"{service.url}/v1/models/{MODEL}/{route}", json.dumps(body), f"shape-{i}")
            after = load(floor_urls["default"], SOLVE_BODY, "floor")
            found["floors"]["default"].append(after)
            shape = found["shapes"][label]
            shape.loads.append(got)
            shape.vs_default.append(got.rps / (0.5 * (before.rps + after.rps)))
            shape.vs_fast.append(got.rps / fast.rps)
            before = after
    return found


def _median_round(loads: list[Load]) -> Load:
    return sorted(loads, key=lambda load: load.rps)[len(loads) // 2]


def http_table(http: dict, shapes: list[tuple[str, str, dict]]) -> list[str]:
    lines = ["| HTTP POST (cmu/right_leg) | connections | requests/s | p50 ms | p99 ms "
             "| / default floor, median (lowest) | / fast floor |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for connections, found in http.items():
        for name, label in FLOOR_LABELS.items():
            load = _median_round(found["floors"][name])
            lines.append(f"| {label} | {connections} | {load.rps:,.0f} | {load.p50_ms:.3f} | {load.p99_ms:.3f} | | |")
        for label, _, _ in shapes:
            shape = found["shapes"][label]
            load, low = shape.median, min(shape.vs_default)
            lines.append(f"| {label} | {connections} | {load.rps:,.0f} | {load.p50_ms:.3f} | {load.p99_ms:.3f} "
                         f"| {statistics.median(shape.vs_default):.2f} ({low:.2f}) "
                         f"| {statistics.median(shape.vs_fast):.2f} |")
    return lines


def http_figures(http: dict, shapes: list[tuple[str, str, dict]]) -> list[str]:
    lines, missed = [], []
    for connections, found in http.items():
        for label, _, _ in shapes:
            ratio = statistics.median(found["shapes"][label].vs_default)
            if ratio < HTTP_VS_DEFAULT_MIN:
                missed.append(f"{label} at {connections} ({ratio:.2f})")
        plain = statistics.median(found["shapes"][shapes[0][0]].vs_fast)
        lines.append(f"- HTTP {shapes[0][0]} requests/s / {FLOOR_LABELS['fast']} at {connections} connection(s): "
                     f"{plain:.2f} (target >= {HTTP_VS_FAST_MIN}): {verdict(plain >= HTTP_VS_FAST_MIN)}")
    count = len(shapes) * len(http)
    lines.insert(0, f"- HTTP request shapes at >= {HTTP_VS_DEFAULT_MIN}x the default-install no-op floor "
                    f"(median of rounds): {count - len(missed)} of {count}: {verdict(not missed)}"
                    + (f"; below: {', '.join(missed)}" if missed else ""))
    return lines


# --- WebSocket round trips ---------------------------------------------------------------------

def ws_round_trips(url: str, messages: str | list[str], count: int, warm_up: int = 300) -> tuple[float, float]:
    """p50 and p99 (ms) of ``count`` sequential round trips; a list of messages is sent in turn."""
    from websockets.sync.client import connect

    cycle = [messages] if isinstance(messages, str) else messages
    with connect(url, compression=None, max_size=None) as ws:
        for i in range(warm_up):
            ws.send(cycle[i % len(cycle)])
            ws.recv()
        times = []
        for i in range(count):
            message = cycle[(warm_up + i) % len(cycle)]
            start_time = time.perf_counter()
            ws.send(message)
            answer = ws.recv()
            times.append((time.perf_counter() - start_time) * 1000)
    if '"error"' in answer[:200]:
        raise SystemExit(f"{url} answered an error: {answer[:300]}")
    times.sort()
    return times[len(times) // 2], times[int(len(times) * 0.99)]


def tracked_messages(frames: int = 240) -> list[str]:
    """One track's frames: the target goes round a circle of 1.5 units (about a tenth of the
    leg) in ``frames`` steps, so every frame moves on from the last answer."""
    import math

    out = []
    for i in range(frames):
        angle = 2.0 * math.pi * i / frames
        target = [TARGET[0] + 1.5 * math.cos(angle), TARGET[1], TARGET[2] + 1.5 * math.sin(angle)]
        out.append(json.dumps({"id": i, "op": "solve", "model": MODEL, "target": target, "track": "bench"}))
    return out


def six_dof_message() -> str:
    """A refined solve for a neuron's end-effector orientation, its position moved 1 % of the limb."""
    from iik_core.model_file import load_model

    skeleton, limb = MODEL.split("/")
    model = load_model(PROJECT / "models" / skeleton / f"{limb}.iikm")
    table, neuron = model.fk_table, 100
    target = (table.end_effectors[neuron] + 0.01 * model.limb.limb_length).tolist()
    return json.dumps({"id": 1, "op": "solve", "model": MODEL, "target": target,
                       "orientation": table.orientations[neuron].tolist(), "refine": True})


def ws_rounds(echoes: dict[str, Process], service: Process, count: int, rounds: int) -> dict:
    def ws(process: Process, path: str) -> str:
        return "ws" + process.url.removeprefix("http") + path

    stream_url = ws(service, "/v1/stream")
    single = json.dumps({"id": 1, "op": "solve", "model": MODEL, "target": TARGET})
    frame = json.dumps([{"id": i, "op": "solve", "model": m, "target": TARGET} for i, m in enumerate(FRAME_MODELS)])
    tracked, six_dof = tracked_messages(), six_dof_message()
    runs: dict[str, list] = {"echo default": [], "echo fast": [], "core": [], "core tracked": [], "solve": [],
                             "frame": [], "tracked": [], "6dof": []}
    paired: dict[str, list[float]] = {"tracked": [], "6dof": []}
    for _ in range(rounds):
        for name, echo in echoes.items():
            runs[f"echo {name}"].append(ws_round_trips(ws(echo, "/echo"), single, count))
        runs["core"].append(ws_round_trips(ws(echoes["fast"], "/core"), single, count))
        runs["core tracked"].append(ws_round_trips(ws(echoes["fast"], "/core-tracked"), tracked, count))
        runs["solve"].append(ws_round_trips(stream_url, single, count))
        runs["frame"].append(ws_round_trips(stream_url, frame, count // 2))
        runs["tracked"].append(ws_round_trips(stream_url, tracked, count))
        runs["6dof"].append(ws_round_trips(stream_url, six_dof, count // 2))
        # This shared machine's speed drifts within seconds: each round's ratio is taken against
        # the fast echo measured just before and just after that round's service runs.
        after = ws_round_trips(ws(echoes["fast"], "/echo"), single, count)
        floor = 0.5 * (runs["echo fast"][-1][0] + after[0])
        for name in paired:
            paired[name].append(runs[name][-1][0] / floor)
    out = {name: sorted(found)[len(found) // 2] for name, found in runs.items()}  # the median run by p50
    out["paired"] = {name: sorted(ratios) for name, ratios in paired.items()}
    return out


def _cpu_ns(pid: int) -> int:
    """Nanoseconds on a CPU so far, summed over the process's threads (``/proc/PID/task/*/schedstat``)."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            total += int((task / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):  # a thread that ended meanwhile
            continue
    return total


def _pin(pids: list[int], cpu: int) -> dict[int, set[int]]:
    """Every thread of ``pids`` onto ``cpu``; returns each thread's CPUs before, to restore."""
    before = {}
    for pid in pids:
        for task in Path(f"/proc/{pid}/task").iterdir():
            tid = int(task.name)
            try:
                before[tid] = os.sched_getaffinity(tid)
                os.sched_setaffinity(tid, {cpu})
            except OSError:  # gone meanwhile
                continue
    return before


def _unpin(before: dict[int, set[int]]) -> None:
    for tid, cpus in before.items():
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:
            continue


def _cpu_per_message(pid: int, url: str, messages: list[str], count: int, warm_up: int = 300) -> float:
    """Microseconds of ``pid``'s CPU time per message over ``count`` sequential round trips."""
    from websockets.sync.client import connect

    with connect(url, compression=None, max_size=None) as ws:
        for i in range(warm_up):
            ws.send(messages[i % len(messages)])
            ws.recv()
        before = _cpu_ns(pid)
        for i in range(count):
            ws.send(messages[(warm_up + i) % len(messages)])
            answer = ws.recv()
        used = _cpu_ns(pid) - before
    if '"error"' in answer[:200]:
        raise SystemExit(f"{url} answered an error: {answer[:300]}")
    return used / count / 1000


def ws_cpu(work: Path, count: int, runs: int) -> dict[str, list[float]]:
    """The server's CPU time per tracked message (µs), in one process serving both the
    service's stream and the bare endpoint calling the core for the same frames
    (:func:`service_and_core_app`, on the fast floors' stack): ``runs`` pairs of runs, with that
    process and this one on one CPU meanwhile."""
    if not hasattr(os, "sched_setaffinity") or not Path("/proc/self/task").is_dir():
        return {}
    server = start_floor("service-and-core", "service_and_core_app", "fast", work)
    try:
        wait_listening(server)
        _wait_ready(server)
        tracked = tracked_messages()
        base = "ws" + server.url.removeprefix("http")
        targets = {"service": base + "/v1/stream", "core": base + "/core-tracked"}
        out: dict[str, list[float]] = {"service": [], "core": []}
        pinned = _pin([server.popen.pid, os.getpid()], max(os.sched_getaffinity(0)))
        try:
            for run in range(runs):
                # In turn, which goes first: a drift of the machine's speed then favours neither.
                for name in ("service", "core") if run % 2 == 0 else ("core", "service"):
                    out[name].append(_cpu_per_message(server.popen.pid, targets[name], tracked, count))
        finally:
            _unpin(pinned)
        return out
    finally:
        server.stop()


def _wait_ready(process: Process) -> None:
    """Until the service's /readyz lists nothing still warming up."""
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{process.url}/readyz", timeout=10) as answer:
                if "warming" not in json.loads(answer.read()):
                    return
        except (urllib.error.URLError, ConnectionError):
            pass
        time.sleep(0.2)
    raise SystemExit(f"{process.name} was still warming up after {START_TIMEOUT:.0f} s")


# --- batch of 1,000 ----------------------------------------------------------------------------

NPY = "application/x-npy"
# (label, targets, extra body fields, Accept, timed requests): the batch and clip forms measured.
BATCH_FORMS = (
    ("1,000 targets, full Solutions, JSON", 1000, {}, "application/json", 1.0),
    ("1,000 targets, dofs only, JSON", 1000, {"fields": ["dofs"]}, "application/json", 1.0),
    ("1,000 targets, every numeric field, npy", 1000, {}, NPY, 1.0),
    ("100,000 targets (a clip, untracked), dofs only, JSON", CLIP_FRAMES, {"fields": ["dofs"]}, "application/json", 0.1),
    ("100,000 targets (a clip, untracked), dofs only, npy", CLIP_FRAMES, {"fields": ["dofs"]}, NPY, 0.1),
)


def batch_timings(service: Process, requests: int, warm_up: int = 5) -> dict:
    """Per form: Server-Timing p50/p90, whole answer p50/p90 (request sent to last byte), bytes."""
    import httpx
    import numpy as np

    rng = np.random.default_rng(0)
    out = {}
    with httpx.Client(base_url=service.url, timeout=120) as client:
        for label, count, extra, accept, share in BATCH_FORMS:
            targets = (rng.normal(size=(count, 3)) * 3.0 + [0.0, -12.0, 1.0]).tolist()
            body = json.dumps({"targets": targets, **extra}).encode()
            solve_ms, whole_ms = [], []
            timed = max(3, int(requests * share))
            for i in range(max(1, int(warm_up * share)) + timed):
                start_time = time.perf_counter()
                response = client.post(f"/v1/models/{MODEL}/solve/batch", content=body,
                                       headers={"content-type": "application/json", "accept": accept})
                elapsed = (time.perf_counter() - start_time) * 1000
                if response.status_code != 200:
                    raise SystemExit(f"batch answered {response.status_code}: {response.text[:300]}")
                whole_ms.append(elapsed)
                solve_ms.append(float(response.headers["server-timing"].split("dur=")[1]))
            out[label] = {"solve": _p50_p90(solve_ms[-timed:]), "whole": _p50_p90(whole_ms[-timed:]),
                          "bytes": len(response.content)}
    return out


def _p50_p90(values: list[float]) -> tuple[float, float]:
    values = sorted(values)
    return statistics.median(values), values[int(len(values) * 0.9)]


# --- start-up and memory ----------------------------------------------------------------------

@dataclass
class Start:
    first_answer_s: float  # `iik serve` started -> first plain solve answered
    warm_s: float  # -> /readyz lists nothing warming (every process, with workers)
    rss_mb: dict[str, float]  # per process: "single", or "parent", "worker 1", ...


def start_timed(logs: Path, name: str, cache: Path, workers: int = 1) -> Start:
    """One ``iik serve`` with ``cache`` as its numba cache, timed to its first answer and to the
    end of its warm-up, its processes' memory read then; stopped before returning."""
    port = free_port()
    iik = Path(sys.executable).with_name("iik")
    command = [str(iik)] if iik.exists() else [sys.executable, "-m", "iik_core.cli"]
    started = time.perf_counter()
    process = start(name, [*command, "serve", "--port", str(port), "--workers", str(workers)], port, logs, PROJECT,
                    {"NUMBA_CACHE_DIR": str(cache)})
    try:
        first = _first_answer(process) - started
        _wait_log(process, "warm-up done", workers)
        warm = time.perf_counter() - started
        time.sleep(0.5)  # the warm-up thread's last objects freed
        return Start(first, warm, _memory(process.popen.pid, workers))
    finally:
        process.stop()


def _first_answer(process: Process) -> float:
    request = urllib.request.Request(f"{process.url}/v1/models/{MODEL}/solve", SOLVE_BODY.encode(),
                                     {"Content-Type": "application/json"})
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        if process.popen.poll() is not None:
            raise SystemExit(f"{process.name} exited early:\n{process.log.read_text(errors='replace')}")
        try:
            with urllib.request.urlopen(request, timeout=START_TIMEOUT) as answer:
                answer.read()
                return time.perf_counter()
        except (urllib.error.URLError, ConnectionError):
            time.sleep(0.02)
    raise SystemExit(f"{process.name} did not answer in {START_TIMEOUT:.0f} s")


def _wait_log(process: Process, text: str, count: int) -> None:
    deadline = time.monotonic() + START_TIMEOUT
    while process.log.read_text(errors="replace").count(text) < count:
        if time.monotonic() > deadline:
            raise SystemExit(f"{process.name}: {text!r} not logged {count} time(s) in {START_TIMEOUT:.0f} s")
        time.sleep(0.1)


def _memory(pid: int, workers: int) -> dict[str, float]:
    if workers == 1:
        return {"single": _rss_mb(pid)}
    spawned = [child for child in _children(pid) if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes()]
    return {"parent": _rss_mb(pid), **{f"worker {i}": _rss_mb(child) for i, child in enumerate(spawned, 1)}}


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    found.append(int(entry.name))
            except (OSError, IndexError, ValueError):
                continue
    return found


def start_figures(logs: Path) -> dict[str, Start]:
    """Cold (a fresh, empty numba cache), then warm and with two workers (the cache it filled)."""
    cache = Path(tempfile.mkdtemp(prefix="numba-cache-", dir=logs))
    return {"cold": start_timed(logs, "start-cold", cache), "warm": start_timed(logs, "start-warm", cache),
            "workers": start_timed(logs, "start-workers", cache, workers=2)}


def start_report(starts: dict[str, Start]) -> list[str]:
    lines = ["| start-up (`iik serve`, 8 models) | first plain answer s | warm-up over s | RSS MB per process |",
             "| --- | ---: | ---: | --- |"]
    labels = {"cold": "cold: empty numba cache", "warm": "warm: cache filled",
              "workers": "warm, `--workers 2`"}
    for name, found in starts.items():
        memory = ", ".join(f"{process} {mb:.0f}" for process, mb in found.rss_mb.items())
        lines.append(f"| {labels[name]} | {found.first_answer_s:.2f} | {found.warm_s:.2f} | {memory} |")
    cold, warm, workers = starts["cold"], starts["warm"], starts["workers"]
    single = warm.rss_mb["single"]
    parent = workers.rss_mb.get("parent", float("nan"))
    heaviest = max((mb for process, mb in workers.rss_mb.items() if process.startswith("worker")), default=float("nan"))
    return lines + ["", "Start-up figures:",
                    f"- cold start, first answer: {cold.first_answer_s:.2f} s (target <= {COLD_START_S_MAX:.0f}): "
                    f"{verdict(cold.first_answer_s <= COLD_START_S_MAX)}",
                    f"- warm start, first answer: {warm.first_answer_s:.2f} s (target <= {WARM_START_S_MAX:.0f}): "
                    f"{verdict(warm.first_answer_s <= WARM_START_S_MAX)}",
                    f"- `--workers 2` parent RSS: {parent:.0f} MB (target <= {PARENT_RSS_MB_MAX:.0f}): "
                    f"{verdict(parent <= PARENT_RSS_MB_MAX)}",
                    f"- `--workers 2` largest worker RSS / single process: {heaviest / single:.2f} "
                    f"(target <= {WORKER_RSS_VS_SINGLE_MAX}): {verdict(heaviest / single <= WORKER_RSS_VS_SINGLE_MAX)}"]


# --- report ----------------------------------------------------------------------------------

def verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


FLOOR_LABELS = {"default": "no-op floor, default install (h11, asyncio)", "fast": "no-op floor, httptools + uvloop"}


def report(http: dict, shapes: list, ws: dict, batch: dict, tool: str, machine: str) -> list[str]:
    lines = [f"# iik pose service benchmark ({machine}; HTTP load: {tool})", ""]
    lines += [*http_table(http, shapes), "", *ws_table(ws)]
    lines += ["", "| batch answer | bytes | Server-Timing p50 ms | p90 ms | whole answer p50 ms | p90 ms |",
              "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for label, found in batch.items():
        lines.append(f"| {label} | {found['bytes']:,} | {found['solve'][0]:.2f} | {found['solve'][1]:.2f} "
                     f"| {found['whole'][0]:.2f} | {found['whole'][1]:.2f} |")
    lines += ["", "Figures:", *http_figures(http, shapes), *ws_figures(ws)]
    full, clip = batch[BATCH_FORMS[0][0]]["whole"][0], min(batch[form[0]]["whole"][0] for form in BATCH_FORMS[3:])
    lines.append(f"- batch of 1,000 full Solutions, whole answer p50: {full:.2f} ms "
                 f"(target <= {BATCH_WHOLE_MS_MAX:.0f}): {verdict(full <= BATCH_WHOLE_MS_MAX)}")
    lines.append(f"- a 100,000-target clip, dofs only, whole answer p50 (the faster form): {clip:.0f} ms "
                 f"(target <= {CLIP_WHOLE_MS_MAX:.0f}): {verdict(clip <= CLIP_WHOLE_MS_MAX)}")
    return lines


def ws_table(ws: dict) -> list[str]:
    lines = ["| WebSocket round trip | p50 ms | p99 ms |", "| --- | ---: | ---: |"]
    rows = (("echo default", "echo floor, default install (h11, asyncio)"),
            ("echo fast", "echo floor, httptools + uvloop"),
            ("core", "reference: bare endpoint calling the core (parse, Solver.solve, solution_to_dict, encode)"),
            ("core tracked", "reference: the same for a tracked frame (Solver.solve with the last answer's dofs)"),
            ("solve", "solve (one request)"), ("frame", "four limbs in one array message"),
            ("tracked", "tracked solve (a track following a moving target)"),
            ("6dof", "6-DOF solve (position and orientation, refined)"))
    for name, label in rows:
        lines.append(f"| {label} | {ws[name][0]:.3f} | {ws[name][1]:.3f} |")
    return lines


def ws_figures(ws: dict) -> list[str]:
    lines = []
    default_echo, fast_echo = ws["echo default"][0], ws["echo fast"][0]
    for name, label, most in (("solve", "solve", WS_VS_DEFAULT_ECHO_MAX),
                              ("frame", "four limbs in one message", FRAME_VS_DEFAULT_ECHO_MAX)):
        ratio = ws[name][0] / default_echo
        lines.append(f"- WebSocket {label} p50 / default-install echo p50: {ratio:.2f} (target <= {most}): "
                     f"{verdict(ratio <= most)}; / httptools + uvloop echo: {ws[name][0] / fast_echo:.2f}")
    lines.append(f"- the service layer over the bare core endpoint (same stack): "
                 f"{1000 * (ws['solve'][0] - ws['core'][0]):.0f} µs at p50 for a solve, "
                 f"{1000 * (ws['tracked'][0] - ws['core tracked'][0]):.0f} µs for a tracked frame")
    for name, label in (("tracked", "tracked solve"), ("6dof", "6-DOF solve")):
        paired = ws["paired"][name]
        median = paired[len(paired) // 2]
        lines.append(f"- WebSocket {label} p50 / echo p50: {ws[name][0] / default_echo:.2f} default install, "
                     f"{ws[name][0] / fast_echo:.2f} httptools + uvloop (median runs); against the fast echo "
                     f"of its own round, median of {len(paired)} rounds {median:.2f} (from {paired[0]:.2f} to "
                     f"{paired[-1]:.2f}; target <= {TRACKED_VS_ECHO_MAX}: {verdict(median <= TRACKED_VS_ECHO_MAX)}); "
                     f"p99 / fast echo p99 {ws[name][1] / ws['echo fast'][1]:.2f}")
    cpu = ws.get("cpu")
    if cpu:
        service, core = statistics.median(cpu["service"]), statistics.median(cpu["core"])
        over = statistics.median(s - c for s, c in zip(cpu["service"], cpu["core"]))
        lines.append(f"- server CPU per tracked WebSocket message, one process and one CPU, median of {len(cpu['service'])} runs: "
                     f"service {service:.1f} µs, bare core endpoint {core:.1f} µs; the service's own code "
                     f"(median of the runs' differences) {over:.1f} µs (target <= {TRACKED_CPU_OVER_CORE_US_MAX:.0f}): "
                     f"{verdict(over <= TRACKED_CPU_OVER_CORE_US_MAX)}; runs: service "
                     f"{', '.join(f'{v:.1f}' for v in cpu['service'])}, core {', '.join(f'{v:.1f}' for v in cpu['core'])}")
    else:
        lines.append("- server CPU per tracked WebSocket message: not measured (needs Linux's /proc and CPU affinity)")
    return lines


def machine_text() -> str:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{os.cpu_count()} CPUs, load average {load:.2f} at start, Python {sys.version.split()[0]}"


def ws_only(count: int, rounds: int, cpu_runs: int, machine: str) -> list[str]:
    """The WebSocket section alone: the service (once warmed up) and the two echo floors."""
    with tempfile.TemporaryDirectory(prefix="iik-bench-") as work_dir:
        work = Path(work_dir)
        service = start_service(work)
        echoes = {stack: start_floor(f"ws-floor-{stack}", "floor_ws_app", stack, work) for stack in FLOOR_STACKS}
        processes = [service, *echoes.values()]
        try:
            for process in processes:
                wait_listening(process)
            # Without the HTTP section first, the background warm-up may still be running.
            _wait_log(service, "warm-up done", 1)
            ws = ws_rounds(echoes, service, count, rounds)
            ws["cpu"] = ws_cpu(work, count, cpu_runs)
        finally:
            for process in processes:
                process.stop()
    return [f"# iik pose service benchmark, WebSocket only ({machine})", "", *ws_table(ws), "", "Figures:",
            *ws_figures(ws)]


def http_only(seconds: float, rounds: int, machine: str) -> list[str]:
    """The HTTP request shapes alone: the service (once warmed up) and the two no-op floors."""
    shapes = http_shapes()
    with tempfile.TemporaryDirectory(prefix="iik-bench-") as work_dir:
        work = Path(work_dir)
        service = start_service(work)
        floors = {stack: start_floor(f"http-floor-{stack}", "floor_http_app", stack, work) for stack in FLOOR_STACKS}
        processes = [service, *floors.values()]
        try:
            for process in processes:
                wait_listening(process)
            _wait_log(service, "warm-up done", 1)
            http = {c: http_rounds(floors, service, c, seconds, rounds, work, shapes) for c in (1, 8)}
        finally:
            for process in processes:
                process.stop()
    tool = "wrk" if shutil.which("wrk") else "asyncio client (wrk not installed)"
    return [f"# iik pose service benchmark, HTTP only ({machine}; HTTP load: {tool})", "",
            *http_table(http, shapes), "", "Figures:", *http_figures(http, shapes),
            f"- load average at the end: {_load_text()}"]


def _load_text() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="length of one HTTP load run")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per measurement")
    parser.add_argument("--round-trips", type=int, default=3000, help="WebSocket round trips per run")
    parser.add_argument("--cpu-runs", type=int, default=9, help="runs of the CPU time per tracked message")
    parser.add_argument("--batches", type=int, default=50, help="batch requests timed")
    parser.add_argument("--quick", action="store_true", help="1 round, 1 s runs (a smoke test)")
    only = parser.add_mutually_exclusive_group()
    only.add_argument("--start-only", action="store_true", help="only the start-up and memory figures")
    only.add_argument("--ws-only", action="store_true",
                      help="only the WebSocket round trips and CPU times (no start-up, HTTP or batch sections)")
    only.add_argument("--http-only", action="store_true",
                      help="only the HTTP request shapes (no start-up, WebSocket or batch sections)")
    args = parser.parse_args(argv)
    if args.quick:
        args.seconds, args.rounds, args.round_trips, args.cpu_runs, args.batches = 1.0, 1, 1000, 1, 15
    machine = machine_text()
    if args.ws_only:
        print("\n".join(ws_only(args.round_trips, args.rounds, args.cpu_runs, machine)))
        return 0
    if args.http_only:
        print("\n".join(http_only(args.seconds, args.rounds, machine)))
        return 0
    shapes = http_shapes()
    with tempfile.TemporaryDirectory(prefix="iik-bench-") as work_dir:
        work = Path(work_dir)
        # First, alone: the start-up times are what a user waits, not what a busy machine adds.
        starts = start_figures(work)
        if args.start_only:
            print("\n".join([f"# iik pose service start-up ({machine})", "", *start_report(starts)]))
            return 0
        service = start_service(work)
        floors = {stack: start_floor(f"http-floor-{stack}", "floor_http_app", stack, work) for stack in FLOOR_STACKS}
        echoes = {stack: start_floor(f"ws-floor-{stack}", "floor_ws_app", stack, work) for stack in FLOOR_STACKS}
        processes = [service, *floors.values(), *echoes.values()]
        try:
            for process in processes:
                wait_listening(process)
            _wait_log(service, "warm-up done", 1)  # else the shapes that need it would wait for it
            http = {c: http_rounds(floors, service, c, args.seconds, args.rounds, work, shapes) for c in (1, 8)}
            ws = ws_rounds(echoes, service, args.round_trips, args.rounds)
            ws["cpu"] = ws_cpu(work, args.round_trips, args.cpu_runs)
            batch = batch_timings(service, args.batches)
        finally:
            for process in processes:
                process.stop()
    tool = "wrk" if shutil.which("wrk") else "asyncio client (wrk not installed)"
    print("\n".join([*report(http, shapes, ws, batch, tool, machine), f"- load average at the end: {_load_text()}",
                     "", *start_report(starts)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
