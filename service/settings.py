"""The service's settings: one typed object, read from ``IIK_*`` environment variables.

Every field ``name`` is read from ``IIK_<NAME>`` (upper case). ``iik serve`` options override
the environment; with ``--workers N`` the options travel to the worker processes through the
same variables, so a worker builds exactly the settings its parent validated.

We validate with a plain pydantic model rather than pydantic-settings: the mapping is one line
per field and it keeps the package's dependencies to what it already needs.
"""
from __future__ import annotations

import ipaddress
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from iik_core import folders

ENV_PREFIX = "IIK_"
MIB = 1024 * 1024

LogLevel = Literal["critical", "error", "warning", "info", "debug"]
LogFormat = Literal["text", "json"]
Seconds = Annotated[float, Field(gt=0, le=3600)]


class SettingsError(ValueError):
    """An environment variable (or option) with a value the service cannot use."""


def default_models_dir() -> tuple[Path, ...]:
    """``./models`` when it exists (the contract's default), else the shipped models: the same
    default as every other ``iik`` command (one definition, in ``iik_core.cli``).

    Imported here, when the default is needed: the lean parent of ``iik serve --workers N``
    reads its settings without importing the numerical modules that ``iik_core.cli`` brings."""
    from iik_core import cli

    return (cli.fallback_models_dir(),)


