"""Bench of a fleet: 3 ``iik serve`` replicas behind HAProxy (deploy/fleet.sh), on loopback.

Started here with ``deploy/fleet.sh up 3`` in a run directory of its own (build/bench-fleet)
on free ports, and stopped with ``fleet.sh down`` at the end, whatever happens.

1. **Overhead.** One plain solve at a time over one kept-alive connection, alternately
   straight to replica 1 and through HAProxy, in rounds of 300 after a warm-up: the p50 round
   trip of each, and their difference (bar: at most 150 us), in the same run.
2. **Chaos** (90 s; ``--duration`` shortens it, the events keep their thirds). 24 rigs
   (tests/fleet/rig.py: each a WebSocket through HAProxy sending a frame of two tracked feet
   90 times a second, reconnecting with capped backoff and jitter, re-sending unanswered
   frames and resetting its tracks on the new connection) and an HTTP client solving 200
   times a second through HAProxy (in a process of its own, each request due at its time, over
   a pool of at most 16 kept-alive connections), retrying once (after 50-150 ms) on a
   connection error or a 503; no answer within 10 s is a failure (a timeout, not retried). At one third, replica 1 is killed (``fleet.sh kill 1``); at two
   thirds, replicas 2 and 3 are restarted one after the other (``fleet.sh restart``: SIGTERM,
   wait for the exit, start, wait until ready). Reported:

   * the killed replica's rigs: how long after the kill each answers again, on which
     replica (bar: 1 s), and whether its first answers are tracked again within 2 frames;
   * the rolling restart: frames lost or answered twice, by id (bar: 0), answers later than
     100 ms (bar: 0), the HTTP client's failed requests after its retry (bar: 0);
   * rigs whose replica stays up through an event: their p99 round trip in the event's
     window against the same rigs' p99 before the kill (bar: change at most 2 ms).

   A frame's round trip runs from its first sending to its answer, so a frame re-sent after
   a reconnect counts the whole outage.

Usage (from the project root): ``python bench/bench_fleet.py [--duration 90] [--rigs 24]
[--skip-overhead] [--skip-chaos] [--json FILE]``. Loopback only; the machine's load average
is printed with the figures (they are only as steady as the machine is idle).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]
FLEET = PROJECT / "deploy" / "fleet.sh"
sys.path.insert(0, str(PROJECT / "tests" / "fleet"))
from rig import Rig  # noqa: E402

REPLICAS = 3
MODEL = "cmu/right_leg"
SOLVE_BODY = json.dumps({"target": [-3.0, -14.0, 1.0]}).encode()
REQUEST = (f"POST /v1/models/{MODEL}/solve HTTP/1.1\r\nHost: bench\r\nContent-Type: application/json\r\n"
           f"Content-Length: {len(SOLVE_BODY)}\r\n\r\n").encode() + SOLVE_BODY

OVERHEAD_P50_US_MAX = 150.0
BACK_WITHIN_S = 1.0
TRACKED_WITHIN_FRAMES = 2
LATE_MS = 100.0
P99_CHANGE_MS_MAX = 2.0


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f} ({os.cpu_count()} cores)"


def percentile(values, q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q / 100 * len(ordered)))]


def free_block(count: int) -> int:
    for _ in range(200):
        first = random.randrange(20000, 60000 - count)
        try:
            for port in range(first, first + count):
                with socket.socket() as sock:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    sock.bind(("127.0.0.1", port))
            return first
        except OSError:
            continue
    raise SystemExit("no free block of ports on 127.0.0.1")


class Fleet:
    def __init__(self, run_dir: Path):
        self.port = free_block(1 + REPLICAS)
        self.env = {**os.environ, "IIK_FLEET_DIR": str(run_dir), "IIK_FLEET_PORT": str(self.port),
                    "IIK_FLEET_BASE_PORT": str(self.port + 1),
                    "IIK_FLEET_IIK": str(Path(sys.executable).with_name("iik"))}

    def run(self, *args: str) -> str:
        done = subprocess.run(["bash", str(FLEET), *args], env=self.env, capture_output=True, text=True,
                              stdin=subprocess.DEVNULL)
        if done.returncode != 0:
            raise SystemExit(f"fleet.sh {' '.join(args)} failed ({done.returncode}):\n{done.stdout}{done.stderr}")
        return done.stdout

    def replica_port(self, index: int) -> int:
        return self.port + index


# --- 1. overhead --------------------------------------------------------------------------------------

def round_trips(port: int, count: int) -> list[float]:
    """``count`` sequential solves over one kept-alive connection; seconds each."""
    times = []
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        reader = sock.makefile("rb")
        for _ in range(count):
            started = time.perf_counter()
            sock.sendall(REQUEST)
            length = None
            status = reader.readline()
            while (line := reader.readline()) not in (b"\r\n", b""):
                name, _, value = line.partition(b":")
                if name.strip().lower() == b"content-length":
                    length = int(value)
            reader.read(length)
            times.append(time.perf_counter() - started)
            if not status.startswith(b"HTTP/1.1 200"):
                raise SystemExit(f"solve on port {port} answered {status!r}")
    return times


def overhead(fleet: Fleet, rounds: int, per_round: int) -> dict:
    direct_port, lb_port = fleet.replica_port(1), fleet.port
    round_trips(direct_port, 300)
    round_trips(lb_port, 300)
    direct, through, differences, quiet = [], [], [], []
    for r in range(rounds):
        order = [(direct_port, direct), (lb_port, through)]
        if r % 2:
            order.reverse()
        medians = {}
        for port, into in order:
            times = round_trips(port, per_round)
            into.extend(times)
            medians[port] = statistics.median(times)
        differences.append(medians[lb_port] - medians[direct_port])
        quiet.append((medians[direct_port], medians[lb_port]))
    quietest = min(quiet)  # the round whose direct p50 was lowest: the least disturbed one
    result = {
        "quietest_round_us": {"direct_p50": quietest[0] * 1e6, "haproxy_p50": quietest[1] * 1e6,
                              "difference": (quietest[1] - quietest[0]) * 1e6},
        "direct_p50_us": statistics.median(direct) * 1e6, "haproxy_p50_us": statistics.median(through) * 1e6,
        "direct_p99_us": percentile(direct, 99) * 1e6, "haproxy_p99_us": percentile(through, 99) * 1e6,
        "p50_difference_us": (statistics.median(through) - statistics.median(direct)) * 1e6,
        "per_round_difference_median_us": statistics.median(differences) * 1e6,
        "round_trips_each": len(direct), "load": load(),
    }
    return result


# --- 2. chaos -----------------------------------------------------------------------------------------

class Connection:
    """One kept-alive HTTP/1.1 connection to HAProxy."""

    def __init__(self, port: int):
        self.port = port
        self.reader = self.writer = None

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None

    async def solve(self) -> str:
        """'200', another status code, 'connection error' (refused, reset, or closed without an
        answer) or 'timeout' (no answer within 10 s, the server's own request deadline)."""
        try:
            async with asyncio.timeout(10):
                if self.writer is None:
                    self.reader, self.writer = await asyncio.open_connection("127.0.0.1", self.port)
                self.writer.write(REQUEST)
                await self.writer.drain()
                status = await self.reader.readline()
                if not status:
                    raise ConnectionError("closed before an answer")
                length, close = 0, False
                while (line := await self.reader.readline()) not in (b"\r\n", b""):
                    name, _, value = line.partition(b":")
                    name = name.strip().lower()
                    if name == b"content-length":
                        length = int(value)
                    elif name == b"connection" and value.strip().lower() == b"close":
                        close = True
                await self.reader.readexactly(length)
            if close:
                self.close()
            return status.split()[1].decode()
        except TimeoutError:
            self.close()
            return "timeout"
        except (OSError, ConnectionError, asyncio.IncompleteReadError, IndexError):
            self.close()
            return "connection error"


HTTP_POOL = 16  # kept-alive connections at most, as a client library's pool holds


async def http_client(port: int, rate: float, duration: float) -> list:
    """Plain solves through HAProxy at ``rate`` a second for ``duration`` seconds, each due at
    its own time whether or not the ones before are answered, over a pool of at most
    ``HTTP_POOL`` kept-alive connections (a request due while all are busy waits for one, and
    its time counts from when it was due); retried once, 50 to 150 ms later on a new
    connection, after a connection error or a 503. Returns ``(due, latency, ok, attempts,
    outcome)`` per request."""
    idle: list[Connection] = []
    slots = asyncio.Semaphore(HTTP_POOL)
    records = []

    async def one(sent: float) -> None:
        async with slots:
            await attempt(sent)

    async def attempt(sent: float) -> None:
        connection = idle.pop() if idle else Connection(port)
        outcome, attempts = await connection.solve(), 1
        first, first_at = outcome, time.monotonic()
        if outcome in ("connection error", "503"):
            # A short, jittered pause first: HAProxy has already retried on every replica it
            # could, so an immediate second try would meet the same moment.
            connection.close()
            await asyncio.sleep(random.uniform(0.05, 0.15))
            outcome, attempts = await connection.solve(), 2
        records.append((sent, time.monotonic() - sent, outcome == "200", attempts, outcome, first, first_at))
        idle.append(connection)

    start = time.monotonic()
    tasks = []
    for k in range(int(duration * rate)):
        at = start + k / rate
        delay = at - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(time.monotonic())))
    await asyncio.gather(*tasks)
    for connection in idle:
        connection.close()
    return records


