"""deploy/haproxy.cfg as a public door, run for real by deploy/fleet.sh: HAProxy's log never
holds a key from a URL (a client-aborted ``?key=`` stream was logged with the key in clear), and
the replicas count each rig against the address HAProxy saw, never one the rig names in its own
``X-Forwarded-For``.

One fleet of one replica, with at most one stream per client address (``IIK_MAX_STREAMS_PER_ADDRESS``
reaches the replica), so that a refusal shows which address a stream was counted against.
"""
from __future__ import annotations

import socket
import struct
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).parent))
from conftest import new_fleet  # noqa: E402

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