class Settings(BaseModel):
    """What the service needs to know; see ``docs/service.md`` for the table of variables."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    models_dir: tuple[Path, ...] = Field(
        default_factory=default_models_dir, min_length=1,
        description="models folders of SKELETON/LIMB.iikm files, in order (the first folder wins on equal model ids)")
    host: str = Field("127.0.0.1", min_length=1, description="interface to listen on")
    port: Annotated[int, Field(ge=0, le=65535)] = Field(8000, description="TCP port (0: any free port)")
    workers: Annotated[int, Field(ge=1, le=64)] = Field(1, description="server processes")
    batch_limit: Annotated[int, Field(ge=1)] = Field(10_000, description="most targets in one batch or WebSocket array")
    max_body_bytes: Annotated[int, Field(ge=1024)] = Field(8 * MIB, description="largest HTTP request body")
    ws_max_message_bytes: Annotated[int, Field(ge=1024)] = Field(
        1 * MIB, description="largest WebSocket message answered; larger ones get an error answer"
    )
    cors_origins: tuple[str, ...] = Field((), description="allowed CORS origins (empty: no CORS)")
    log_level: LogLevel = "info"
    log_format: LogFormat = Field("text", description="text lines, or one JSON object per line")
    access_log: bool = Field(False, description="log one line per request (costs throughput)")
    # Heavy work (see service/work.py).
    work_budget: Annotated[int, Field(ge=1)] = Field(
        1_000_000, description="most work units one request (or WebSocket message) may ask for: refined "
                               "targets × iterations, plain targets, 20 × candidates; over it, 413 too_much_work")
    request_timeout: Seconds = Field(10.0, description="seconds a request's computation may take before it is "
                                                       "stopped (503 deadline_exceeded)")
    compute_threads: Annotated[int, Field(ge=1, le=64)] = Field(2, description="threads per worker for heavy work")
    # Heavy HTTP requests in processes of their own (see service/heavy.py); 0: on the threads.
    heavy_workers: Annotated[int, Field(ge=0, le=64)] = Field(
        1, description="heavy-work processes per server process (0: heavy work on the threads)")
    heavy_worker_max_mib: Annotated[int, Field(ge=16)] = Field(
        1024, description="a heavy-work process whose own memory passes this after a request is replaced")
    # Connections (see service/connections.py).
    max_connections: Annotated[int, Field(ge=16)] = Field(
        4096, description="open connections per worker, WebSocket streams included; past it idle ones are "
                          "closed, then requests get 503")
    max_streams_per_address: Annotated[int, Field(ge=1)] = Field(
        256, description="open WebSocket streams per client address, per worker; past it an upgrade gets 429")
    stream_idle_timeout: Seconds = Field(60.0, description="seconds a WebSocket stream may stay open without "
                                                           "sending a message")
    idle_timeout: Seconds = Field(5.0, description="seconds a kept-alive connection may wait for its next request")
    header_timeout: Seconds = Field(10.0, description="seconds a connection may take to send a request's headers")
    body_timeout: Seconds = Field(30.0, description="seconds a request may take to send its whole body")
    shutdown_timeout: Seconds = Field(10.0, description="seconds a graceful shutdown waits for requests in flight")
    max_header_bytes: Annotated[int, Field(ge=1024, le=1024 * 1024)] = Field(
        16 * 1024, description="largest request header block (request line and headers); over it, 431")
    # The client's address (see docs/service.md, "Running it in public").
    forwarded_allow_ips: tuple[str, ...] = Field(
        (), description="addresses or networks of the proxies whose X-Forwarded-For names the client "
                        "(empty: none is trusted, the peer's address is the client's; '*': any peer)")
    # API keys (see service/keys.py): off unless a file is named.
    api_keys_file: Path | None = Field(None, description="file of SHA-256 hashes of the API keys (one per line)")
    metrics_keys_file: Path | None = Field(None, description="file of SHA-256 hashes of the keys that open /metrics")
    # Models (see service/registry.py).
    max_model_bytes: Annotated[int, Field(ge=1024)] = Field(256 * MIB, description="largest model file loaded")
    watch_interval: Annotated[float, Field(ge=0, le=3600)] = Field(
        0.5, description="seconds between two looks at the models folders for added, replaced or removed files "
                         "(0: reload only on SIGHUP, iik reload or POST /v1/admin/reload)")

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value):
        # The environment carries a comma-separated list.
        if isinstance(value, str):
            return tuple(part.strip() for part in value.split(",") if part.strip())
        return value

    @field_validator("models_dir", mode="before")
    @classmethod
    def _split_folders(cls, value):
        # One folder or several: "models:../my-models" (os.pathsep), a path, or a sequence of them.
        if isinstance(value, (str, Path)):
            return tuple(folders.split(str(value), ""))
        return value

    @field_validator("forwarded_allow_ips", mode="before")
    @classmethod
    def _split_proxies(cls, value):
        if isinstance(value, str):
            value = tuple(part.strip() for part in value.split(",") if part.strip())
        for entry in value:
            if entry == "*":
                continue
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError:
                raise ValueError(f"{entry!r} is not an IP address or network (e.g. 10.0.0.5, 10.0.0.0/24, or *)") from None
        return value

    @field_validator("log_level", "log_format", mode="before")
    @classmethod
    def _lower_level(cls, value):
        return value.lower() if isinstance(value, str) else value

    @property
    def ws_hard_limit_bytes(self) -> int:
        """The transport's own frame limit: past it the connection closes with 1009.

        Messages between the answered limit and this one are read and answered with an error
        (the connection stays open); the hard limit only protects memory from absurd frames.
        """
        return 4 * self.ws_max_message_bytes

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides) -> "Settings":
        """Settings from ``IIK_*`` variables; ``overrides`` (not None) win over the environment."""
        environ = os.environ if environ is None else environ
        values = {}
        for name in cls.model_fields:
            raw = environ.get(env_name(name))
            if raw is not None and raw.strip() != "":
                values[name] = raw.strip()
        given = {k: v for k, v in overrides.items() if v is not None}
        values.update(given)
        try:
            return cls(**values)
        except ValidationError as err:
            raise SettingsError(_describe(err, given)) from None

    def to_env(self) -> dict[str, str]:
        """The ``IIK_*`` variables that rebuild these settings in another process."""
        out = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if value is None:
                continue  # unset: the other process's default is the same
            if name == "models_dir":
                value = folders.join(value)
            elif isinstance(value, tuple):
                value = ",".join(value)
            elif isinstance(value, bool):
                value = "true" if value else "false"
            out[env_name(name)] = str(value)
        return out


def env_name(field: str) -> str:
    return ENV_PREFIX + field.upper()


def _describe(err: ValidationError, options: Mapping) -> str:
    """Name the option when the bad value came from one, else the environment variable."""
    problem = err.errors(include_url=False)[0]
    field = str(problem["loc"][0]) if problem["loc"] else "settings"
    source = "--" + field.replace("_", "-") if field in options else env_name(field)
    return f"{source}: {problem['msg'].removeprefix('Value error, ')}"
