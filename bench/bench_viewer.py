"""The viewer's own figures while its target is dragged, in headless Chromium on loopback.

Started here: ``iik serve`` with the shipped models (its defaults, on a free port) and Debian's
Chromium driven by Playwright (``IIK_CHROMIUM`` names another binary), headless with the browser
tests' flags. The page ``/viewer`` is opened on one model and its target dragged with real
mouse events for ``--seconds``. Printed:

* the page's own **solve round trip** (WebSocket send to the answer's arrival in the page) and
  **input to redraw** (the pointer event to the end of the frame that drew its answer), p50 and
  p90, as the page records them per answer (``window.iikViewer.stats.answers``), and the two
  waits around the round trip (input to send; answer to the end of the frame that drew it);
* the page's frame: rAF start to the frame handed to the compositor, and the display's frame
  interval; the resolution the frames were drawn at (adaptive resolution: a lower pixel ratio
  while dragging when the page's full-resolution frame is over its budget), with the page's
  full-resolution frame cost and budget;
* for reference, a bare WebSocket in the same page: the same solve request sent 400 times in a
  row, with nothing drawn (half before the drag, half after);
* verdicts against the measure: a solve round trip of at most 2 ms, and input to redraw within
  one frame interval plus the round trip.

Usage (from the project root): ``python bench/bench_viewer.py [--seconds 10] [--model cmu/right_leg]``;
``--drop-arg FLAG`` and ``--chromium-arg FLAG`` change the browser's flags (to compare renderers);
``--motion-scale F`` draws the dragged frames at F of the full pixel ratio instead of the page's
own factor, and ``--frame-budget MS`` sets the page's budget (``inf``: always full resolution,
the page before adaptive resolution; ``0``: always lowered while dragging).
Loopback only; every loop is bounded and the script stops its server and browser by itself.
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
RTT_MAX_MS = 2.0
# As tests/browser/conftest.py: headless, no GPU (WebGL on SwiftShader), nothing fetched.
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1280, "height": 800}
COLLECT_EVERY_S = 1.5  # the page keeps its last 200 answers: read them well before they roll over

BARE_LOOP = """async ([model, target, count]) => {
  const url = new URL("v1/stream", document.baseURI); url.protocol = "ws:";
  const socket = new WebSocket(url);
  await new Promise((ok, fail) => { socket.onopen = ok; socket.onerror = () => fail(new Error("cannot open " + url)); });
  const times = [];
  for (let i = 0; i < count; i++) {
    const text = JSON.stringify({ op: "solve", model, target, id: String(i) });
    const answered = new Promise((ok) => { socket.onmessage = ok; });
    const sent = performance.now();
    socket.send(text);
    await answered;
    times.push(performance.now() - sent);
  }
  socket.close();
  return times;
}"""

FRAME_INTERVAL = """async () => {
  const stamps = [];
  await new Promise((done) => {
    const tick = (t) => { stamps.push(t); if (stamps.length < 61) requestAnimationFrame(tick); else done(); };
    requestAnimationFrame(tick);
  });
  const gaps = stamps.slice(1).map((t, i) => t - stamps[i]).sort((a, b) => a - b);
  return gaps[Math.floor(gaps.length / 2)];
}"""

SETTINGS = """([scale, budget]) => { const v = window.iikViewer.view;
  if (scale !== null) v.motionScale = scale;
  if (budget !== null) v.frameBudget = Number(budget); }"""

ADAPTIVE = """(() => { const v = window.iikViewer.view, c = v.renderer.domElement;
  return { cost: v.fullFrameCost(), budget: v.budget(), motionScale: v.motionScale,
           css: `${c.clientWidth} x ${c.clientHeight}` }; })()"""

RENDERER = """(() => { const gl = window.iikViewer.view.renderer.getContext();
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  return String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER)); })()"""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


def start_service(logs: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    iik = Path(sys.executable).with_name("iik")
    command = [str(iik)] if iik.exists() else [sys.executable, "-m", "iik_core.cli"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("IIK_")}
    env["IIK_VIEWER_CLIPS"] = ""  # no clip is played here
    log = (logs / "service.log").open("wb")
    process = subprocess.Popen([*command, "serve", "--port", str(port)], stdout=log, stderr=subprocess.STDOUT,
                               cwd=PROJECT, env=env)
    log.close()
    return process, f"http://{HOST}:{port}"


def wait_listening(process: subprocess.Popen, url: str, logs: Path, timeout: float = 180.0) -> None:
    port = int(url.rsplit(":", 1)[1])
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"iik serve exited early:\n{(logs / 'service.log').read_text(errors='replace')}")
        try:
            with socket.create_connection((HOST, port), timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise SystemExit(f"iik serve did not start listening in {timeout:.0f} s")


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


def chromium() -> str:
    path = os.environ.get("IIK_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).exists():
        raise SystemExit(f"Chromium not found at {path}: apt-get install -y chromium (or set IIK_CHROMIUM)")
    return path


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.floor(q * len(ordered)))]


def open_viewer(page, url: str, model: str) -> None:
    page.goto(f"{url}/viewer?model={model}")
    page.wait_for_function("window.iikViewer && window.iikViewer.ready", timeout=120_000)
    page.wait_for_function(f"window.iikViewer.state.model && window.iikViewer.state.model.id === '{model}'")
    page.wait_for_function("(() => { const v = window.iikViewer; return v.stats.solves > 0 && !v.state.inFlight "
                           "&& !v.state.pending && v.state.redrawFrom === null; })()", timeout=60_000)
    time.sleep(1.0)  # the reach batch and its frame are done


def drag(page, seconds: float) -> tuple[int, dict[str, dict]]:
    """Drag the target round a small loop; the mouse moves made and the page's answer records."""
    records: dict[str, dict] = {}

    def collect() -> None:
        for r in page.evaluate("window.iikViewer.stats.answers"):
            if r["id"] is not None:
                records[r["id"]] = r

    collect()
    before = set(records)
    handle = page.evaluate("window.iikViewer.targetScreen()")
    page.mouse.move(handle["x"], handle["y"])
    page.mouse.down()
    moves, started, collected = 0, time.monotonic(), time.monotonic()
    while time.monotonic() - started < seconds:
        angle = 0.2 * moves
        page.mouse.move(handle["x"] + 60 * math.sin(angle), handle["y"] + 40 * math.sin(1.3 * angle))
        moves += 1
        if time.monotonic() - collected > COLLECT_EVERY_S:
            collect()
            collected = time.monotonic()
    page.mouse.up()
    page.wait_for_function("window.iikViewer.state.dragging === false && window.iikViewer.state.redrawFrom === null "
                           "&& !window.iikViewer.state.inFlight")
    collect()
    return moves, {k: r for k, r in records.items() if k not in before}


