"""Bench of live reload: how soon a model file put in a served folder answers, and what a swap
costs the rigs and HTTP clients being served meanwhile. On loopback, servers started here.

1. **Pick-up.** One ``iik serve`` (watching at its default ``IIK_WATCH_INTERVAL``, 0.5 s) on a
   folder of its own. Models trained beforehand (one clip, as ``iik train`` writes them: a
   temporary file renamed into place) are put in the folder one at a time, and a client polls
   every 10 ms: the time from the rename to the first 200 answer of a *new* model id, and to
   the first answer of a *replaced* model that equals the new file's (bar: 2 s). Then the same
   with watching off (``IIK_WATCH_INTERVAL=0``), from SIGHUP and from ``iik reload`` to the
   new answers.
2. **Swaps under load, one server.** 8 rigs (tests/fleet/rig.py: a WebSocket each, 90 frames a
   second of two tracked feet) and an HTTP client solving 200 times a second (bench_fleet.py's,
   in a process of its own, retrying once after a connection error or a 503), while
   ``cmu/right_leg`` is replaced every ``--every`` seconds and picked up by watching. Reported:
   frames lost, answered twice, answered with an error, reconnects (bars: 0); HTTP requests
   failed (bar: 0, before and after the retry); how many leg frames came back reset by a swap
   (a track on a replaced model starts afresh: one per rig and swap is expected); the rigs'
   p99 round trip within 0.5 s after a swap against the rest of the run.
3. **The same through the fleet**: ``deploy/fleet.sh up 2`` on that folder (watching off), the
   rigs and the HTTP client through HAProxy, each swap followed by ``deploy/fleet.sh reload``.

Usage (from the project root): ``python bench/bench_reload.py [--duration 20] [--every 2]
[--skip-pickup] [--skip-single] [--skip-fleet] [--json FILE]``. The machine's load average is
printed with the figures (they are only as steady as the machine is idle).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

PROJECT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(PROJECT / "tests" / "fleet"))
sys.path.insert(0, str(PROJECT / "bench"))
from bench_fleet import free_block, http_client_process, load, percentile  # noqa: E402
from rig import Rig  # noqa: E402

from iik_core.model import load_training_data, train_model  # noqa: E402
from iik_core.model_file import load_model, save_model  # noqa: E402
from iik_core.posture_map import UPMParams  # noqa: E402
from iik_core.solver import Solver  # noqa: E402

FLEET = PROJECT / "deploy" / "fleet.sh"
IIK = Path(sys.executable).with_name("iik")
LEG = "cmu/right_leg"
TARGET = [-3.0, -14.0, 1.0]
PICKUP_BAR_S = 2.0
CHAIN, END = ["RightHip", "RightKnee", "RightAnkle"], "RightToe"


# --- model files ----------------------------------------------------------------------------------

def train_files(folder: Path, new_ids: int) -> tuple[list[Path], list[Path]]:
    """Two right legs of their own (they answer differently), and ``new_ids`` legs of new ids."""
    clip = PROJECT.parent / "shared" / "mocap" / "cmu" / "131_01.bvh"
    data = load_training_data([clip], CHAIN, END)
    legs = [save_model(train_model("cmu", "right_leg", data, UPMParams(max_neurons=150 + 50 * n, seed=21 + n),
                                   progress=False), folder / f"leg{n}" / "cmu" / "right_leg.iikm") for n in range(2)]
    fresh = [save_model(train_model("cmu", f"bench_leg_{n}", data, UPMParams(max_neurons=120, seed=31 + n),
                                    progress=False), folder / "new" / "cmu" / f"bench_leg_{n}.iikm")
             for n in range(new_ids)]
    return legs, fresh


def put(source: Path, target: Path) -> float:
    """``source`` renamed into ``target`` as ``iik train`` writes; the time of the rename."""
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.bench.tmp")
    shutil.copyfile(source, temporary)
    os.replace(temporary, target)
    return time.monotonic()


def served_folder(root: Path, leg: Path) -> Path:
    folder = root / "served"
    put(leg, folder / "cmu" / "right_leg.iikm")
    put(PROJECT / "models" / "cmu" / "left_leg.iikm", folder / "cmu" / "left_leg.iikm")
    return folder


# --- one server -----------------------------------------------------------------------------------

class Server:
    """``iik serve`` on ``folder``; ready when it answers, or with ``warm`` once every entry point is warm."""

    def __init__(self, folder: Path, log: Path, warm: bool = False, **env: str):
        self.port = free_block(1)
        self.log_path = log
        with log.open("wb") as out:
            self.process = subprocess.Popen([str(IIK), "serve", "--models-dir", str(folder), "--port", str(self.port)],
                                            stdout=out, stderr=subprocess.STDOUT, env={**os.environ, **env})
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 1800  # a warm-up on a busy machine can take minutes
        while time.monotonic() < deadline:
            try:
                ready = httpx.get(self.url + "/readyz", timeout=2)
                if ready.status_code == 200 and not (warm and "warming" in ready.json()):
                    return
            except httpx.TransportError:
                pass
            if self.process.poll() is not None:
                raise SystemExit(f"iik serve exited:\n{log.read_text()}")
            time.sleep(0.2)
        raise SystemExit(f"iik serve was not ready:\n{log.read_text()}")

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(30)
        except subprocess.TimeoutExpired:
            self.process.kill()


def until(condition, since: float, timeout: float = 30.0) -> float:
    """Seconds from ``since`` until ``condition()`` holds (polled every 10 ms)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return time.monotonic() - since
        time.sleep(0.01)
    raise SystemExit(f"not within {timeout:.0f} s")