def http_client_process(port: int, rate: float, duration: float) -> subprocess.Popen:
    """The HTTP client in a process of its own, so that the rigs' event loop does not delay it
    (and it does not delay them); time.monotonic() is the same clock in both on Linux."""
    return subprocess.Popen([sys.executable, __file__, "--http-client", str(port), str(rate), str(duration)],
                            stdout=subprocess.PIPE, text=True)


async def chaos(fleet: Fleet, duration: float, rig_count: int, rate_hz: float, http_rate: float) -> dict:
    stop = asyncio.Event()
    url = f"ws://127.0.0.1:{fleet.port}/v1/stream"
    rigs = [Rig(url, f"rig{i:02d}", rate_hz=rate_hz) for i in range(rig_count)]
    tasks = [asyncio.create_task(rig.run(stop)) for rig in rigs]
    for rig in rigs:
        await asyncio.wait_for(rig.connected.wait(), timeout=60)
    start = time.monotonic()
    http = http_client_process(fleet.port, http_rate, duration)
    events = {"load_at_start": load()}

    async def at(offset: float) -> None:
        await asyncio.sleep(max(0.0, start + offset - time.monotonic()))

    await at(duration / 3)
    events["placement_before_kill"] = {rig.name: rig.replica for rig in rigs}
    events["connection_before_kill"] = {rig.name: rig.connection for rig in rigs}
    events["kill_command"] = time.monotonic()
    await asyncio.to_thread(fleet.run, "kill", "1")
    events["kill_done"] = time.monotonic()
    await at(2 * duration / 3)
    for index in (2, 3):
        events[f"placement_before_restart_{index}"] = {rig.name: rig.replica for rig in rigs}
        events[f"connection_before_restart_{index}"] = {rig.name: rig.connection for rig in rigs}
        events[f"restart_{index}_start"] = time.monotonic()
        await asyncio.to_thread(fleet.run, "restart", str(index))
        events[f"restart_{index}_end"] = time.monotonic()
    await at(duration)
    stop.set()
    await asyncio.gather(*tasks)
    out, _ = await asyncio.to_thread(http.communicate)
    if http.returncode != 0:
        raise SystemExit(f"the HTTP client failed ({http.returncode})")
    return analyse(rigs, [tuple(r) for r in json.loads(out)], start, events, duration, rate_hz)