def budget_text(budget: float | None) -> str | None:
    """The budget as the page's Number() reads it (``inf`` is ``Infinity`` there)."""
    if budget is None:
        return None
    return "Infinity" if math.isinf(budget) else repr(budget)


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="how long the target is dragged")
    parser.add_argument("--model", default="cmu/right_leg")
    parser.add_argument("--bare", type=int, default=400, help="bare WebSocket round trips (half before, half after)")
    parser.add_argument("--chromium-arg", action="append", default=[], help="one more Chromium flag (repeatable)")
    parser.add_argument("--drop-arg", action="append", default=[], help="leave out one of the default flags (repeatable)")
    parser.add_argument("--motion-scale", type=float, help="pixel ratio factor while dragging (default: the page's)")
    parser.add_argument("--frame-budget", type=float, help="the page's frame budget in ms (inf: never lowered)")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    unknown = set(args.drop_arg) - set(CHROMIUM_ARGS)
    if unknown:
        parser.error(f"--drop-arg {sorted(unknown)[0]}: not a default flag ({' '.join(CHROMIUM_ARGS)})")
    flags = [f for f in CHROMIUM_ARGS if f not in args.drop_arg] + args.chromium_arg
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="iik-bench-viewer-") as work_dir:
        logs = Path(work_dir)
        process, url = start_service(logs)
        try:
            wait_listening(process, url, logs)
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path=chromium(), args=flags)
                try:
                    page = browser.new_page(viewport=VIEWPORT)
                    open_viewer(page, url, args.model)
                    page.evaluate(SETTINGS, [args.motion_scale, budget_text(args.frame_budget)])
                    target = page.evaluate("window.iikViewer.state.answer.end_effector")
                    bare = page.evaluate(BARE_LOOP, [args.model, target, args.bare // 2])
                    interval = page.evaluate(FRAME_INTERVAL)
                    renderer = page.evaluate(RENDERER)
                    moves, records = drag(page, args.seconds)
                    frames = page.evaluate("window.iikViewer.stats.frame")
                    adaptive = page.evaluate(ADAPTIVE)
                    bare += page.evaluate(BARE_LOOP, [args.model, target, args.bare - args.bare // 2])
                    version = browser.version
                finally:
                    browser.close()
        finally:
            stop(process)

    if not records:
        raise SystemExit("the page had no answer while dragging")
    rtt = [r["rtt"] for r in records.values()]
    drawn = [r for r in records.values() if not r["superseded"]]  # the others: replaced before a frame drew them
    redraw = [r["redraw"] for r in drawn]
    print(f"viewer bench: {args.model}, {args.seconds:.0f} s of dragging; Chromium {version} headless "
          f"({renderer}); {os.cpu_count()} CPUs, load average {load:.2f} at start")
    if flags != CHROMIUM_ARGS:
        print(f"  Chromium flags: {' '.join(flags)}")
    print(f"  mouse moves {moves}, solves answered {len(records)} ({len(records) / args.seconds:.0f}/s), "
          f"drawn {len(drawn)} (the others replaced by a newer answer before a frame drew them)")
    print(f"  page solve round trip:   p50 {percentile(rtt, .5):6.2f} ms   p90 {percentile(rtt, .9):6.2f} ms")
    print(f"  page input to redraw:    p50 {percentile(redraw, .5):6.2f} ms   p90 {percentile(redraw, .9):6.2f} ms")
    waits = {"input to send": [r["sentAt"] - r["inputAt"] for r in drawn],
             "answer to drawn": [r["drawnAt"] - r["receivedAt"] for r in drawn]}
    for name, values in waits.items():
        print(f"    of which {name + ':':17s} p50 {percentile(values, .5):6.2f} ms   p90 {percentile(values, .9):6.2f} ms")
    print(f"  page frame (rAF to handed over), last {len(frames)}: p50 {percentile(frames, .5):6.2f} ms   "
          f"p90 {percentile(frames, .9):6.2f} ms; display frame interval {interval:.2f} ms")
    scales = sorted({r["scale"] for r in drawn})
    lowered = sum(r["scale"] < 1 for r in drawn)
    cost = adaptive["cost"]
    print(f"  resolution: {lowered} of the {len(drawn)} drawn answers at a lower pixel ratio (scales {', '.join(f'{x:g}' for x in scales)}, "
          f"motion scale {adaptive['motionScale']:g}); full-resolution frame "
          f"{'unknown' if cost is None else f'{cost:.2f} ms'} against a budget of {adaptive['budget']:.2f} ms; "
          f"canvas {adaptive['css']} CSS px")
    print(f"  bare WebSocket, same page, nothing drawn ({len(bare)}): p50 {percentile(bare, .5):6.2f} ms   "
          f"p90 {percentile(bare, .9):6.2f} ms")
    p50_rtt, p50_redraw = percentile(rtt, .5), percentile(redraw, .5)
    print(f"  solve round trip p50 <= {RTT_MAX_MS:.0f} ms: {p50_rtt:.2f} ms, {verdict(p50_rtt <= RTT_MAX_MS)}")
    print(f"  input to redraw p50 <= one frame + the round trip ({interval:.1f} + {p50_rtt:.2f} ms): "
          f"{p50_redraw:.2f} ms, {verdict(p50_redraw <= interval + p50_rtt)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
