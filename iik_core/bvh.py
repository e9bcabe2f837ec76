"""Reader for Biovision hierarchy (BVH) motion-capture files.

The format
----------
A BVH file has two sections. ``HIERARCHY`` describes a skeleton as nested
``ROOT``/``JOINT`` blocks. Each block holds an ``OFFSET x y z``, an optional
``CHANNELS n name...`` list and any number of child ``JOINT`` blocks, plus at
most one ``End Site { OFFSET x y z }``. ``MOTION`` follows with
``Frames: N``, ``Frame Time: T`` and N rows. Each row has one value per
declared channel, in the order the channels appear in the hierarchy.

What the reader accepts
-----------------------
Layout can vary freely. It accepts LF, CRLF or CR line endings (mixed
within a file too), tabs, runs of spaces, any indentation, blank lines and
trailing whitespace. Braces may sit on their own lines or on the keyword
lines (``ROOT Hips {``, ``End Site { OFFSET 0 0 1 }``). Keywords and channel
names may use any capitalisation (channel names are normalised to
``Xposition`` ... ``Zrotation``). Numbers may be written like ``.0083333``
or ``1e-3``. A UTF-8 byte-order mark and a missing final newline are both
fine. Files that are not valid UTF-8 are decoded as Latin-1.

Some structural rules are fixed:

* In a joint block, ``OFFSET`` comes first, then ``CHANNELS``, then the
  children. ``CHANNELS`` may be left out or be ``CHANNELS 0``. A joint can
  have 1 to 6 distinct channels in any order, and position channels are
  allowed on any joint, not only the root.
* A joint's name is the rest of its ``ROOT``/``JOINT`` line, up to a ``{``.
  If the name contains spaces, the words are joined with single spaces.
* Only one ``ROOT`` is supported. A second ``ROOT`` block is refused,
  because consumers of :class:`Motion` rely on ``joints[0]`` being the
  single root of every joint.
* ``MOTION`` must stand on a line of its own.

Error policy
------------
The reader does not guess or repair anything. Whenever a file cannot be
taken at face value it raises :class:`BVHError`. The message is one line,
``<path>: line <n>: <problem>``, and the line part is left out when no single
line is at fault. Problems that raise include:

* fewer or more frames than ``Frames`` declares;
* a row with the wrong number of values;
* a non-numeric value, NaN or infinity;
* a channel count that disagrees with the names listed;
* an unknown channel name, unbalanced braces or a missing ``OFFSET``;
* a bad ``Frames`` or ``Frame Time`` value;
* duplicate joint names, or an empty or binary file.

Lower-level exceptions (OSError, UnicodeDecodeError, ValueError from
number parsing) never escape.

Speed
-----
The hierarchy is small, so it is tokenised line by line. The MOTION rows
are handled with no Python code per frame: one ``bytes.split`` and one
numpy conversion. Per-row value counts come from vectorised byte arithmetic,
which finds where each token starts and which line it is on. A 1 MB file
parses in a few tens of milliseconds.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["BVHError", "Joint", "Motion", "read_bvh", "parse_bvh"]

_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_BY_LOWER = {name.lower(): name for name in _CHANNELS}
_POSITIONS = _CHANNELS[:3]
_KEYWORDS = {"{", "}", "ROOT", "JOINT", "END", "OFFSET", "CHANNELS", "MOTION", "HIERARCHY"}

# Python's float() (and numpy's) also accept "nan", "infinity" and "1_000";
# a BVH number is a plain decimal, optionally with an exponent.
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z", re.ASCII)
_NUMBER_BYTES = re.compile(_NUMBER.pattern.encode("ascii"))
_TOKEN = re.compile(r"[{}]|[^\s{}]+")
_FRAMES_LINE = re.compile(r"\s*frames\s*:(.*)", re.IGNORECASE)
_FRAME_TIME_LINE = re.compile(r"\s*frame\s+time\s*:(.*)", re.IGNORECASE)
_LISTED_JOINTS = 12


class BVHError(ValueError):
    """Raised for any unreadable/malformed BVH.

    ``str(err)`` is one line: ``'<path>: <problem>'``, or
    ``'<path>: line 42: <problem>'`` when a line is at fault. Errors raised
    by this module also set ``err.path`` and ``err.line`` (else ``None``).
    """

    path: str | None = None
    line: int | None = None


def _error(path: str, problem: str, line: int | None = None) -> BVHError:
    where = f"{path}: " if line is None else f"{path}: line {line}: "
    err = BVHError(" ".join((where + problem).splitlines()))
    err.path, err.line = path, line
    return err


def _show(token: str) -> str:
    """Quote a token for a message, keeping the message short and on one line."""
    text = token if len(token) <= 40 else token[:37] + "..."
    return '"' + "".join(c if c.isprintable() else repr(c)[1:-1] for c in text) + '"'


@dataclass(frozen=True, eq=False)
class Joint:
    """One ROOT/JOINT of the hierarchy. ``eq=False`` because fields hold arrays."""

    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...]
    channel_index: int
    end_site: np.ndarray | None
    children: tuple[int, ...]

    @property
    def rotation_channels(self) -> tuple[str, ...]:
        return tuple(c for c in self.channels if c.endswith("rotation"))

    @property
    def rotation_columns(self) -> np.ndarray:
        columns = [i for i, c in enumerate(self.channels) if c.endswith("rotation")]
        return np.array(columns, dtype=np.intp) + self.channel_index

    @property
    def position_columns(self) -> np.ndarray:
        columns = [self.channels.index(c) for c in _POSITIONS if c in self.channels]
        return np.array(columns, dtype=np.intp) + self.channel_index


@dataclass(frozen=True, eq=False, repr=False)
class Motion:
    """A parsed BVH file: the skeleton in file order and its frames."""

    path: str
    joints: tuple[Joint, ...]
    frames: np.ndarray
    frame_time: float
    sha256: str

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.frames.shape[1])

    @cached_property
    def _indices(self) -> dict[str, int]:
        return {joint.name: i for i, joint in enumerate(self.joints)}

    def joint_index(self, name: str) -> int:
        try:
            return self._indices[name]
        except KeyError:
            raise _error(self.path, f"unknown joint {_show(str(name))}; {self._nearest_names(str(name))}") from None

    def _nearest_names(self, name: str) -> str:
        """The joints named most like ``name`` first (case aside: thigh_R finds Thigh_r), then the
        rest, cut after ``_LISTED_JOINTS``: a long skeleton's list must not hide the one meant."""
        import difflib

        names = [joint.name for joint in self.joints]
        lowered = {n.lower(): n for n in names}
        close = [lowered[n] for n in difflib.get_close_matches(name.lower(), list(lowered), n=5, cutoff=0.5)]
        ordered = close + [n for n in names if n not in close]
        known = ", ".join(ordered[:_LISTED_JOINTS])
        if len(names) > _LISTED_JOINTS:
            known += f", ... ({len(names)} joints)"
        return (f"closest: {', '.join(close)}; known joints: {known}" if close else f"known joints: {known}")

    def joint(self, name: str) -> Joint:
        return self.joints[self.joint_index(name)]

    def __repr__(self) -> str:
        return (
            f"Motion(path={self.path!r}, joints={len(self.joints)}, frames={self.n_frames}x"
            f"{self.n_channels}, frame_time={self.frame_time!r}, sha256={self.sha256[:12]!r}...)"
        )


