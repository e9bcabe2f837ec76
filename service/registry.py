"""The models the service answers for, loaded once at start-up.

Every ``*.iikm`` file under the models directory is tried. One that cannot be used (corrupt,
truncated, an unsupported version, a name that is not a valid ``SKELETON/LIMB`` id) is logged
with its path and the reason and skipped; the others serve.

The numerical kernels are compiled on their first call (or read from numba's cache, which
``iik compile`` fills ahead). The warm-up is in two parts (see service/warmup.py):

* at load, before the service accepts traffic: the plain solve and the plain batch (the map
  lookup), which also checks that each model answers a test target;
* then, on a background thread while the service already answers (:meth:`ModelRegistry.warm_up_in_background`),
  every other entry point of iik_core/entry_points.py. A request waits only for the entry
  points it needs, within its deadline, else is refused with 503 ``warming``; ``/readyz``
  lists those still compiling.

:meth:`ModelRegistry.warm_up` does the second part at once (the image build fills its cache so).
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from iik_core.cli import MODEL_PART
from iik_core.model import IKModel
from iik_core.model_file import EXTENSION, ModelFileError, load_model
from iik_core.serialize import batch_to_dicts, model_detail, model_summary
from iik_core.solver import BatchSolution, Solver

from . import codec, metrics, warmup

log = logging.getLogger("iik.service")

# A target farther than this many limb lengths from the first joint gets a warning: it is most
# likely in world space or in other units, not a pose the limb could take.
FAR_FACTOR = 1.5


@dataclass(frozen=True)
class ModelEntry:
    id: str
    path: Path
    model: IKModel
    solver: Solver
    summary: dict
    detail_json: bytes  # the detail answer never changes: encoded once
    neuron_json: list[tuple] = field(repr=False, default_factory=list)
    far_squared: float = math.inf  # (FAR_FACTOR × limb length)², compared with a target's squared norm

    @property
    def limb(self):
        return self.model.limb

    @property
    def dof(self) -> int:
        return self.model.limb.dof

    def neuron_answer(self, neuron: int, error: float, reachable: bool) -> dict:
        """An unrefined Solution from the neuron's ready-encoded posture fields (same JSON as
        ``solution_to_dict``): answering costs no per-request list building or float formatting."""
        dofs, joints, positions, end_effector, orientation = self.neuron_json[neuron]
        return {"dofs": dofs, "joints": joints, "positions": positions, "end_effector": end_effector,
                "end_effector_orientation_wxyz": orientation, "error": error, "reachable": reachable,
                "neuron": neuron, "refined": False, "iterations": 0, "orientation_error_deg": None,
                "tracked": False}


@dataclass(frozen=True)
class Skipped:
    path: Path
    reason: str


@dataclass
class ModelRegistry:
    models_dir: Path
    entries: dict[str, ModelEntry] = field(default_factory=dict)
    skipped: list[Skipped] = field(default_factory=list)
    listing_json: bytes = b'{"models":[]}'
    warming: warmup.Warming = field(default_factory=warmup.Warming)

    @classmethod
    def load(cls, models_dir: str | Path, max_bytes: int | None = None, announce: bool = True) -> "ModelRegistry":
        """Load every model under ``models_dir`` (files of at most ``max_bytes``), warmed up for
        plain solves; ``announce`` logs one line per model. The other entry points are warmed
        by :meth:`warm_up` or :meth:`warm_up_in_background`."""
        registry = cls(Path(models_dir))
        started = time.perf_counter()
        for path in _model_files(Path(models_dir)):
            registry._add(path, max_bytes)
        registry.listing_json = codec.dumps({"models": [e.summary for e in registry.entries.values()]})
        if registry.entries:
            registry.warming = warmup.Warming(warmup.BACKGROUND)
        registry._report(time.perf_counter() - started, announce)
        return registry

    def warm_up(self) -> None:
        """Compile every remaining entry point of every model now (once; later calls return at once)."""
        warmup.run(self)

    def warm_up_in_background(self) -> threading.Thread | None:
        """:meth:`warm_up` on a daemon thread (at a lower priority, like the heavy work), so the
        service answers meanwhile; None when there is nothing to warm."""
        return warmup.start_in_background(self)

    def get(self, model_id: str) -> ModelEntry | None:
        return self.entries.get(model_id)

    @property
    def ids(self) -> list[str]:
        return list(self.entries)

    def _add(self, path: Path, max_bytes: int | None) -> None:
        model_id, problem = _id_of(self.models_dir, path)
        if problem:
            self._skip(path, problem)
            return
        try:
            model = load_model(path, max_bytes)
        except ModelFileError as err:
            # The message already starts with the path.
            self._skip(path, str(err).removeprefix(f"{path}: "))
            return
        if model.model_id != model_id:
            self._skip(path, f"the file holds model {model.model_id}, not {model_id} as its path says")
            return
        solver = Solver(model)
        try:
            warmup.compile_plain(solver)
        except (ValueError, ArithmeticError) as err:
            self._skip(path, f"the model does not answer a test target ({err})")
            return
        self.entries[model_id] = ModelEntry(
            model_id, path, model, solver, model_summary(model), codec.dumps(model_detail(model)),
            _encoded_neurons(model), (FAR_FACTOR * model.limb.limb_length) ** 2,
        )

    def _skip(self, path: Path, reason: str) -> None:
        self.skipped.append(Skipped(path, reason))
        metrics.MODEL_LOAD_FAILURES.inc()
        log.warning("skipped model file %s: %s", path, reason)

    def _report(self, seconds: float, announce: bool) -> None:
        if announce:
            for entry in self.entries.values():
                s = entry.summary
                log.info("loaded model %s: %d DOF, %d neurons, limb length %.4g (%s)",
                         entry.id, s["dof"], s["neurons"], s["limb_length"], entry.path)
        warming = self.warming.pending
        log.info("%d model(s) ready from %s in %.1f s, %d file(s) skipped%s", len(self.entries), self.models_dir,
                 seconds, len(self.skipped), f"; plain solves warm, warming {', '.join(warming)}" if warming else "")
        if not self.entries:
            log.warning("no model could be loaded from %s: the service will list none (serve another directory "
                        "with --models-dir DIR or IIK_MODELS_DIR)", self.models_dir)


def _model_files(models_dir: Path) -> list[Path]:
    """Every ``*.iikm`` under ``models_dir``, sorted; a folder that cannot be listed is
    logged (its models would otherwise be missing without a word)."""

    def unreadable(err: OSError) -> None:
        where = err.filename or models_dir
        # Counted once: how many model files the folder holds cannot be known without reading it.
        metrics.MODEL_LOAD_FAILURES.inc()
        log.warning("cannot read the folder %s: %s; the models in it are not served", where, err.strerror or err)

    found = []
    for folder, _, names in os.walk(models_dir, onerror=unreadable):
        found += [Path(folder) / name for name in names if name.endswith(EXTENSION)]
    return sorted(found)


def _id_of(models_dir: Path, path: Path) -> tuple[str, str | None]:
    """The model id a file's place promises (``DIR/SKELETON/LIMB.iikm``), or why it has none."""
    relative = path.relative_to(models_dir)
    if len(relative.parts) != 2:
        return "", f"not at SKELETON/LIMB{EXTENSION} under the models directory"
    skeleton, limb = relative.parts[0], relative.name[: -len(EXTENSION)]
    if not (MODEL_PART.match(skeleton) and MODEL_PART.match(limb)):
        return "", f"{skeleton}/{limb} is not a valid model id (each part must match [a-z0-9_-]{{1,64}})"
    return f"{skeleton}/{limb}", None


def _encoded_neurons(model: IKModel) -> list[tuple]:
    """Per neuron, its Solution's posture fields as pre-encoded JSON fragments."""
    table, dofs = model.fk_table, model.neuron_dofs
    n = len(dofs)
    every = BatchSolution(
        dofs=dofs, positions=table.positions, quaternions=table.quaternions, errors=np.zeros(n),
        reachable=np.zeros(n, dtype=bool), neurons=np.arange(n), refined=False,
        iterations=np.zeros(n, dtype=np.int64), orientations=table.orientations,
        orientation_errors=np.full(n, np.nan), tracked=False,
    )
    keys = ("dofs", "joints", "positions", "end_effector", "end_effector_orientation_wxyz")
    return [tuple(codec.fragment(row[key]) for key in keys) for row in batch_to_dicts(model.limb, every)]
