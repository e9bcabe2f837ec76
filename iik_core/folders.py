"""Model folders: where model files are looked for, and which file answers for a model id.

A models path is one folder or several, separated by ``os.pathsep`` (``:`` on Linux and macOS,
``;`` on Windows), as ``--models-dir models:../my-models`` or ``IIK_MODELS_DIR``. Each folder
holds ``SKELETON/LIMB.iikm`` files; the file's place is its model id. When several folders hold
the same id, the first folder wins and the others' files are *shadowed*: listed as such, never
served. So the shipped models can be served beside a studio's own, and a studio's retrained
``cmu/right_leg`` in a folder named first replaces the shipped one without touching it.

Every ``iik`` command and ``iik serve`` read folders through this module, so they agree on
which file a model id means and on why a file is left out (its name or its place).
"""
from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

EXTENSION = ".iikm"  # as iik_core.model_file, which this module does not import (it is light)
MODEL_PART = re.compile(r"^[a-z0-9_-]{1,64}$")
SEPARATOR = os.pathsep
# The models shipped with the project sit beside the packages (``<project>/models``).
SHIPPED_MODELS_DIR = Path(__file__).resolve().parent.parent / "models"


class FoldersError(ValueError):
    """A models path that names no folder; the message says what was given."""


def split(text: str, source: str = "--models-dir") -> list[Path]:
    """The folders of a models path, in order, each once. Empty entries (``models:`` from a
    script appending to an unset variable) are ignored; a path of only those is an error."""
    seen, folders = set(), []
    for part in str(text).split(SEPARATOR):
        if not part.strip():
            continue
        folder = Path(part)
        key = os.path.normcase(os.path.abspath(folder))
        if key not in seen:
            seen.add(key)
            folders.append(folder)
    if not folders:
        named = f"{source} {str(text)[:200]!r}" if source else repr(str(text)[:200])
        raise FoldersError(f"{named} names no folder (give DIR, or several as DIR{SEPARATOR}DIR, "
                           f"e.g. models{SEPARATOR}../my-models)")
    return folders


def join(folders: Iterable[Path]) -> str:
    """The models path naming ``folders`` (the inverse of :func:`split`)."""
    return SEPARATOR.join(str(folder) for folder in folders)


def is_shipped(folder: Path) -> bool:
    """Whether ``folder`` is the project's own shipped models (which ``iik train`` leaves alone)."""
    try:
        return SHIPPED_MODELS_DIR.is_dir() and Path(folder).resolve() == SHIPPED_MODELS_DIR
    except OSError:
        return False


@dataclass(frozen=True)
class Found:
    """A model file whose place gives a valid id: ``folder/SKELETON/LIMB.iikm``."""
    model_id: str
    path: Path
    folder: Path


@dataclass(frozen=True)
class Misplaced:
    """A ``*.iikm`` file that names no model: why, in the words ``iik serve`` logs."""
    path: Path
    reason: str


def id_of(folder: Path, path: Path) -> tuple[str, str | None]:
    """The model id a file's place promises (``FOLDER/SKELETON/LIMB.iikm``), or why it has none."""
    relative = path.relative_to(folder)
    if len(relative.parts) != 2:
        return "", f"not at SKELETON/LIMB{EXTENSION} under the models directory"
    skeleton, limb = relative.parts[0], relative.name[: -len(EXTENSION)]
    if not (MODEL_PART.match(skeleton) and MODEL_PART.match(limb)):
        return "", f"{skeleton}/{limb} is not a valid model id (each part must match [a-z0-9_-]{{1,64}})"
    return f"{skeleton}/{limb}", None


def scan(folder: Path, unreadable: Callable[[OSError], None] | None = None) -> tuple[list[Found], list[Misplaced]]:
    """The model files of one folder, sorted by path, and the ``*.iikm`` files that name no
    model. ``unreadable(err)`` is told of each sub-folder that cannot be listed (its models
    would otherwise be missing without a word)."""
    found, misplaced = [], []
    for where, _, names in os.walk(folder, onerror=unreadable):
        for name in names:
            if name.endswith(EXTENSION):
                path = Path(where) / name
                model_id, problem = id_of(Path(folder), path)
                if problem:
                    misplaced.append(Misplaced(path, problem))
                else:
                    found.append(Found(model_id, path, Path(folder)))
    found.sort(key=lambda f: f.path)
    misplaced.sort(key=lambda m: m.path)
    return found, misplaced


@dataclass(frozen=True)
class Resolution:
    """Every folder's files: per model id its files in folder order (the first one answers for
    it, the others are shadowed), and the files that name no model."""

    candidates: dict[str, list[Found]]
    misplaced: list[Misplaced]

    @property
    def winners(self) -> list[Found]:
        """The file answering for each model id, sorted by id."""
        return [self.candidates[model_id][0] for model_id in sorted(self.candidates)]

    @property
    def shadowed(self) -> list[tuple[Found, Found]]:
        """``(shadowed file, the file that answers instead)`` pairs."""
        return [(other, files[0]) for files in self.candidates.values() for other in files[1:]]


def resolve(folders: Iterable[Path], unreadable: Callable[[OSError], None] | None = None) -> Resolution:
    """:func:`scan` of each folder, in order; ids keep the order of their first appearance."""
    candidates: dict[str, list[Found]] = {}
    misplaced: list[Misplaced] = []
    for folder in folders:
        found, bad = scan(Path(folder), unreadable)
        for entry in found:
            candidates.setdefault(entry.model_id, []).append(entry)
        misplaced += bad
    return Resolution(candidates, misplaced)