def analyse(rigs: list[Rig], http: list, start: float, events: dict, duration: float, rate_hz: float) -> dict:
    out: dict = {"rigs": len(rigs), "rate_hz": rate_hz, "duration_s": duration, "load_at_start": events["load_at_start"]}
    frames = sum(len(r.first_sent) for r in rigs)
    out["frames_sent"] = frames
    out["frames_lost_total"] = sum(len(r.lost()) for r in rigs)
    out["frames_duplicated_total"] = sum(len(r.duplicated()) for r in rigs)
    out["error_answers_total"] = sum(1 for r in rigs for a in r.answers if a.error)

    # Before anything happens: from 5 s in (connections settled) to the kill.
    kill = events["kill_command"]
    baseline = {r.name: [a.latency for a in r.answers if start + 5 <= a.sent < kill] for r in rigs}
    out["baseline_p50_ms"] = percentile([x for v in baseline.values() for x in v], 50) * 1e3
    out["baseline_p99_ms"] = percentile([x for v in baseline.values() for x in v], 99) * 1e3
    out["baseline_answers"] = sum(len(v) for v in baseline.values())
    out["baseline_later_than_100ms"] = sum(1 for v in baseline.values() for x in v if x * 1e3 > LATE_MS)
    out["ticks_skipped_while_reconnecting"] = sum(r.skipped_ticks() for r in rigs)

    # The kill. Its moment: the first close any of its rigs saw (SIGKILL closes the sockets).
    victims = [r for r in rigs if events["placement_before_kill"][r.name] == "iik1"]
    closes = [rc.closed_at for r in victims for rc in r.reconnects if kill <= rc.closed_at]
    killed_at = min(closes) if closes else events["kill_done"]
    back, tracked_within, back_to = [], [], []
    for rig in victims:
        old = events["connection_before_kill"][rig.name]
        later = [a for a in rig.answers if a.connection > old]
        if not later:
            back.append(float("inf"))
            tracked_within.append(None)
            continue
        back.append(later[0].answered - killed_at)
        back_to.append(later[0].replica)
        first_tracked = next((k + 1 for k, a in enumerate(later) if all(a.tracked)), None)
        tracked_within.append(first_tracked)
    out["kill"] = {
        "rigs_on_killed_replica": len(victims),
        "fleet_sh_kill_to_first_close_ms": (killed_at - kill) * 1e3,
        "answering_again_after_s": {"max": max(back, default=float("nan")), "median": statistics.median(back) if back else float("nan")},
        "answering_again_on": sorted(set(back_to)),
        "first_tracked_answer_at_frame": tracked_within,
        "lost": sum(1 for r in victims for f in r.lost() if killed_at - 1 <= r.first_sent[f]),
        "answers_later_than_100ms": sum(1 for r in rigs for a in r.answers
                                        if killed_at - 1 <= a.sent < killed_at + 5 and a.latency * 1e3 > LATE_MS),
    }
    # Rigs on the replicas that stay up (never reconnected from the kill to the rolling restart).
    roll_start = events["restart_2_start"]
    stayed = [r for r in rigs if r not in victims and not any(kill <= rc.closed_at < roll_start for rc in r.reconnects)]
    window = [a.latency for r in stayed for a in r.answers if killed_at <= a.sent < roll_start]
    before = [x for r in stayed for x in baseline[r.name]]
    out["kill"]["staying_rigs"] = len(stayed)
    out["kill"]["staying_p99_before_ms"] = percentile(before, 99) * 1e3
    out["kill"]["staying_p99_after_ms"] = percentile(window, 99) * 1e3
    out["kill"]["staying_p99_change_ms"] = out["kill"]["staying_p99_after_ms"] - out["kill"]["staying_p99_before_ms"]

    # The rolling restart: from the first SIGTERM to 2 s after the last replica is back.
    roll_end = events["restart_3_end"] + 2.0
    in_roll = lambda t: roll_start <= t < roll_end  # noqa: E731
    roll = {
        "restart_2_s": events["restart_2_end"] - events["restart_2_start"],
        "restart_3_s": events["restart_3_end"] - events["restart_3_start"],
        "frames_sent": sum(1 for r in rigs for t in r.first_sent.values() if in_roll(t)),
        "lost": sum(1 for r in rigs for f in r.lost() if in_roll(r.first_sent[f])),
        "duplicated": sum(1 for r in rigs for f in r.duplicated() if in_roll(r.first_sent[f])),
        "resent": sum(1 for r in rigs for f in r.resent if in_roll(r.first_sent[f])),
        "reconnects": sum(1 for r in rigs for rc in r.reconnects if in_roll(rc.closed_at)),
        "close_codes": sorted({str(rc.close_code) for r in rigs for rc in r.reconnects if in_roll(rc.closed_at)}),
        "failed_reconnect_attempts": sum(len(rc.failures) for r in rigs for rc in r.reconnects if in_roll(rc.closed_at)),
    }
    late = [a for r in rigs for a in r.answers if in_roll(a.sent) and a.latency * 1e3 > LATE_MS]
    roll["answers_later_than_100ms"] = len(late)
    roll["late_answers_resent_after_reconnect"] = sum(1 for a in late if a.resent)
    roll["late_answers_first_on_new_connection"] = sum(1 for a in late if a.reset and not a.resent)
    roll["latest_answer_ms"] = max((a.latency for r in rigs for a in r.answers if in_roll(a.sent)), default=0) * 1e3
    for index, other in ((2, 3), (3, 2)):
        s, e = events[f"restart_{index}_start"], events[f"restart_{index}_end"]
        staying = [r for r in rigs if events[f"placement_before_restart_{index}"][r.name] == f"iik{other}"
                   and not any(s <= rc.closed_at < e for rc in r.reconnects)]
        inside = [a.latency for r in staying for a in r.answers if s <= a.sent < e]
        prior = [x for r in staying for x in baseline[r.name]]
        roll[f"restart_{index}_staying_rigs"] = len(staying)
        roll[f"restart_{index}_staying_p99_before_ms"] = percentile(prior, 99) * 1e3
        roll[f"restart_{index}_staying_p99_during_ms"] = percentile(inside, 99) * 1e3
    sent_in_roll = [q for q in http if in_roll(q[0])]
    roll["http_requests"] = len(sent_in_roll)
    roll["http_failed_after_retry"] = sum(1 for q in sent_in_roll if not q[2])
    roll["http_retried"] = sum(1 for q in sent_in_roll if q[3] > 1)
    roll["http_outcomes_failed"] = sorted({q[4] for q in sent_in_roll if not q[2]})
    roll["http_p99_ms"] = percentile([q[1] for q in sent_in_roll], 99) * 1e3
    out["rolling_restart"] = roll
    out["http_total"] = {"requests": len(http), "failed_after_retry": sum(1 for q in http if not q[2]),
                         "retried": sum(1 for q in http if q[3] > 1),
                         "rate_per_s": len(http) / duration if duration else 0,
                         "p50_ms": percentile([q[1] for q in http], 50) * 1e3,
                         "p99_ms": percentile([q[1] for q in http], 99) * 1e3}
    out["final_placement"] = dict(sorted({r.replica: sum(1 for x in rigs if x.replica == r.replica) for r in rigs}.items()))
    out["load"] = load()
    return out


