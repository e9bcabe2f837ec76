"""The service's logging: uvicorn's set-up plus our ``iik`` logger, in text or JSON lines.

Every record passes :class:`SafeFields` on its way to the handler: a key is never written
(an ``Authorization`` value, a ``Bearer`` token, a ``key`` query parameter, the key-bearing
WebSocket subprotocol; at ``debug`` the WebSocket library logs every header of an upgrade), and
a field cannot forge a line (a newline or other control character in a model file's name or a
request's path is written escaped, ``\\n``), in text and JSON alike.

Two filters keep the log useful under load:

- :class:`QuietConnections` drops uvicorn's one-line-per-WebSocket-connection messages when
  the access log is off (with many rigs reconnecting they are access logging by another name);
- :class:`OncePerInterval` lets through one record per kind of repeated failure every
  ``ACCEPT_LOG_INTERVAL`` seconds and drops its traceback: at the open-files limit asyncio
  logs every failed ``accept()`` with a traceback, 180,000 of them in 40 s; a client sending
  requests that are not HTTP gets uvicorn's "Invalid HTTP request received." once per request
  (5,000 of them wrote 205 KB of log in 3 s); the WebSocket's refusals (see
  service/websocket.py) would repeat once per frame or connection of a misbehaving client.
"""
from __future__ import annotations

import copy
import json
import logging
import re
import threading
import time

from uvicorn.config import LOGGING_CONFIG

ACCEPT_LOG_INTERVAL = 10.0
# Records (the start of their message, before any argument) that repeat once per connection
# attempt or request.
INVALID_HTTP = "Invalid HTTP request received."
WS_FLOOD = "closed a WebSocket connection that sends control frames faster than"
WS_BAD_UTF8 = "closed a WebSocket connection whose text frame is not UTF-8"
WS_FRAGMENTS = "closed a WebSocket connection whose message has more than"
_REPEATING = ("socket.accept() out of system resource", "Exceeded concurrency limit.", INVALID_HTTP,
              WS_FLOOD, WS_BAD_UTF8, WS_FRAGMENTS)


# What carries a key in a log record's text: the value after it is replaced by REDACTED.
_SECRETS = re.compile(r"(?i)(authorization:\s*|\bbearer\s+)[^\r\n\"']*|([?&]key=|\biik-key\.)[^\s&\"',]*")
REDACTED = "[redacted]"
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def safe_text(text: str) -> str:
    """``text`` with any key replaced by REDACTED and control characters escaped."""
    text = _SECRETS.sub(lambda found: (found.group(1) or found.group(2)) + REDACTED, text)
    return _CONTROL.sub(lambda found: found.group().encode("unicode_escape").decode("ascii"), text)


class SafeFields(logging.Filter):
    """Rewrites a record's message and arguments with :func:`safe_text` (see the module's notes).

    The arguments are rewritten one by one, not the formatted message, because uvicorn's access
    formatter reads them itself."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = safe_text(record.msg)
        args = record.args
        if isinstance(args, tuple):
            record.args = tuple(_safe_arg(arg) for arg in args)
        elif isinstance(args, dict):
            record.args = {name: _safe_arg(arg) for name, arg in args.items()}
        return True


def _safe_arg(arg):
    """A number as it is (``%d`` and ``%.1f`` still format it); anything else (a path, an
    error, a string) as its safe text."""
    if arg is None or isinstance(arg, (int, float)):
        return arg
    return safe_text(arg if isinstance(arg, str) else str(arg))


def log_config(settings) -> dict:
    """A ``logging.config.dictConfig`` for ``settings`` (level, format, access log)."""
    config = copy.deepcopy(LOGGING_CONFIG)
    config["loggers"]["iik"] = {"handlers": ["default"], "level": settings.log_level.upper(), "propagate": False}
    filters = config.setdefault("filters", {})
    filters["once_per_interval"] = {"()": OncePerInterval}
    filters["safe_fields"] = {"()": SafeFields}
    for handler in config["handlers"].values():
        handler.setdefault("filters", []).append("safe_fields")
    # A logger's filters see only the records logged on it, not those of its children: the
    # service's own repeating warnings are logged on iik.service.
    config["loggers"]["iik.service"] = {"level": settings.log_level.upper(), "filters": ["once_per_interval"]}
    config["loggers"]["asyncio"] = {"handlers": ["default"], "level": "WARNING", "propagate": False,
                                    "filters": ["once_per_interval"]}
    error_filters = ["once_per_interval"]
    if not settings.access_log:
        filters["quiet_connections"] = {"()": QuietConnections}
        error_filters.append("quiet_connections")
    config["loggers"]["uvicorn.error"]["filters"] = error_filters
    if settings.log_format == "json":
        for formatter in config["formatters"].values():
            formatter.clear()
            formatter["()"] = JsonFormatter
    return config


class QuietConnections(logging.Filter):
    """Drops uvicorn's one-line-per-WebSocket-connection messages."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.msg if isinstance(record.msg, str) else ""
        return not (message.startswith('%s - "WebSocket') or message in ("connection open", "connection closed"))


class OncePerInterval(logging.Filter):
    """One record per kind of repeating failure per interval, without its traceback; the
    next one that passes says how many were dropped."""

    def __init__(self, interval: float = ACCEPT_LOG_INTERVAL) -> None:
        super().__init__()
        self.interval = interval
        self._last: dict[str, float] = {}
        self._dropped: dict[str, int] = {}
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.msg if isinstance(record.msg, str) else ""
        kind = next((k for k in _REPEATING if message.startswith(k)), None)
        if kind is None:
            return True
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -self.interval) < self.interval:
                self._dropped[kind] = self._dropped.get(kind, 0) + 1
                return False
            self._last[kind] = now
            dropped = self._dropped.pop(kind, 0)
        reason = record.exc_info[1] if record.exc_info else None
        # The first line of the formatted message: the record's own words and arguments, without
        # the context asyncio appends on the next lines.
        text = record.getMessage().split("\n", 1)[0]
        record.msg = text + (f": {reason}" if reason else "") + (
            f" ({dropped} more like it in the last {self.interval:g} s)" if dropped else "")
        record.args = None
        record.exc_info = record.exc_text = None
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message (and the traceback, if any)."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False)

    converter = time.gmtime