def read_bvh(path: str | os.PathLike) -> Motion:
    """Read and parse a BVH file. Every failure is a :class:`BVHError` naming ``path``."""
    name = os.fsdecode(path)
    try:
        with open(path, "rb") as handle:
            raw = handle.read()
    except OSError as exc:
        raise _error(name, f"cannot read file: {exc.strerror or exc}") from exc
    if b"\0" in raw:
        raise _error(name, "not a text file (contains NUL bytes; UTF-16 is not supported)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_bvh(text, path=name, sha256=hashlib.sha256(raw).hexdigest())


def parse_bvh(text: str, path: str = "<string>", sha256: str | None = None) -> Motion:
    """Parse BVH text. ``path`` only labels errors; ``sha256`` defaults to that of the UTF-8 text."""
    if sha256 is None:
        sha256 = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()
    text = text.removeprefix("\ufeff")
    if not text.strip():
        raise _error(path, "empty file")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    motion_at = _find_motion(lines)
    joints = _HierarchyParser(lines, motion_at, path).parse()
    if motion_at is None:
        raise _error(path, 'missing MOTION section: no line "MOTION" after the hierarchy')
    n_frames, frame_time, data_start = _parse_motion_header(lines, motion_at, path)
    n_channels = sum(len(joint.channels) for joint in joints)
    frames = _parse_frames(lines, data_start, n_frames, n_channels, path)
    return Motion(path=path, joints=joints, frames=frames, frame_time=frame_time, sha256=sha256)


# --- HIERARCHY ---------------------------------------------------------------


def _find_motion(lines: list[str]) -> int | None:
    for i, line in enumerate(lines):
        if line.strip().upper() == "MOTION":
            return i
    return None


class _Tokens:
    """The hierarchy as a stream of (token, 1-based line) pairs."""

    def __init__(self, lines: list[str], motion_at: int | None, path: str):
        self._items = [(m.group(), n) for n, line in enumerate(lines, 1) for m in _TOKEN.finditer(line)]
        self._pos = 0
        self.path = path
        self.end = "the end of the file" if motion_at is None else f"MOTION (line {motion_at + 1})"

    def peek(self) -> tuple[str, int] | None:
        return self._items[self._pos] if self._pos < len(self._items) else None

    def take(self, what: str) -> tuple[str, int]:
        item = self.peek()
        if item is None:
            raise _error(self.path, f"expected {what}, reached {self.end}")
        self._pos += 1
        return item

    def expect(self, keyword: str, what: str) -> int:
        """Consume ``keyword`` (any case) and return its line; ``what`` describes it in errors."""
        token, line = self.take(what)
        if token.upper() != keyword.upper():
            raise _error(self.path, f"expected {what}, got {_show(token)}", line)
        return line


class _HierarchyParser:
    """Builds the joint table iteratively: deep skeletons must not hit Python's recursion limit."""

    def __init__(self, lines: list[str], motion_at: int | None, path: str):
        self.tokens = _Tokens(lines[:motion_at], motion_at, path)
        self.path = path
        self.has_motion = motion_at is not None
        self.names: list[str] = []
        self.index_of: dict[str, int] = {}
        self.parents: list[int] = []
        self.offsets: list[np.ndarray] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_sites: list[np.ndarray | None] = []
        self.opened_at: list[int] = []
        self.open: list[int] = []

    def parse(self) -> tuple[Joint, ...]:
        item = self.tokens.peek()
        if item is None or item[0].upper() != "HIERARCHY":
            got = self.tokens.end if item is None else _show(item[0])
            problem = f'missing HIERARCHY section: expected "HIERARCHY", got {got}'
            raise _error(self.path, problem, item and item[1])
        self.tokens.take("HIERARCHY")
        self._open_joint(self.tokens.expect("ROOT", "ROOT"), parent=-1)
        while self.open:
            self._step()
        self._check_trailing()
        return self._joints()

    def _step(self) -> None:
        current = self.open[-1]
        item = self.tokens.peek()
        if item is None:
            raise _error(
                self.path,
                f"unbalanced braces: joint {_show(self.names[current])} opened at line "
                f"{self.opened_at[current]} is not closed before {self.tokens.end}",
            )
        token, line = self.tokens.take('"}"')
        keyword = token.upper()
        if keyword == "JOINT":
            self._open_joint(line, parent=current)
        elif keyword == "END":
            self._read_end_site(current)
        elif token == "}":
            self.open.pop()
        else:
            raise _error(
                self.path,
                f'expected JOINT, End Site or "}}" in joint {_show(self.names[current])}, got {_show(token)}',
                line,
            )

    def _open_joint(self, line: int, parent: int) -> None:
        name = self._read_name(line)
        if name in self.index_of:
            first = self.opened_at[self.index_of[name]]
            problem = f"duplicate joint name {_show(name)} (first defined at line {first})"
            raise _error(self.path, problem, line)
        owner = f"joint {_show(name)}"
        self.tokens.expect("{", f'"{{" after {owner}')
        self.index_of[name] = len(self.names)
        self.names.append(name)
        self.parents.append(parent)
        self.opened_at.append(line)
        self.offsets.append(self._read_offset(owner))
        self.channels.append(self._read_channels(owner))
        self.end_sites.append(None)
        self.open.append(len(self.names) - 1)

    def _read_name(self, line: int) -> str:
        words = []
        while (item := self.tokens.peek()) and item[1] == line and item[0] not in ("{", "}"):
            words.append(self.tokens.take("name")[0])
        if not words:
            raise _error(self.path, "joint without a name", line)
        return " ".join(words)

    def _read_offset(self, owner: str) -> np.ndarray:
        self.tokens.expect("OFFSET", f"OFFSET of {owner}")
        values = []
        for _ in range(3):
            token, line = self.tokens.take(f"3 numbers after OFFSET of {owner}")
            if not _NUMBER.match(token):
                raise _error(self.path, f"OFFSET of {owner} expects 3 numbers, got {_show(token)}", line)
            values.append(float(token))
        offset = np.array(values, dtype=np.float64)
        if not np.isfinite(offset).all():
            raise _error(self.path, f"OFFSET of {owner} is not finite", line)
        offset.setflags(write=False)
        return offset

    def _read_channels(self, owner: str) -> tuple[str, ...]:
        item = self.tokens.peek()
        if item is None or item[0].upper() != "CHANNELS":
            return ()
        _, line = self.tokens.take("CHANNELS")
        count_token, _ = self.tokens.take(f"channel count of {owner}")
        if not (count_token.isascii() and count_token.isdigit()):
            problem = f"CHANNELS of {owner} needs a non-negative integer count, got {_show(count_token)}"
            raise _error(self.path, problem, line)
        count = int(count_token)
        names: list[str] = []
        while (item := self.tokens.peek()) and item[0].lower() in _CHANNEL_BY_LOWER:
            names.append(_CHANNEL_BY_LOWER[self.tokens.take("channel")[0].lower()])
        if len(names) < count and item and item[0].upper() not in _KEYWORDS:
            raise _error(self.path, f"unknown channel name {_show(item[0])} in CHANNELS of {owner}", item[1])
        if len(names) != count:
            declared = f"{count} channel" + ("" if count == 1 else "s")
            raise _error(self.path, f"CHANNELS of {owner} declares {declared} but lists {len(names)}", line)
        repeated = sorted({c for c in names if names.count(c) > 1})
        if repeated:
            raise _error(self.path, f"CHANNELS of {owner} repeats {', '.join(repeated)}", line)
        return tuple(names)

    def _read_end_site(self, joint: int) -> None:
        owner = f"End Site of joint {_show(self.names[joint])}"
        token, line = self.tokens.take('"Site" after "End"')
        if token.upper() != "SITE":
            raise _error(self.path, f'expected "End Site", got {_show("End " + token)}', line)
        if self.end_sites[joint] is not None:
            raise _error(self.path, f"joint {_show(self.names[joint])} has more than one End Site", line)
        self.tokens.expect("{", f'"{{" after {owner}')
        self.end_sites[joint] = self._read_offset(owner)
        self.tokens.expect("}", f'"}}" closing {owner}')

    def _check_trailing(self) -> None:
        item = self.tokens.peek()
        if item is None:
            return
        token, line = item
        if token.upper() == "ROOT":
            raise _error(self.path, "a second ROOT: files with several skeletons are not supported", line)
        if token == "}":
            raise _error(self.path, 'unbalanced braces: "}" without a matching "{"', line)
        if token.upper() == "MOTION":
            raise _error(self.path, "MOTION must stand on a line of its own", line)
        if not self.has_motion:
            problem = f'missing MOTION section: expected "MOTION" after the hierarchy, got {_show(token)}'
            raise _error(self.path, problem, line)
        raise _error(self.path, f"unexpected {_show(token)} after the end of the hierarchy", line)

    def _joints(self) -> tuple[Joint, ...]:
        children: list[list[int]] = [[] for _ in self.names]
        for i, parent in enumerate(self.parents):
            if parent >= 0:
                children[parent].append(i)
        starts = np.cumsum([0] + [len(c) for c in self.channels])
        return tuple(
            Joint(
                name=self.names[i],
                parent=self.parents[i],
                offset=self.offsets[i],
                channels=self.channels[i],
                channel_index=int(starts[i]),
                end_site=self.end_sites[i],
                children=tuple(children[i]),
            )
            for i in range(len(self.names))
        )


# --- MOTION -----------------------------------------------------------------


def _next_nonblank(lines: list[str], start: int) -> int | None:
    for i in range(start, len(lines)):
        if lines[i].strip():
            return i
    return None


def _header_value(
    lines: list[str], after: int, pattern: re.Pattern, label: str, path: str
) -> tuple[str, int]:
    """The value on the first non-blank line after ``after`` and that line's index, if it matches."""
    at = _next_nonblank(lines, after + 1)
    if at is None:
        raise _error(path, f'expected "{label}" after line {after + 1}, reached the end of the file')
    match = pattern.fullmatch(lines[at])
    if match is None:
        raise _error(path, f'expected "{label}", got {_show(lines[at].strip())}', at + 1)
    return match.group(1).strip(), at


def _parse_motion_header(lines: list[str], motion_at: int, path: str) -> tuple[int, float, int]:
    """``(n_frames, frame_time, index of the first data line)``."""
    value, frames_at = _header_value(lines, motion_at, _FRAMES_LINE, "Frames: <count>", path)
    if not (value.isascii() and value.isdigit()):
        raise _error(path, f"Frames must be a non-negative integer, got {_show(value)}", frames_at + 1)
    value_t, time_at = _header_value(lines, frames_at, _FRAME_TIME_LINE, "Frame Time: <seconds>", path)
    frame_time = float(value_t) if _NUMBER.match(value_t) else float("nan")
    if not (np.isfinite(frame_time) and frame_time > 0):
        problem = f"Frame Time must be a positive number of seconds, got {_show(value_t)}"
        raise _error(path, problem, time_at + 1)
    return int(value), frame_time, time_at + 1


def _token_lines(data: bytes) -> np.ndarray:
    """The 0-based line of every token ``data.split()`` yields, in the same order."""
    b = np.frombuffer(data, dtype=np.uint8)
    space = (b == 32) | ((b >= 9) & (b <= 13))  # exactly bytes.split()'s whitespace
    starts = ~space
    starts[1:] &= space[:-1]
    return np.searchsorted(np.flatnonzero(b == 10), np.flatnonzero(starts))


def _parse_frames(lines: list[str], start: int, n_frames: int, n_channels: int, path: str) -> np.ndarray:
    data = "\n".join(lines[start:]).encode("utf-8")
    tokens = data.split()
    token_lines = _token_lines(data) + (start + 1)  # 1-based file lines
    if n_channels == 0:
        if tokens:
            problem = "the hierarchy declares no channels but MOTION has values"
            raise _error(path, problem, int(token_lines[0]))
        return np.zeros((n_frames, 0))
    per_line = np.bincount(token_lines)
    row_lines = np.flatnonzero(per_line)
    row_sizes = per_line[row_lines]
    _check_rows(row_lines, row_sizes, n_frames, n_channels, path)
    values = _to_floats(tokens, data, token_lines, path)
    return values.reshape(n_frames, n_channels)


def _check_rows(
    row_lines: np.ndarray, row_sizes: np.ndarray, n_frames: int, n_channels: int, path: str
) -> None:
    """Every non-blank row holds one value per channel, and there are exactly ``n_frames`` rows."""
    n_rows = len(row_sizes)
    bad = np.flatnonzero(row_sizes != n_channels)
    if bad.size:
        row, line, size = int(bad[0]), int(row_lines[bad[0]]), int(row_sizes[bad[0]])
        if row == n_rows - 1 and size < n_channels and n_rows <= n_frames:
            raise _error(
                path,
                f"truncated MOTION: Frames declares {n_frames} frames but only {row} complete frames were "
                f"found (frame {row + 1} at line {line} stops after {size} of {n_channels} values)",
            )
        problem = f"frame {row + 1} has {size} values, expected {n_channels} values (one per channel)"
        raise _error(path, problem, line)
    if n_rows < n_frames:
        problem = f"truncated MOTION: Frames declares {n_frames} frames but only {n_rows} were found"
        raise _error(path, problem)
    if n_rows > n_frames:
        raise _error(
            path,
            f"more frames than declared: Frames declares {n_frames} but {n_rows} were found "
            f"(frame {n_frames + 1} at line {int(row_lines[n_frames])})",
        )


def _to_floats(tokens: list[bytes], data: bytes, token_lines: np.ndarray, path: str) -> np.ndarray:
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        values = None
    if values is None or b"_" in data:  # numpy silently reads "1_0" as 10
        index = next((i for i, t in enumerate(tokens) if not _NUMBER_BYTES.match(t)), None)
        if index is None:
            raise _error(path, "MOTION values could not be read as numbers")
        token = tokens[index].decode("utf-8", "replace")
        raise _error(path, f"not a number: {_show(token)}", int(token_lines[index]))
    finite = np.isfinite(values)
    if not finite.all():
        index = int(np.flatnonzero(~finite)[0])
        token = tokens[index].decode("ascii", "replace")
        problem = f"value {_show(token)} is not finite (NaN and infinity are refused)"
        raise _error(path, problem, int(token_lines[index]))
    return values
