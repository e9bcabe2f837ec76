"""API keys: optional, off unless ``IIK_API_KEYS_FILE`` (or ``IIK_METRICS_KEYS_FILE``) names a file.

A key file holds one SHA-256 hash per line, 64 hex digits (upper or lower case), the hash of
the key's UTF-8 bytes; blank lines and anything after a ``#`` are ignored, so a line may name
its key's owner. Plain keys are not accepted: the file then holds nothing a reader could use
(make a hash with ``printf %s "$KEY" | sha256sum``). A file that cannot be read, holds a line
that is not such a hash, or holds no hash at all is refused at start, with one line naming the
setting, the file and the line (never the line's text: it may be a key).

A client sends its key as ``Authorization: Bearer <key>``; a WebSocket client may send it at
the upgrade in that header or, for a browser (which cannot set headers on a WebSocket), in its
offered subprotocols: ``iik`` and ``iik-key.<the key's UTF-8 bytes in unpadded base64url>``
(the server answers with ``iik``). That keeps the key out of the URL, which proxies log (the
older ``?key=<key>`` is still read, and removed before any log of ours sees it). service/edge.py checks every request: the key's SHA-256 is looked up in the set
of stored digests, one hash-table probe whatever their number (comparing it with each of
200,000 stored hashes took 15 ms a request). The look-up reveals nothing a timing could use:
what is looked up is a SHA-256 the client cannot steer to a chosen value, and the table's
buckets follow Python's keyed hash of it, not its bytes. The key itself is never logged or
echoed: a ``key`` parameter is removed from the request's query string before anything
(uvicorn's access log included) sees it.

A key file is a regular file of at most ``MAX_KEY_FILE_BYTES``, opened without blocking (a FIFO
or a device is refused at once). Keys are off only when no key setting is present, or with
``IIK_API_KEYS=off``: a key file variable set empty, or a misspelt one, stops the start with
one line instead of serving open (see :func:`check_key_settings`).

Which key opens what (see :meth:`Keys.wanted`): ``/healthz`` and ``/readyz`` (probes) and the
static pages (the viewer's page and files, the API documentation pages and their files) need
none; ``/metrics`` needs a metrics key when ``IIK_METRICS_KEYS_FILE`` is set, else an API key
when those are on; every other path, the plain-solve lane and the WebSocket included, needs an
API key when those are on.

Repeated failures from one address are slowed down (:class:`Failures`): each address has
``FREE_FAILURES`` failed attempts (missing or wrong key), given back at one per
``REFILL_SECONDS``; past them each further failure is answered only after ``FAILURE_DELAY``
seconds, and while ``MAX_DELAYED`` such answers are pending for that address its further
failures are answered 429 ``too_many_attempts`` at once. Every key is checked first, and a
right key is served at once, whatever its address has failed: others' failures never slow it
down (unchecked refusals once locked a rig out of 368 of 369 requests, from an attacker sending
8 keyless requests a second from its address, or from every address behind a balancer).

So the slow-down spares the server and its log from a client that keeps failing; it does not
bound how fast a key can be guessed, since a right guess is answered at once and the refusal of
a wrong one says so. No per-address limit could: a balancer, a NAT or many addresses share or
spread them. What keeps a key from being guessed is its length: the documented recipe makes
256 random bits, which no rate of guessing reaches.
"""
from __future__ import annotations

import os
import re
import stat
import time
from pathlib import Path
from base64 import urlsafe_b64decode
from binascii import Error as Base64Error
from urllib.parse import parse_qsl, urlencode

HASH_LINE = re.compile(r"[0-9a-fA-F]{64}")
MAKE_A_HASH = 'printf %s "$KEY" | sha256sum'

# Paths that never need a key: the probes, and pages and files that are the same on every server.
OPEN_PATHS = frozenset(("/healthz", "/readyz", "/viewer", "/viewer/", "/docs", "/redoc", "/docs/oauth2-redirect"))
OPEN_PREFIXES = ("/viewer/static/", "/docs/assets/")

