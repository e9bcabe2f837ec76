"""Request and answer shapes of the HTTP and WebSocket API (the contract's JSON), as pydantic models.

Requests are validated strictly: numbers must be JSON numbers (not strings, not booleans),
finite, and within ``MAX_MAGNITUDE``; unknown fields are refused, so a typo such as
``"max_iteration"`` is reported instead of silently ignored.

Answers are *documented* with these models (OpenAPI at ``/docs``) but are not validated through
them at run time: the core already builds the contract's dicts, and the routes encode those
directly (a batch of 1,000 solutions validated into models would cost more than solving it).

Checks that need the model (``dofs`` / ``previous`` against its DOF count) or the whole body
(``orientations`` / ``hints`` against the number of targets) are made in :mod:`.compute`.
"""
from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, create_model
from pydantic_core import PydanticCustomError

# Coordinates far beyond any limb only overflow distances into infinity; refusing them keeps
# every answer finite. 1e9 is beyond any capture unit (metres, centimetres, millimetres).
MAX_MAGNITUDE = 1e9
MAX_ITERATIONS = 10_000
MAX_CANDIDATES = 64
# The core's own tolerance on a quaternion's norm: refusing here names the field in the 422.
UNIT_NORM_TOLERANCE = 1e-3


def _unit_quaternion(value: list[float]) -> list[float]:
    # Checked here rather than with min/max_length so that the message says what a quaternion is.
    if len(value) != 4:
        raise PydanticCustomError("quaternion_length", "must hold exactly 4 numbers [w, x, y, z], got {count}",
                                  {"count": len(value)})
    norm = math.sqrt(sum(v * v for v in value))
    if abs(norm - 1.0) > UNIT_NORM_TOLERANCE:
        raise PydanticCustomError("unit_quaternion", "must be a unit quaternion (norm {norm})", {"norm": f"{norm:.4g}"})
    return value


def _whole_number(value):
    # JSON Schema's "integer" is any number with no fractional part: 50.0 is one, as the
    # OpenAPI promises; 50.5, true and "50" stay refused by the strict check after this.
    if type(value) is float and value.is_integer() and abs(value) <= 2 ** 53:
        return int(value)
    return value


Number = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE)]
Vector3 = Annotated[list[Number], Field(min_length=3, max_length=3, description="limb-space x, y, z")]
Distance = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=MAX_MAGNITUDE)]
Iterations = Annotated[int, Field(strict=True, ge=0, le=MAX_ITERATIONS), BeforeValidator(_whole_number)]
CandidateCount = Annotated[int, Field(strict=True, ge=1, le=MAX_CANDIDATES), BeforeValidator(_whole_number)]
Quaternion = Annotated[list[Number], AfterValidator(_unit_quaternion), Field(
    description="unit quaternion w, x, y, z (|norm - 1| <= 0.001)", json_schema_extra={"minItems": 4, "maxItems": 4})]
Weight = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=1)]
# Below a micro-unit the scale factor (model length / limb_length) overflows to infinity.
MIN_LIMB_LENGTH = 1e-6
LimbLength = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=MIN_LIMB_LENGTH, le=MAX_MAGNITUDE)]
Dofs = list[Number]

TARGET_EXAMPLE = [1.5, -14.0, 2.0]
# Taken from cmu/right_leg: its refined answer for TARGET_EXAMPLE (dofs and foot orientation);
# the hint puts the knee forward (+z) of where that answer has it.
ORIENTATION_EXAMPLE = [0.9681, 0.0357, -0.0811, 0.2343]
HINT_EXAMPLE = [0.6, -6.8, 6.0]
PREVIOUS_EXAMPLE = [26.3, -0.6, -20.4, -4.1, -12.3, 36.7, -0.7, 3.4, -14.0]
_STRICT = ConfigDict(strict=True, extra="forbid")

# Descriptions shared by every request that takes the field (OpenAPI at /docs).
_ORIENTATION = Field(None, description="wanted limb-space rotation of the end-effector frame (the last chain "
                                       "joint's global rotation), unit quaternion w, x, y, z",
                     examples=[ORIENTATION_EXAMPLE])
_ORIENTATION_WEIGHT = Field(1.0, description="how much the orientation counts against position, 0 to 1 "
                                             "(position wins when both cannot be met)", examples=[0.5])
_HINT = Field(None, description="limb-space point toward which the first inner joint (knee, elbow) should lie",
              examples=[HINT_EXAMPLE])
_HINT_WEIGHT = Field(1.0, description="how much the hint counts, 0 to 1", examples=[1.0])
_LIMB_LENGTH = Field(None, description="the caller's own limb length: targets, hints and distances are then in the "
                                       "caller's units and every length in the answer is scaled back to them",
                     examples=[0.92])
Limits = Literal["soft", "strict"]
_LIMITS = Field("soft", description='the joint regions learned from the data: "soft" (the default) meets a target '
                                    'the limb can reach, leaving a region by as little as it must where no posture '
                                    'inside meets it (limit_excess_deg says by how much); "strict" stays inside and '
                                    'answers reachable: false instead', examples=["strict"])