def answers_like(client: httpx.Client, model: str, expected_dofs: list) -> bool:
    answer = client.post(f"/v1/models/{model}/solve", json={"target": TARGET})
    return answer.status_code == 200 and answer.json()["dofs"] == expected_dofs


def pickup(root: Path, legs: list[Path], fresh: list[Path], swaps: int) -> dict:
    expected = [Solver(load_model(leg)).solve(TARGET).dofs.tolist() for leg in legs]
    out = {"load_at_start": load()}
    folder = served_folder(root / "pickup", legs[0])
    server = Server(folder, root / "pickup.log")
    try:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            new = []
            for path in fresh:
                model = f"cmu/{path.stem}"
                at = put(path, folder / "cmu" / path.name)
                new.append(until(lambda: client.post(f"/v1/models/{model}/solve", json={"target": TARGET}).status_code
                                 == 200, at))
            replaced = []
            for n in range(swaps):
                which = (n + 1) % 2
                at = put(legs[which], folder / "cmu" / "right_leg.iikm")
                replaced.append(until(lambda: answers_like(client, LEG, expected[which]), at))
        out["watch_new"], out["watch_replaced"] = new, replaced
    finally:
        server.stop()
    folder = served_folder(root / "explicit", legs[0])
    server = Server(folder, root / "explicit.log", IIK_WATCH_INTERVAL="0")
    try:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            hup, cli = [], []
            for n in range(swaps):
                which = (n + 1) % 2
                put(legs[which], folder / "cmu" / "right_leg.iikm")
                if n % 2 == 0:
                    at = time.monotonic()
                    server.process.send_signal(signal.SIGHUP)
                    hup.append(until(lambda: answers_like(client, LEG, expected[which]), at))
                else:
                    at = time.monotonic()
                    subprocess.run([str(IIK), "reload", "--url", server.url], check=True, capture_output=True)
                    cli.append(until(lambda: answers_like(client, LEG, expected[which]), at))
        out["sighup"], out["iik_reload"] = hup, cli
    finally:
        server.stop()
    out["load_at_end"] = load()
    return out


# --- swaps under load -------------------------------------------------------------------------------

async def swaps_under(url: str, http_port: int, legs: list[Path], folder: Path, duration: float, every: float,
                      after_put=None) -> dict:
    """8 rigs and the HTTP client on ``url`` / ``http_port`` while the leg is replaced every ``every`` s."""
    stop = asyncio.Event()
    rigs = [Rig(f"ws://{url.split('://')[1]}/v1/stream", f"rig{i}") for i in range(8)]
    tasks = [asyncio.create_task(rig.run(stop)) for rig in rigs]
    for rig in rigs:
        await asyncio.wait_for(rig.connected.wait(), timeout=60)
    http = http_client_process(http_port, 200.0, duration)
    start, swaps = time.monotonic(), []
    out = {"load_at_start": load()}
    n = 0
    # The last swap leaves PICKUP_BAR_S * 2 of the run after it, so that it is picked up and
    # seen by every rig before the end (a pick-up under load takes longer than on its own).
    while time.monotonic() + max(every, 2 * PICKUP_BAR_S) < start + duration:
        await asyncio.sleep(max(0.0, start + (n + 1) * every - time.monotonic()))
        n += 1
        swaps.append(put(legs[n % 2], folder / "cmu" / "right_leg.iikm"))
        if after_put is not None:
            await asyncio.to_thread(after_put)
    await asyncio.sleep(max(0.0, start + duration - time.monotonic()))
    stop.set()
    await asyncio.gather(*tasks)
    records, _ = await asyncio.to_thread(http.communicate)
    records = json.loads(records)
    out["load_at_end"] = load()
    out.update(analyse(rigs, records, swaps, start))
    return out