FREE_FAILURES = 10
REFILL_SECONDS = 6.0  # so 10 failures a minute are answered at once
FAILURE_DELAY = 1.0
MAX_DELAYED = 4
MAX_ADDRESSES = 4096
MAX_KEY_FILE_BYTES = 8 * 1024 * 1024  # about 129,000 hashes of 64 digits and a newline
OFF_SWITCH = "IIK_API_KEYS"
KEY_FILE_SETTINGS = ("IIK_API_KEYS_FILE", "IIK_METRICS_KEYS_FILE")  # addresses remembered (the oldest forgotten first)


class KeyFileError(ValueError):
    """A key file the service cannot use; the message is the one-line start-up error."""


def read_key_file(path: Path, setting: str) -> frozenset[bytes]:
    """The SHA-256 digests a key file holds (see the module's notes)."""
    try:
        text = _read_bounded(Path(path), setting).decode("utf-8")
    except OSError as err:
        raise KeyFileError(f"{setting}: cannot read {path}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise KeyFileError(f"{setting}: {path} is not UTF-8 text: it must hold one SHA-256 hash (64 hex digits) "
                           f"per line") from None
    digests = []
    for number, line in enumerate(text.splitlines(), 1):
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        if not HASH_LINE.fullmatch(entry):
            raise KeyFileError(f"{setting}: {path} line {number} is not a SHA-256 hash (64 hex digits): store each "
                               f"key's hash, not the key ({MAKE_A_HASH})")
        digests.append(bytes.fromhex(entry))
    if not digests:
        raise KeyFileError(f"{setting}: {path} holds no key hash, so every request would be refused; add one "
                           f"({MAKE_A_HASH}) or unset {setting}")
    return frozenset(digests)


