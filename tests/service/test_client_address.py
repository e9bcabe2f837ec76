"""Which address a request is counted against: the peer's, unless the peer is a proxy named in
``IIK_FORWARDED_ALLOW_IPS`` (none by default), whose ``X-Forwarded-For`` then names the client.

Trusting that header from 127.0.0.1 by default once let any local process pick the address its
limits were counted against: lock out a remote client by naming it, or guess keys with a fresh
address each time. Servers started here over loopback; the per-address stream share (1 here) is
the limit that shows which address a stream was counted against.
"""
from __future__ import annotations

import contextlib
import socket
from urllib.parse import urlsplit

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

WAIT = 30.0


def stream_from(server, address: str, forwarded_for: str):
    """A WebSocket from ``address`` whose upgrade says it forwards for ``forwarded_for``."""
    parts = urlsplit(server.url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=WAIT, source_address=(address, 0))
    return connect(server.ws_url, sock=sock, open_timeout=WAIT,
                   additional_headers={"X-Forwarded-For": forwarded_for})


def test_x_forwarded_for_is_trusted_from_nobody_by_default(test_models_dir, launch):
    server = launch(test_models_dir, env={"IIK_MAX_STREAMS_PER_ADDRESS": "1"})
    with stream_from(server, "127.0.0.1", "198.51.100.1"):
        # Another name in the header is still the same peer: its one stream is open.
        with pytest.raises(InvalidStatus) as refused:
            with stream_from(server, "127.0.0.1", "198.51.100.2"):
                pass
        assert refused.value.response.status_code == 429


def test_a_named_proxy_is_trusted_and_no_one_else(test_models_dir, launch):
    server = launch(test_models_dir, env={"IIK_MAX_STREAMS_PER_ADDRESS": "1", "IIK_FORWARDED_ALLOW_IPS": "127.0.0.1"})
    with contextlib.ExitStack() as held:
        # Behind the proxy, each client has its own share.
        for client in ("198.51.100.1", "198.51.100.2", "198.51.100.3"):
            held.enter_context(stream_from(server, "127.0.0.1", client))
        # A peer that is not the proxy is counted as itself, whatever it names.
        held.enter_context(stream_from(server, "127.0.0.2", "198.51.100.4"))
        with pytest.raises(InvalidStatus) as refused:
            with stream_from(server, "127.0.0.2", "198.51.100.5"):
                pass
        assert refused.value.response.status_code == 429


def test_a_malformed_proxy_address_stops_the_server_with_one_line(test_models_dir, run_iik):
    done = run_iik("serve", "--models-dir", str(test_models_dir), "--port", "0",
                   env={"IIK_FORWARDED_ALLOW_IPS": "127.0.0.1,balancer"})
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert done.stderr.count("\n") == 1 and "IIK_FORWARDED_ALLOW_IPS" in done.stderr and "balancer" in done.stderr
