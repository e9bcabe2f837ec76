"""deploy/haproxy.cfg as a public door, run for real by deploy/fleet.sh: HAProxy's log never
holds a key from a URL (a client-aborted ``?key=`` stream was logged with the key in clear), and
the replicas count each rig against the address HAProxy saw, never one the rig names in its own
``X-Forwarded-For``.

One fleet of one replica, with at most one stream per client address (``IIK_MAX_STREAMS_PER_ADDRESS``
reaches the replica), so that a refusal shows which address a stream was counted against. And
deploy/fleet.sh's own doors: HAProxy killed is seen by ``status`` and started again by ``up``; a
lost pid file does not orphan a live process; ``010`` is ten and ``08`` eight; ``fleet.env`` is
data, never run as shell.
"""
from __future__ import annotations

import os
import signal
import socket
import struct
import sys
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).parent))
from conftest import alive, new_fleet  # noqa: E402

SECRET = "fleet-door-key-Yx72"
WAIT = 30.0


@pytest.fixture(scope="module")
def door(tmp_path_factory):
    fleet = new_fleet(tmp_path_factory.mktemp("doors") / "run", IIK_MAX_STREAMS_PER_ADDRESS="1")
    fleet.run("up", "1")
    try:
        yield fleet
    finally:
        fleet.run("down", check=False)


def stream_from(fleet, address: str, forwarded_for: str | None = None):
    parts = urlsplit(fleet.url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=WAIT, source_address=(address, 0))
    headers = {"X-Forwarded-For": forwarded_for} if forwarded_for else None
    return connect(fleet.ws_url, sock=sock, open_timeout=WAIT, additional_headers=headers)


def test_a_client_aborted_stream_is_logged_without_its_key(door):
    parts = urlsplit(door.url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=WAIT)
    sock.sendall(b"GET /v1/stream?key=%s&rig=4 HTTP/1.1\r\nHost: iik\r\nUpgrade: websocket\r\n"
                 b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                 b"Sec-WebSocket-Version: 13\r\n\r\n" % SECRET.encode())
    assert b" 101 " in sock.recv(65536)
    # Reset, not closed: the abort HAProxy logs even with dontlog-normal.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()
    log = door.dir / "haproxy.log"
    door.wait_until("HAProxy logs the aborted stream", lambda: "/v1/stream" in log.read_text(errors="replace"))
    text = log.read_text(errors="replace")
    assert SECRET not in text and "rig=4" not in text, text


def test_a_rig_is_counted_against_the_address_haproxy_saw(door):
    with stream_from(door, "127.0.0.1", "198.51.100.1"):
        # Naming another address does not give the same peer another share.
        with pytest.raises(InvalidStatus) as refused:
            with stream_from(door, "127.0.0.1", "198.51.100.2"):
                pass
        assert refused.value.response.status_code == 429
        # Another peer has its own: the replica believes HAProxy's X-Forwarded-For.
        with stream_from(door, "127.0.0.2", "127.0.0.1"):
            pass


# --- fleet.sh: HAProxy watched, numbers, fleet.env, lost pid files --------------------------------

def test_status_sees_haproxy_gone_and_up_brings_it_back(door):
    pid = door.haproxy_pid()
    os.kill(pid, signal.SIGKILL)
    door.wait_until("HAProxy gone", lambda: not alive(pid))
    done = door.run("status", check=False)
    assert done.returncode != 0 and "HAProxy is not running" in done.stderr
    door.run("up", "1")
    assert door.haproxy_pid() != pid and alive(door.haproxy_pid())
    assert door.run("status").returncode == 0
    assert httpx.get(door.url + "/readyz", timeout=WAIT).status_code == 200


def test_a_lost_pid_file_does_not_orphan_a_replica(door):
    replica = door.pids()[1]
    (door.dir / "replica-1.pid").unlink()
    (door.dir / "haproxy.pid").unlink()
    assert door.pids()[1] == replica  # found again by its port and run directory
    assert door.haproxy_pid() is not None  # and its pid file written again
    assert door.states()[1] == "ready"


@pytest.mark.parametrize("number", ["010", "08"])
def test_numbers_with_leading_zeros_are_decimal(door, number):
    # A fleet of one is running: "up 010" is ten replicas, not eight; "up 08" is not a bash error.
    done = door.run("up", number, check=False)
    assert done.returncode != 0 and "already running" in done.stderr and "bash" not in done.stderr
    done = door.run("kill", "0" + number, check=False)
    assert done.returncode != 0 and f"no replica '0{number}'" in done.stderr and "value too great" not in done.stderr


def test_fleet_env_is_read_as_data_never_run(door, tmp_path):
    env_file = door.dir / "fleet.env"
    kept = env_file.read_text()
    witness = tmp_path / "ran"
    try:
        env_file.write_text(kept + f"touch {witness}\n")
        done = door.run("status", check=False)
        assert done.returncode != 0 and "is damaged" in done.stderr
        assert not witness.exists()
    finally:
        env_file.write_text(kept)