def _read_bounded(path: Path, setting: str) -> bytes:
    """The file's bytes: a regular file of at most MAX_KEY_FILE_BYTES. Opened without blocking
    and checked on the open file: a FIFO once hung the start with no line, and /dev/zero was
    read for 2.48 GB."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise KeyFileError(f"{setting}: {path} is not a regular file (a FIFO or a device is never read)")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(MAX_KEY_FILE_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{setting}: {path} is over {MAX_KEY_FILE_BYTES:,} bytes (about "
                           f"{MAX_KEY_FILE_BYTES // 65:,} hashes), more than a key file holds")
    return data


def check_key_settings(environ, settings) -> None:
    """Refuse to serve open by mistake: once any key setting is present (a key file variable
    set empty, a misspelt one such as IIK_API_KEY_FILE), keys off takes IIK_API_KEYS=off.
    Before, such a server served with keys off, and only "API keys off" in its log said so."""
    switch = environ.get(OFF_SWITCH)
    if switch is not None and switch.strip().lower() != "off":
        raise KeyFileError(f"{OFF_SWITCH}={switch!r}: the only value is off (to serve without keys); "
                           f"keys are read from {' or '.join(KEY_FILE_SETTINGS)}")
    given = settings.api_keys_file or settings.metrics_keys_file
    if switch is not None:
        if given:
            raise KeyFileError(f"{OFF_SWITCH}=off and a key file are both set: unset one of them")
        return
    if given:
        return
    for name in sorted(environ):
        if name in KEY_FILE_SETTINGS:
            raise KeyFileError(f"{name} is set but empty, so no key would be read: name the key file, or set "
                               f"{OFF_SWITCH}=off to serve without keys")
        if name.startswith("IIK_") and "KEY" in name.upper() and name != OFF_SWITCH:
            raise KeyFileError(f"{name} is not a setting of the service (the key files are "
                               f"{' and '.join(KEY_FILE_SETTINGS)}): fix its name, or set {OFF_SWITCH}=off "
                               f"to serve without keys")


class Keys:
    """The keys this server was started with: API keys, metrics keys, or both."""

    def __init__(self, api: frozenset[bytes] | None, metrics: frozenset[bytes] | None) -> None:
        self.api = api
        self.metrics = metrics
        self.failures = Failures()

    @classmethod
    def from_settings(cls, settings, environ=None) -> "Keys | None":
        """None when no key file is set (keys are off); raises KeyFileError for a bad file, or
        for key settings that leave keys off without IIK_API_KEYS=off (:func:`check_key_settings`)."""
        check_key_settings(os.environ if environ is None else environ, settings)
        api = read_key_file(settings.api_keys_file, "IIK_API_KEYS_FILE") if settings.api_keys_file else None
        metrics = (read_key_file(settings.metrics_keys_file, "IIK_METRICS_KEYS_FILE")
                   if settings.metrics_keys_file else None)
        return None if api is None and metrics is None else cls(api, metrics)

    def wanted(self, path: str) -> frozenset[bytes] | None:
        """The digests that open ``path``, or None when it needs no key."""
        if path in OPEN_PATHS or path.startswith(OPEN_PREFIXES):
            return None
        if path == "/metrics" and self.metrics is not None:
            return self.metrics
        return self.api


def take_query_key(scope) -> bytes | None:
    """The ``key`` parameter of the query string, removed from the scope (in place, so that
    no log line shows it); None when there is none."""
    query = scope.get("query_string") or b""
    if b"key" not in query:
        return None
    pairs = parse_qsl(query.decode("latin-1"), keep_blank_values=True)
    found = None
    kept = []
    for name, value in pairs:
        if name == "key":
            found = value
        else:
            kept.append((name, value))
    if found is None:
        return None
    scope["query_string"] = urlencode(kept).encode("latin-1")
    return found.encode("latin-1")


SUBPROTOCOL = "iik"  # the one the server answers with, when the client offers it
KEY_SUBPROTOCOL = "iik-key."  # then the key, in unpadded base64url


def take_subprotocol_key(scope) -> bytes | None:
    """The key a WebSocket offered as a subprotocol, removed from the scope's list (so that no
    one answers with it); b"" (a wrong key) when it is not base64url; None when there is none."""
    offered = scope.get("subprotocols")
    if not offered:
        return None
    found = None
    kept = []
    for name in offered:
        if name.startswith(KEY_SUBPROTOCOL):
            found = name[len(KEY_SUBPROTOCOL):]
        else:
            kept.append(name)
    if found is None:
        return None
    scope["subprotocols"] = kept
    try:
        return urlsafe_b64decode(found + "=" * (-len(found) % 4))
    except (Base64Error, ValueError):
        return b""


class Failures:
    """Failed attempts per client address (see the module's notes): ``[allowance, when, pending]``."""

    def __init__(self) -> None:
        self.table: dict[str, list] = {}

    def _state(self, address: str, now: float) -> list:
        state = self.table.get(address)
        if state is None:
            if len(self.table) >= MAX_ADDRESSES:
                self.table.pop(next(iter(self.table)))
            state = self.table[address] = [float(FREE_FAILURES), now, 0]
        else:
            state[0] = min(float(FREE_FAILURES), state[0] + (now - state[1]) / REFILL_SECONDS)
            state[1] = now
        return state

    def saturated(self, address: str) -> bool:
        """Whether the address has MAX_DELAYED slowed answers pending: refuse without checking."""
        state = self.table.get(address)
        return state is not None and state[2] >= MAX_DELAYED

    def failed(self, address: str) -> float:
        """Count one failure; the seconds its answer waits (0 while the address has failures left)."""
        state = self._state(address, time.monotonic())
        state[0] -= 1.0
        return 0.0 if state[0] >= 0 else FAILURE_DELAY

    def delayed(self, address: str, change: int) -> None:
        state = self.table.get(address)
        if state is not None:
            state[2] += change
