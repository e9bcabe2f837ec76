"""Why a target is probably in another space or unit: the one wording of the warnings that the
HTTP answers, the stream and ``iik solve`` give.

A target the limb cannot reach is answered with the closest posture, never an error, so a target
in world space or in the wrong unit would otherwise be only a silent ``reachable: false``.
Suspect are a target far outside the limb's reach (over ``FAR_FACTOR`` limb lengths), and one
nearer the first joint than any posture inside the joint limits puts the end effector
(``Workspace.nearest_reach``): a target in metres sent to a model in centimetres.

A unit factor is named only when it fits, which takes two things:

- scaled by it, the target lies in the model's reach grid (``Workspace.contains_one``);
- the target is out of place by at least the square root of the factor: farther than
  ``limb length / sqrt(factor)`` for a factor below 1, nearer than ``nearest reach / sqrt(factor)``
  for one above. On a logarithmic scale the target is then nearer the scaled-in reach than the
  real one, so the factor explains it better than "just out of reach" does: a target 1.54 limb
  lengths away is not offered 1/2.54, which the square root puts at 1.59 limb lengths.

The factors tried are metres against centimetres (100, 1/100), inches against centimetres (2.54,
1/2.54) and, when the model records its unit (``metres_per_unit``), metres and centimetres into
that unit (17.7 and 0.177 for the CMU unit of 5.64 cm), each worded with what it converts.

:mod:`service.compute` calls :func:`target_warning` for every answer out of reach or far; ``iik
solve`` reaches :func:`cli_warnings` through the ``iik.warnings`` entry point, so that the
command line and the service say the same thing in the same words.
"""
from __future__ import annotations

import math

FAR_FACTOR = 1.5  # limb lengths: farther than this, a target is most likely in another space or unit
_TOLERANCE = 0.02  # two factors within 2 % are one
_COMMON_FACTORS = (
    (100.0, "100 (as from metres to centimetres)"),
    (0.01, "1/100 (as from centimetres to metres)"),
    (2.54, "2.54 (as from inches to centimetres)"),
    (1 / 2.54, "1/2.54 (as from centimetres to inches)"),
)


def far_squared(limb_length: float) -> float:
    """The squared distance beyond which a target is far (compared with a target's squared norm)."""
    return (FAR_FACTOR * limb_length) ** 2


def unit_factors(metres_per_unit: float | None) -> list[tuple[float, str]]:
    """Every factor worth trying for a model, with its words: the common ones, then metres and
    centimetres into the model's own unit when it has one the common ones do not cover."""
    factors = list(_COMMON_FACTORS)
    if metres_per_unit and math.isfinite(metres_per_unit) and metres_per_unit > 0:
        own = f"this model's unit of {_length_words(metres_per_unit)}"
        for factor, source in ((1 / metres_per_unit, "metres"), (0.01 / metres_per_unit, "centimetres")):
            if abs(factor - 1) > _TOLERANCE and all(abs(factor / f - 1) > _TOLERANCE for f, _ in factors):
                factors.append((factor, f"{factor:.4g} (as from {source} to {own})"))
    return factors


def _length_words(metres: float) -> str:
    if metres >= 1:
        return f"{metres:.4g} m"
    if metres >= 0.01:
        return f"{metres * 100:.4g} cm"
    return f"{metres * 1000:.4g} mm"


def fitting_factor(workspace, limb_length: float, metres_per_unit: float | None, target) -> tuple[float, str] | None:
    """The first unit factor that fits ``target`` (model units, limb space; see the module's
    notes), or None."""
    x, y, z = (float(v) for v in target)
    distance = math.sqrt(x * x + y * y + z * z)
    nearest = workspace.nearest_reach
    if workspace.contains_one(_array(x, y, z)):
        return None
    for factor, words in unit_factors(metres_per_unit):
        out_of_place = (distance * math.sqrt(factor) >= limb_length if factor < 1
                        else distance * math.sqrt(factor) <= nearest)
        if out_of_place and workspace.contains_one(_array(x * factor, y * factor, z * factor)):
            return factor, words
    return None


def _array(x: float, y: float, z: float):
    import numpy as np

    return np.array([x, y, z], dtype=np.float64)


def target_warning(model, model_target, caller_target, reachable: bool, caller_length: float | None = None,
                   to_caller: float | None = None) -> str | None:
    """Why a target is probably in another space or unit, or None when nothing suggests it.

    ``model`` is the served model (its limb, workspace and data source); ``model_target`` the
    target in the model's units, ``caller_target`` as the caller gave it. With ``caller_length``
    (the request's ``limb_length``) lengths are worded in the caller's units, ``to_caller``
    being the model-to-caller scale."""
    x, y, z = (float(v) for v in model_target)
    squared = x * x + y * y + z * z
    model_length = model.limb.limb_length
    far = squared > far_squared(model_length)
    if reachable and not far:
        return None
    workspace = model.workspace
    nearest = workspace.nearest_reach
    near = squared < nearest * nearest
    fit = fitting_factor(workspace, model_length, getattr(model.source, "metres_per_unit", None), model_target)
    if not (far or near or fit):
        return None
    distance = math.sqrt(sum(float(v) ** 2 for v in caller_target))
    length = model_length if caller_length is None else caller_length
    units = "the model's units" if caller_length is None else "the same units as limb_length"
    where = f"the target is {distance:.4g} from the limb's first joint, "
    if far:
        message = where + f"{distance / length:.1f} times the "
        message += ("model's limb length of " if caller_length is None else "limb_length you gave, ") + f"{length:.4g}: "
        message += f"far outside the limb's reach. Is it in limb space (the first joint at the origin) and in {units}?"
    elif near:
        nearest_caller = nearest if to_caller is None else nearest * to_caller
        message = where + (f"nearer than any posture inside the joint limits brings the end effector "
                           f"({nearest_caller:.4g}; the limb is {length:.4g} long)")
        # Only a factor that fits makes the unit a likely cause: a target just inside the body is
        # an ordinary one the limb cannot reach, not a question of units.
        message += f". Is it in {units}?" if fit else ": the answer is the closest posture."
    else:
        message = where + f"out of the limb's reach (it is {length:.4g} long)."
    if fit:
        message += f" Scaled by {fit[1]} it would be within reach."
    if caller_length is not None:
        message += f" (The model's own limb length is {model_length:.4g} in its units.)"
    return message


def cli_warnings(model, target, solution: dict) -> list[str]:
    """What ``iik solve`` prints on standard error for one answer: the service's warnings for
    the same target and answer (the command line takes no ``limb_length``)."""
    warning = target_warning(model, target, target, bool(solution.get("reachable", True)))
    return [] if warning is None else [warning]