def verdict(ok: bool) -> str:
    return "meets the bar" if ok else "MISSES the bar"


def report(results: dict) -> None:
    if "overhead" in results:
        o = results["overhead"]
        print(f"\n== Overhead: plain solve, one kept-alive connection, {o['round_trips_each']} round trips each ({o['load']})")
        print(f"   direct to a replica   p50 {o['direct_p50_us']:7.1f} us   p99 {o['direct_p99_us']:7.1f} us")
        print(f"   through HAProxy       p50 {o['haproxy_p50_us']:7.1f} us   p99 {o['haproxy_p99_us']:7.1f} us")
        print(f"   p50 difference        {o['p50_difference_us']:7.1f} us (median of per-round differences "
              f"{o['per_round_difference_median_us']:.1f} us): {verdict(o['p50_difference_us'] <= OVERHEAD_P50_US_MAX)} "
              f"(<= {OVERHEAD_P50_US_MAX:.0f} us)")
        q = o["quietest_round_us"]
        print(f"   the quietest round    direct p50 {q['direct_p50']:.1f} us, through HAProxy {q['haproxy_p50']:.1f} us: "
              f"difference {q['difference']:.1f} us")
    if "chaos" not in results:
        return
    c = results["chaos"]
    k, r = c["kill"], c["rolling_restart"]
    print(f"\n== Chaos: {c['rigs']} rigs x 2 tracks at {c['rate_hz']:.0f} Hz and HTTP solves at 200/s through HAProxy, "
          f"{c['duration_s']:.0f} s ({c['load_at_start']} at the start, {c['load']} at the end)")
    print(f"   frames sent {c['frames_sent']}, lost {c['frames_lost_total']}, answered twice {c['frames_duplicated_total']}, "
          f"error answers {c['error_answers_total']}; ticks skipped while reconnecting {c['ticks_skipped_while_reconnecting']}")
    print(f"   before the kill (from 5 s in): p50 {c['baseline_p50_ms']:.2f} ms, p99 {c['baseline_p99_ms']:.2f} ms, "
          f"{c['baseline_later_than_100ms']} of {c['baseline_answers']} answers later than 100 ms")
    back = k["answering_again_after_s"]
    print(f"   kill replica 1 ({k['rigs_on_killed_replica']} rigs on it; first close seen {k['fleet_sh_kill_to_first_close_ms']:.0f} ms "
          f"after fleet.sh kill started):")
    print(f"     answering again after max {back['max'] * 1e3:.0f} ms, median {back['median'] * 1e3:.0f} ms, on {', '.join(k['answering_again_on'])}: "
          f"{verdict(back['max'] <= BACK_WITHIN_S)} (<= {BACK_WITHIN_S * 1e3:.0f} ms)")
    within = [f for f in k["first_tracked_answer_at_frame"]]
    ok = all(f is not None and f <= TRACKED_WITHIN_FRAMES for f in within)
    print(f"     first tracked answer at frame {within} of the new connection: {verdict(ok)} (<= {TRACKED_WITHIN_FRAMES})")
    print(f"     frames lost {k['lost']}, answers later than 100 ms around the kill {k['answers_later_than_100ms']}")
    print(f"     rigs on the replicas that stayed up ({k['staying_rigs']}): p99 {k['staying_p99_before_ms']:.2f} ms before, "
          f"{k['staying_p99_after_ms']:.2f} ms after the kill, change {k['staying_p99_change_ms']:+.2f} ms: "
          f"{verdict(k['staying_p99_change_ms'] <= P99_CHANGE_MS_MAX)} (<= {P99_CHANGE_MS_MAX:.0f} ms)")
    print(f"   rolling restart of replicas 2 and 3 (restart took {r['restart_2_s']:.1f} s and {r['restart_3_s']:.1f} s; "
          f"{r['reconnects']} reconnects, close codes {', '.join(r['close_codes']) or '-'}, "
          f"{r['failed_reconnect_attempts']} failed reconnect attempts):")
    print(f"     frames {r['frames_sent']}: lost {r['lost']}, answered twice {r['duplicated']}: "
          f"{verdict(r['lost'] == 0 and r['duplicated'] == 0)} (0); {r['resent']} sent again after a reconnect "
          f"(unanswered when their replica closed the connection)")
    print(f"     answers later than 100 ms: {r['answers_later_than_100ms']} ({r['late_answers_resent_after_reconnect']} of them "
          f"frames re-sent after a reconnect), latest {r['latest_answer_ms']:.0f} ms: {verdict(r['answers_later_than_100ms'] == 0)} (0)")
    for index in (2, 3):
        if not r[f"restart_{index}_staying_rigs"]:
            print(f"     while replica {index} restarts, no rig is on the other replica (all moved there while it restarted)")
            continue
        print(f"     while replica {index} restarts, the {r[f'restart_{index}_staying_rigs']} rigs on the other: p99 "
              f"{r[f'restart_{index}_staying_p99_before_ms']:.2f} ms before the kill, {r[f'restart_{index}_staying_p99_during_ms']:.2f} ms during")
    print(f"     HTTP: {r['http_requests']} requests, {r['http_retried']} retried, {r['http_failed_after_retry']} failed after the retry"
          f"{' (' + ', '.join(r['http_outcomes_failed']) + ')' if r['http_outcomes_failed'] else ''}, p99 {r['http_p99_ms']:.1f} ms: "
          f"{verdict(r['http_failed_after_retry'] == 0)} (0)")
    h = c["http_total"]
    print(f"   HTTP over the whole run: {h['requests']} requests ({h['rate_per_s']:.0f}/s), {h['retried']} retried, "
          f"{h['failed_after_retry']} failed, p50 {h['p50_ms']:.2f} ms, p99 {h['p99_ms']:.1f} ms; rigs at the end: {c['final_placement']}")