def analyse(rigs: list[Rig], http: list, swaps: list[float], start: float) -> dict:
    def near_swap(t: float) -> bool:
        return any(0 <= t - s <= 0.5 for s in swaps)

    answers = [a for rig in rigs for a in rig.answers]
    during = [a.latency * 1000 for a in answers if near_swap(a.sent)]
    outside = [a.latency * 1000 for a in answers if not near_swap(a.sent)]
    # A leg frame answered afresh without the rig asking (no reset, not its first frame): a swap's.
    fresh = [a for rig in rigs for a in rig.answers[1:] if not a.reset and not a.tracked[0]]
    swap_resets = len(fresh)
    # Per swap: how soon the first rig got an answer of the new model (its track started afresh).
    picked = [min((a.answered - s for a in fresh if a.answered > s), default=float("nan")) for s in swaps]
    return {
        "swaps": len(swaps), "rigs": len(rigs),
        "frames_sent": sum(len(r.first_sent) for r in rigs),
        "frames_lost": sum(len(r.lost()) for r in rigs),
        "frames_duplicated": sum(len(r.duplicated()) for r in rigs),
        "frames_with_errors": sum(1 for a in answers if a.error),
        "reconnects": sum(len(r.reconnects) for r in rigs),
        "leg_tracks_reset_by_swaps": swap_resets,
        "swap_picked_up_seconds": picked,
        "p99_ms_within_0.5s_of_a_swap": percentile(during, 99), "p99_ms_otherwise": percentile(outside, 99),
        "max_ms_within_0.5s_of_a_swap": max(during, default=float("nan")),
        "http_requests": len(http),
        "http_failed_after_retry": sum(1 for r in http if not r[2]),
        "http_retried": sum(1 for r in http if r[3] > 1),
        # Why each retried request's first attempt failed, and how long after the latest swap.
        "http_retries": [(r[5], round(r[6] - start, 3), round(r[6] - max((s for s in swaps if s <= r[6]), default=start), 3))
                         for r in http if r[3] > 1],
        "http_retried_within_0.5s_of_a_swap": sum(1 for r in http if r[3] > 1 and near_swap(r[6])),
        "http_p99_ms": percentile([r[1] * 1000 for r in http], 99),
    }


def single(root: Path, legs: list[Path], duration: float, every: float) -> dict:
    folder = served_folder(root / "single", legs[0])
    server = Server(folder, root / "single.log", warm=True)  # the rigs' tracked frames must not meet a cold path
    try:
        return asyncio.run(swaps_under(server.url, server.port, legs, folder, duration, every))
    finally:
        server.stop()


def fleet(root: Path, legs: list[Path], duration: float, every: float) -> dict:
    folder = served_folder(root / "fleet-models", legs[0])
    port = free_block(3)
    env = {**os.environ, "IIK_FLEET_DIR": str(root / "fleet"), "IIK_FLEET_PORT": str(port),
           "IIK_FLEET_BASE_PORT": str(port + 1), "IIK_FLEET_IIK": str(IIK), "IIK_MODELS_DIR": str(folder),
           "IIK_WATCH_INTERVAL": "0"}
    reloads = []

    def run(*args: str) -> str:
        done = subprocess.run(["bash", str(FLEET), *args], env=env, capture_output=True, text=True, stdin=subprocess.DEVNULL)
        if done.returncode != 0:
            raise SystemExit(f"fleet.sh {' '.join(args)} failed:\n{done.stdout}{done.stderr}")
        return done.stdout

    def reload() -> None:
        started = time.monotonic()
        run("reload")
        reloads.append(time.monotonic() - started)

    run("up", "2")
    try:
        out = asyncio.run(swaps_under(f"http://127.0.0.1:{port}", port, legs, folder, duration, every, reload))
    finally:
        run("down")
    out["fleet_reload_seconds"] = reloads
    return out


# --- the report -------------------------------------------------------------------------------------

