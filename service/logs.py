"""The service's logging: uvicorn's set-up plus our ``iik`` logger, in text or JSON lines.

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


def log_config(settings) -> dict:
    """A ``logging.config.dictConfig`` for ``settings`` (level, format, access log)."""
    config = copy.deepcopy(LOGGING_CONFIG)
    config["loggers"]["iik"] = {"handlers": ["default"], "level": settings.log_level.upper(), "propagate": False}
    filters = config.setdefault("filters", {})
    filters["once_per_interval"] = {"()": OncePerInterval}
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