_PREVIOUS = Field(None, description="the dofs of the caller's last answer for this limb (one per DOF of the "
                                    "model): the answer is then tracked, moving smoothly from it",
                  examples=[PREVIOUS_EXAMPLE])


class SolveRequest(BaseModel):
    model_config = ConfigDict(**_STRICT, json_schema_extra={"examples": [
        {"target": TARGET_EXAMPLE},
        {"target": TARGET_EXAMPLE, "refine": True},
        {"target": [1.6, -14.0, 2.1], "previous": PREVIOUS_EXAMPLE},
        {"target": TARGET_EXAMPLE, "refine": True, "orientation": ORIENTATION_EXAMPLE, "hint": HINT_EXAMPLE},
        {"target": [0.083, -0.774, 0.111], "limb_length": 0.9},  # TARGET_EXAMPLE for a leg of 0.9 m
    ]})

    target: Vector3
    refine: bool = Field(False, description="pull the posture onto the target (limited CCD)")
    tolerance: Distance | None = Field(None, description="refinement stops within this distance (default 0.0001 × limb length)")
    max_iterations: Iterations | None = Field(None, description="refinement iteration cap (default 100)")
    previous: Dofs | None = _PREVIOUS
    orientation: Quaternion | None = _ORIENTATION
    orientation_weight: Weight = _ORIENTATION_WEIGHT
    hint: Vector3 | None = _HINT
    hint_weight: Weight = _HINT_WEIGHT
    limb_length: LimbLength | None = _LIMB_LENGTH
    limits: Limits = _LIMITS


# A Solution's fields, as a batch's "fields" may name them (warnings come whenever present).
SolutionField = Literal["dofs", "joints", "positions", "end_effector", "error", "reachable", "neuron", "refined",
                        "iterations", "end_effector_orientation_wxyz", "orientation_error_deg", "tracked",
                        "limit_excess_deg"]


class BatchRequest(BaseModel):
    model_config = ConfigDict(**_STRICT, json_schema_extra={"examples": [
        {"targets": [TARGET_EXAMPLE, [0.0, -15.0, 3.0]], "refine": False},
        {"targets": [TARGET_EXAMPLE, [1.6, -14.0, 2.1], [1.7, -13.9, 2.2]], "sequence": True},
        {"targets": [[1.6, -14.0, 2.1], [1.7, -13.9, 2.2]], "sequence": True, "previous": PREVIOUS_EXAMPLE},
        {"targets": [TARGET_EXAMPLE, [0.0, -15.0, 3.0]], "refine": True,
         "orientations": [ORIENTATION_EXAMPLE, None], "hints": [None, HINT_EXAMPLE]},
    ]})

    targets: list[Vector3] = Field(description="at most the batch limit (default 10,000) targets; more is 413",
                                   examples=[[TARGET_EXAMPLE, [0.0, -15.0, 3.0]]])
    refine: bool = False
    tolerance: Distance | None = None
    max_iterations: Iterations | None = None
    sequence: bool = Field(False, description="the targets are consecutive frames of one motion, answered as one "
                                              "track (the first frame untracked, or tracked from previous)",
                           examples=[True])
    previous: Dofs | None = Field(None, description="with sequence: the dofs the first frame moves on from",
                                  examples=[PREVIOUS_EXAMPLE])
    orientations: list[Quaternion | None] | None = Field(
        None, description="one per target (null where none is wanted)", examples=[[ORIENTATION_EXAMPLE, None]])
    orientation_weight: Weight = _ORIENTATION_WEIGHT
    hints: list[Vector3 | None] | None = Field(
        None, description="one per target (null where none is wanted)", examples=[[None, HINT_EXAMPLE]])
    hint_weight: Weight = _HINT_WEIGHT
    limb_length: LimbLength | None = _LIMB_LENGTH
    limits: Limits = _LIMITS
    fields: list[SolutionField] | None = Field(
        None, min_length=1, description="only these fields of each Solution in the answer (default: all); "
                                        "with Accept: application/x-npy, the columns of the array",
        examples=[["dofs"], ["dofs", "positions"]])


class CandidatesRequest(BaseModel):
    model_config = ConfigDict(**_STRICT, json_schema_extra={"examples": [
        {"target": TARGET_EXAMPLE, "max_candidates": 4},
        {"target": TARGET_EXAMPLE, "max_candidates": 4, "hint": HINT_EXAMPLE},
    ]})

    target: Vector3
    max_candidates: CandidateCount = 8
    max_distance: Distance | None = Field(None, description="end-effector radius (default 0.05 × limb length)")
    orientation: Quaternion | None = _ORIENTATION
    orientation_weight: Weight = _ORIENTATION_WEIGHT
    hint: Vector3 | None = _HINT
    hint_weight: Weight = _HINT_WEIGHT
    limb_length: LimbLength | None = _LIMB_LENGTH
    limits: Limits = _LIMITS