def summary(values: list[float]) -> str:
    if not values:
        return "-"
    ordered = sorted(values)
    return f"p50 {ordered[len(ordered) // 2]:.2f} s, max {ordered[-1]:.2f} s over {len(values)}"


def report(results: dict) -> None:
    if "pickup" in results:
        p = results["pickup"]
        worst = max(p["watch_new"] + p["watch_replaced"])
        print(f"\n1. pick-up ({p['load_at_start']})")
        print(f"   watching, a new model id answers:          {summary(p['watch_new'])}")
        print(f"   watching, a replaced model's new answers:  {summary(p['watch_replaced'])}")
        print(f"   SIGHUP (watching off), new answers:        {summary(p['sighup'])}")
        print(f"   iik reload (watching off), new answers:    {summary(p['iik_reload'])}")
        print(f"   bar: <= {PICKUP_BAR_S:.0f} s by watching: {'met' if worst <= PICKUP_BAR_S else 'MISSED'} "
              f"(worst {worst:.2f} s); {p['load_at_end']}")
    for key, title in (("single", "2. swaps under load, one server (watching)"),
                       ("fleet", "3. swaps under load, through the fleet (fleet.sh reload)")):
        if key not in results:
            continue
        r = results[key]
        # A retry away from every swap is not the swap's (a kept-alive connection the server
        # closed as idle, which the client meets as a connection error): shown, not counted.
        failed = r["frames_lost"] + r["frames_duplicated"] + r["frames_with_errors"] + r["reconnects"] + \
            r["http_failed_after_retry"] + r["http_retried_within_0.5s_of_a_swap"]
        print(f"\n{title} ({r['load_at_start']})")
        print(f"   {r['swaps']} swaps of {LEG}; {r['rigs']} rigs at 90 Hz sent {r['frames_sent']} frames: lost "
              f"{r['frames_lost']}, answered twice {r['frames_duplicated']}, with an error {r['frames_with_errors']}, "
              f"reconnects {r['reconnects']}")
        print(f"   leg tracks reset by a swap (and saying so): {r['leg_tracks_reset_by_swaps']} "
              f"(expected {r['swaps'] * r['rigs']}); from a swap to a rig's first answer of the new model: "
              f"{summary(r['swap_picked_up_seconds'])}")
        print(f"   rigs' p99 round trip: {r['p99_ms_within_0.5s_of_a_swap']:.1f} ms within 0.5 s of a swap "
              f"(max {r['max_ms_within_0.5s_of_a_swap']:.1f} ms), {r['p99_ms_otherwise']:.1f} ms otherwise")
        print(f"   HTTP: {r['http_requests']} requests, {r['http_retried']} retried, {r['http_failed_after_retry']} "
              f"failed; p99 {r['http_p99_ms']:.1f} ms")
        if r["http_retries"]:
            print(f"   retried: {r['http_retried_within_0.5s_of_a_swap']} within 0.5 s of a swap; each as (first attempt's "
                  f"outcome, s into the run, s after the latest swap): "
                  + ", ".join(f"({why}, {at:.2f}, {after:.2f})" for why, at, after in r["http_retries"]))
        if "fleet_reload_seconds" in r:
            print(f"   fleet.sh reload took {summary(r['fleet_reload_seconds'])}")
        print(f"   bar: 0 failed: {'met' if failed == 0 else 'MISSED'}; {r['load_at_end']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of each run under load")
    parser.add_argument("--every", type=float, default=2.0, help="seconds between two swaps under load")
    parser.add_argument("--swaps", type=int, default=6, help="replacements timed in the pick-up part")
    parser.add_argument("--new", type=int, default=4, help="new model ids timed in the pick-up part")
    parser.add_argument("--skip-pickup", action="store_true")
    parser.add_argument("--skip-single", action="store_true")
    parser.add_argument("--skip-fleet", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    args = parser.parse_args()
    random.seed(1)
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-reload-") as tmp:
        root = Path(tmp)
        print(f"bench_reload: training the models to swap ({load()})", flush=True)
        legs, fresh = train_files(root / "trained", args.new)
        if not args.skip_pickup:
            results["pickup"] = pickup(root, legs, fresh, args.swaps)
            report({"pickup": results["pickup"]})
            sys.stdout.flush()
        if not args.skip_single:
            results["single"] = single(root, legs, args.duration, args.every)
            report({"single": results["single"]})
            sys.stdout.flush()
        if not args.skip_fleet:
            results["fleet"] = fleet(root, legs, args.duration, args.every)
            report({"fleet": results["fleet"]})
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
