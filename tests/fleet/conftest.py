"""Fixtures for the fleet tests: ``deploy/fleet.sh`` run for real, HAProxy and ``iik serve``
replicas on loopback ports of their own.

The session's fleet (``fleet``) is 3 replicas of the shipped models behind HAProxy, in a run
directory under pytest's temporary directory and on a block of free ports, so that it never
meets a fleet or a server someone else runs on this machine. Tests that change it (kill,
restart, drain) put it back as they found it: 3 replicas ready. It is stopped with
``fleet.sh down`` at the end, and the test checks that nothing it started is left.

test_kubernetes.py needs podman and the image: it is collected only with ``--container IMAGE``
(.ci/run's Kubernetes step), like tests/container.
"""
from __future__ import annotations

import os
import random
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parents[2]
FLEET = PROJECT / "deploy" / "fleet.sh"
IIK = Path(sys.executable).with_name("iik")
REPLICAS = 3


def pytest_ignore_collect(collection_path, config):
    if collection_path.name == "test_kubernetes.py" and not config.getoption("container"):
        return True
    return None


def free_block(count: int) -> int:
    """The first of ``count`` consecutive loopback ports that are all free now."""
    rng = random.Random()
    for _ in range(200):
        first = rng.randrange(20000, 60000 - count)
        sockets = []
        try:
            for port in range(first, first + count):
                sock = socket.socket()
                sockets.append(sock)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(("127.0.0.1", port))
            return first
        except OSError:
            continue
        finally:
            for sock in sockets:
                sock.close()
    raise RuntimeError(f"no {count} consecutive free ports found on 127.0.0.1")


def port_is_free(port: int) -> bool:
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@dataclass
class Line:
    index: int
    port: int
    pid: int | None
    state: str


@dataclass
class Fleet:
    """One run directory of deploy/fleet.sh and the ports it was given."""

    dir: Path
    port: int
    base_port: int
    env_extra: dict = field(default_factory=dict)

    @property
    def env(self) -> dict:
        return {**os.environ, "IIK_FLEET_DIR": str(self.dir), "IIK_FLEET_PORT": str(self.port),
                "IIK_FLEET_BASE_PORT": str(self.base_port), "IIK_FLEET_IIK": str(IIK), **self.env_extra}

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"

    def replica_port(self, index: int) -> int:
        return self.base_port + index - 1

    def replica_url(self, index: int) -> str:
        return f"http://127.0.0.1:{self.replica_port(index)}"

    def run(self, *args: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
        done = subprocess.run(["bash", str(FLEET), *args], env=self.env, capture_output=True, text=True,
                              timeout=timeout, stdin=subprocess.DEVNULL)
        if check and done.returncode != 0:
            pytest.fail(f"fleet.sh {' '.join(args)} exited {done.returncode}:\n{done.stdout}{done.stderr}\n{self.logs()}")
        return done

    def start(self, *args: str) -> subprocess.Popen:
        """fleet.sh in the background (its output in the run directory)."""
        out = (self.dir / f"fleet-{'-'.join(args)}.out").open("w")
        return subprocess.Popen(["bash", str(FLEET), *args], env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)

    def status(self) -> list[Line]:
        lines = []
        for text in self.run("status").stdout.splitlines():
            index, port, pid, state = text.split()
            lines.append(Line(int(index), int(port), None if pid == "-" else int(pid), state))
        return lines

    def states(self) -> dict[int, str]:
        return {line.index: line.state for line in self.status()}

    def pids(self) -> dict[int, int | None]:
        return {line.index: line.pid for line in self.status()}

    def haproxy_pid(self) -> int | None:
        path = self.dir / "haproxy.pid"
        return int(path.read_text()) if path.exists() else None

    def admin(self, command: str) -> str:
        """One command of HAProxy's runtime API, on the fleet's admin socket."""
        with socket.socket(socket.AF_UNIX) as sock:
            sock.settimeout(5)
            sock.connect(str(self.dir / "haproxy.sock"))
            sock.sendall(command.encode() + b"\n")
            chunks = []
            while chunk := sock.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks).decode()

    def haproxy_states(self) -> dict[str, str]:
        """HAProxy's state of each replica, by server name (iik1, ...): UP, DOWN, DRAIN, ..."""
        lines = self.admin("show stat").splitlines()
        header = lines[0].lstrip("# ").split(",")
        rows = [dict(zip(header, line.split(","))) for line in lines[1:] if line]
        return {r["svname"]: r["status"] for r in rows if r["pxname"] == "iik" and r["svname"] not in ("FRONTEND", "BACKEND")}

    def wait_until(self, what: str, predicate, timeout: float = 60.0):
        """Polls ``predicate`` until it returns something true; fails naming ``what`` after ``timeout``
        (a bound against hanging, not a speed check)."""
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() > deadline:
                pytest.fail(f"{what}: not after {timeout:.0f} s (fleet.sh status: {self.states()}, "
                            f"HAProxy: {self.haproxy_states()})")
            time.sleep(0.1)

    def restore(self, replicas: int = REPLICAS) -> None:
        """Every replica ready again, as the session's tests expect to find the fleet."""
        for index, state in self.states().items():
            if state != "ready":
                self.run("restart", str(index))
        assert self.states() == {i: "ready" for i in range(1, replicas + 1)}

    def processes(self) -> list[tuple[int, str]]:
        """Every live process of this fleet, whoever started it: HAProxy on its configuration and
        any `iik serve` on one of its replica ports."""
        marks = [f"{self.dir}/haproxy.cfg"] + [f"--port {self.replica_port(i)} " for i in range(1, REPLICAS + 1)]
        found = []
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit() and alive(int(entry.name)):
                line = cmdline(int(entry.name))
                if any(mark in line for mark in marks) and ("haproxy" in line or " serve " in line):
                    found.append((int(entry.name), line.strip()))
        # A replica's own children (its heavy-work processes, forked with its command line) go
        # with it: the fleet's processes are those whose parent is none of them.
        pids = {pid for pid, _ in found}
        return [(pid, line) for pid, line in found if parent_of(pid) not in pids]

    def logs(self) -> str:
        parts = []
        for path in sorted(self.dir.glob("*.log")) if self.dir.exists() else []:
            text = path.read_text(errors="replace").splitlines()[-25:]
            parts.append(f"----- {path} (last lines) -----\n" + "\n".join(text))
        return "\n".join(parts)


def new_fleet(root: Path, **env) -> Fleet:
    first = free_block(1 + REPLICAS)
    return Fleet(root, first, first + 1, dict(env))


@pytest.fixture(scope="session")
def fleet(tmp_path_factory, request) -> Fleet:
    started = new_fleet(tmp_path_factory.mktemp("fleet") / "run")
    started.run("up", str(REPLICAS))
    try:
        yield started
    finally:
        done = started.run("down", check=False)
        if request.session.testsfailed:
            sys.stderr.write(f"\n{started.logs()}\n")
        assert done.returncode == 0, done.stderr
        left = started.processes()
        assert not left, f"fleet.sh down left processes running: {left}"


@pytest.fixture
def ready_fleet(fleet) -> Fleet:
    """The session's fleet, every replica ready before and after the test."""
    fleet.restore()
    yield fleet
    fleet.restore()


def parent_of(pid: int) -> int | None:
    """A process's parent pid (from /proc), None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rpartition(")")[2].split()[1])