def main() -> int:
    try:
        import uvloop  # the service's own loop: less of the bench's time per frame
        uvloop.install()
    except ImportError:
        pass
    if sys.argv[1:2] == ["--http-client"]:  # the HTTP client's own process (see http_client_process)
        port, rate, duration = int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
        print(json.dumps(asyncio.run(http_client(port, rate, duration))))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=90.0, help="seconds of the chaos run (events at 1/3 and 2/3)")
    parser.add_argument("--rigs", type=int, default=24)
    parser.add_argument("--rate", type=float, default=90.0, help="frames a second per rig")
    parser.add_argument("--http-rate", type=float, default=200.0, help="HTTP solves a second")
    parser.add_argument("--rounds", type=int, default=20, help="overhead rounds (300 round trips each way each)")
    parser.add_argument("--skip-overhead", action="store_true")
    parser.add_argument("--skip-chaos", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    args = parser.parse_args()
    if args.duration < 15:
        parser.error("--duration must be at least 15 s (the kill and restarts need time to be seen)")

    fleet = Fleet(PROJECT / "build" / "bench-fleet")
    print(f"bench_fleet: starting {REPLICAS} replicas behind HAProxy on 127.0.0.1:{fleet.port} ({load()})", flush=True)
    results: dict = {}
    try:
        print(fleet.run("up", str(REPLICAS)).strip(), flush=True)
        if not args.skip_overhead:
            results["overhead"] = overhead(fleet, args.rounds, 300)
            report({"overhead": results["overhead"]})
        if not args.skip_chaos:
            print(f"\nbench_fleet: chaos run of {args.duration:.0f} s ...", flush=True)
            results["chaos"] = asyncio.run(chaos(fleet, args.duration, args.rigs, args.rate, args.http_rate))
            report({"chaos": results["chaos"]})
    finally:
        print(fleet.run("down").strip())
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