class RefineRequest(BaseModel):
    model_config = ConfigDict(**_STRICT, json_schema_extra={"examples": [
        {"target": TARGET_EXAMPLE, "dofs": [0.0] * 9, "max_iterations": 50},
        {"target": TARGET_EXAMPLE, "dofs": [0.0] * 9, "orientation": ORIENTATION_EXAMPLE, "orientation_weight": 0.5},
    ]})

    target: Vector3
    dofs: Dofs = Field(description="starting posture: one value per DOF of the model (degrees)")
    tolerance: Distance | None = None
    max_iterations: Iterations | None = None
    orientation: Quaternion | None = _ORIENTATION
    orientation_weight: Weight = _ORIENTATION_WEIGHT
    hint: Vector3 | None = _HINT
    hint_weight: Weight = _HINT_WEIGHT
    limb_length: LimbLength | None = _LIMB_LENGTH
    limits: Limits = _LIMITS


# --- answers (documentation) -------------------------------------------------------------------

class Joint(BaseModel):
    name: str
    channels: list[str] = Field(examples=[["Zrotation", "Yrotation", "Xrotation"]])
    rotation_deg: list[float]
    quaternion_wxyz: list[float]


class Solution(BaseModel):
    dofs: list[float] = Field(description="posture vector, degrees")
    joints: list[Joint]
    positions: list[list[float]] = Field(description="limb-space positions: chain joints, then the end effector")
    end_effector: list[float]
    error: float = Field(description="distance from the end effector to the target")
    reachable: bool
    neuron: int | None
    refined: bool
    iterations: int
    end_effector_orientation_wxyz: list[float] = Field(
        description="limb-space rotation of the end-effector frame (the last chain joint), w, x, y, z")
    orientation_error_deg: float | None = Field(description="angle to the asked orientation; null when none was asked")
    tracked: bool = Field(False, description="answered as a track (from previous, or a WebSocket track)")
    limit_excess_deg: float = Field(0.0, description="the largest angle by which a joint's rotation lies outside its "
                                                     "learned region (0 when inside; see limits)")
    warnings: list[str] | None = Field(None, description="present when the request looks wrong, e.g. a target far "
                                                         "outside the limb's reach (another space or unit?)")


class Solutions(BaseModel):
    solutions: list[Solution]


# A batch's Solution: every field present, or with the request's "fields" only those.
BatchSolution = create_model(
    "BatchSolution",
    __doc__="A Solution; with the batch request's `fields`, only those fields (and `warnings` when present).",
    **{name: (info.annotation, Field(None, description=info.description)) for name, info in Solution.model_fields.items()},
)


class BatchSolutions(BaseModel):
    solutions: list[BatchSolution]


class Candidates(BaseModel):
    candidates: list[Solution] = Field(description="distinct postures, best first")
    warnings: list[str] | None = Field(None, description="present when the target is far outside the limb's reach")


class ModelSummary(BaseModel):
    id: str = Field(examples=["cmu/right_leg"])
    skeleton: str
    limb: str
    joints: list[str]
    end_effector_joint: str
    dof: int
    neurons: int
    limb_length: float
    folder: str | None = Field(None, description="the models folder the model's file is in, as the server was given it")
    sha256: str | None = Field(None, description="SHA-256 of the model's file, as sha256sum prints it")
    loaded_at: str | None = Field(None, description="when the file was loaded (UTC, ISO 8601): at start-up, or by a reload")


class ModelDetail(ModelSummary):
    channels: list[list[str]]
    dof_ranges: list[list[float]]
    training: dict


class ModelList(BaseModel):
    models: list[ModelSummary]


class Health(BaseModel):
    status: str = Field(examples=["ok"])


class FieldProblem(BaseModel):
    field: str = Field(examples=["target[1]"])
    message: str = Field(examples=["must be a finite number (got NaN)"])


class ErrorDetail(BaseModel):
    code: str = Field(examples=["invalid_request"])
    message: str
    fields: list[FieldProblem] | None = None


class ErrorBody(BaseModel):
    error: ErrorDetail


_PART = {"type": "string", "pattern": "^[a-z0-9_-]{1,64}$"}


def model_path_doc() -> dict:
    """OpenAPI path parameters of ``/v1/models/{skeleton}/{limb}`` routes.

    The routes read them from the request themselves (one dependency less on the hot path),
    so FastAPI cannot infer them for the documentation.
    """
    return {"parameters": [
        {"name": "skeleton", "in": "path", "required": True, "schema": _PART, "example": "cmu"},
        {"name": "limb", "in": "path", "required": True, "schema": _PART, "example": "right_leg"},
    ]}


def request_body_doc(model: type[BaseModel]) -> dict:
    """OpenAPI path parameters and ``requestBody`` for compute routes (they read their body themselves)."""
    return {
        **model_path_doc(),
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": model.model_json_schema(mode="validation")}},
        },
    }


def error_responses(*statuses: int) -> dict:
    described = {
        404: "unknown model",
        413: "body or batch over the limit",
        415: "the body is not declared JSON (Content-Type: application/json)",
        422: "malformed body: invalid JSON, a non-finite number, a wrong vector length, an unknown field",
    }
    return {status: {"model": ErrorBody, "description": described[status]} for status in statuses}
