"""WebSocket tracks: per connection, the last answer's dofs of each (model, track name).

A ``solve`` request naming ``"track"`` is answered as if the track's last dofs had been sent
as ``previous``, so a rig streaming a limb every frame gets continuous postures without
keeping state itself. ``"reset": true`` answers the frame afresh (the stateless refined
answer) and the track goes on from there.

The state lives in the connection's :class:`TrackTable` and ends with it: nothing is shared
between connections, and a table holds at most :data:`MAX_TRACKS` tracks, so a client cannot
grow the server's memory without bound. A frame that gets an error answer leaves its track
as it was.

A track remembers which load of its model answered it (:attr:`.registry.ModelEntry.generation`).
When the model has been replaced since (a reload), the previous answer belongs to another
model, possibly of other joints: the frame is answered afresh, as with ``reset``, and its answer
says so in ``warnings``.
"""
from __future__ import annotations

import re

import numpy as np

from . import compute
from .errors import ApiError, describe

MAX_TRACKS = 64
TRACK_NAME = re.compile(r"[A-Za-z0-9_.:-]{1,64}")


def parse_track(fields: dict) -> tuple[str, bool] | None:
    """Take ``track`` and ``reset`` out of a solve request's fields: ``(name, reset)``, or
    ``None`` for an untracked request. Raises :class:`ApiError` naming the field."""
    name = fields.pop("track", None)
    reset = fields.pop("reset", None)
    if name is None:
        if reset is not None:
            raise _invalid("reset", "only applies to a request naming a track")
        return None
    if type(name) is not str or not valid_track_name(name):
        raise _invalid("track", f"must be a name of 1 to 64 letters, digits or _ . : -, got {describe(name)}")
    if reset is not None and type(reset) is not bool:
        raise _invalid("reset", f"must be true or false, got {describe(reset)}")
    return name, bool(reset)


def valid_track_name(name: str) -> bool:
    return TRACK_NAME.fullmatch(name) is not None


class TrackTable:
    """One connection's tracks: ``(model id, track name)`` → the last answer's dofs (the
    core's own array, so the next frame needs no conversion or check of it)."""

    def __init__(self, limit: int = MAX_TRACKS) -> None:
        self.limit = limit
        self._last: dict[tuple[str, str], np.ndarray] = {}
        self._generation: dict[tuple[str, str], int] = {}  # the model load that answered the last frame
        # Per track held, the operation answering its next frame (no reset): one per track, so
        # a rig's every frame needs neither a new object nor its name checked again.
        self._next: dict[tuple[str, str], TrackedSolve] = {}

    def __len__(self) -> int:
        return len(self._last)

    def frame(self, name: str, reset: bool) -> "TrackedSolve":
        """The operation answering one frame of track ``name``."""
        return TrackedSolve(self, name, reset)

    def next_frame(self, model_id: str, name: str) -> TrackedSolve | None:
        """:meth:`frame` without reset for a track this table holds (its name was checked when
        it started), else None."""
        return self._next.get((model_id, name))

    def previous(self, key: tuple[str, str], reset: bool) -> np.ndarray | None:
        if key not in self._last and len(self._last) >= self.limit:
            raise ApiError(422, "too_many_tracks",
                           f"this connection already has {self.limit} tracks, the most it may keep; reuse a "
                           "track's name (with \"reset\": true to start it afresh) or open another connection")
        return None if reset else self._last.get(key)

    def replaced(self, key: tuple[str, str], generation: int) -> bool:
        """Whether the track's last frame was answered by another load of its model."""
        return self._generation.get(key, generation) != generation

    def store(self, key: tuple[str, str], dofs: np.ndarray, generation: int = 0) -> None:
        self._last[key] = dofs
        self._generation[key] = generation
        if key not in self._next:
            self._next[key] = TrackedSolve(self, key[1], False)


class TrackedSolve:
    """``operation(entry, req)`` for one frame of a track, as :mod:`.compute`'s operations are.

    The track's state is read when the frame is answered, not when it is parsed: an array
    message may hold several frames of one track, each following the one before.
    """

    __slots__ = ("table", "name", "reset")

    def __init__(self, table: TrackTable, name: str, reset: bool) -> None:
        self.table, self.name, self.reset = table, name, reset

    def __call__(self, entry, req) -> dict:
        key = (entry.id, self.name)
        previous = self.table.previous(key, self.reset)
        replaced = previous is not None and self.table.replaced(key, entry.generation)
        answer, dofs = compute.solve_tracked(entry, req, None if replaced else previous)
        self.table.store(key, dofs, entry.generation)  # only once answered: an error leaves the track as it was
        if replaced:
            answer.setdefault("warnings", []).append(
                f"the model {entry.id} was replaced (its file was reloaded) since this track's last frame: the track "
                f"started afresh from this frame")
        return answer


def _invalid(field: str, problem: str) -> ApiError:
    return ApiError(422, "invalid_request", f"{field}: {problem}", [{"field": field, "message": problem}])
