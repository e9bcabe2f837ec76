"""Request and answer shapes of the HTTP and WebSocket API (the contract's JSON), as pydantic models.

Requests are validated strictly: numbers must be JSON numbers (not strings, not booleans),
finite, and within ``MAX_MAGNITUDE``; unknown fields are refused, so a typo such as
``"max_iteration"`` is reported instead of silently ignored.

Answers are *documented* with these models (OpenAPI at ``/docs``) but are not validated through
them at run time: the core already builds the contract's dicts, and the routes encode those
directly (a batch of 1,000 solutions validated into models would cost more than solving it).
"""
from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

# Coordinates far beyond any limb only overflow distances into infinity; refusing them keeps
# every answer finite. 1e9 is beyond any capture unit (metres, centimetres, millimetres).
MAX_MAGNITUDE = 1e9
MAX_ITERATIONS = 10_000
MAX_CANDIDATES = 64

Number = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_MAGNITUDE, le=MAX_MAGNITUDE)]
Vector3 = Annotated[list[Number], Field(min_length=3, max_length=3, description="limb-space x, y, z")]
Distance = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=MAX_MAGNITUDE)]
Iterations = Annotated[int, Field(strict=True, ge=0, le=MAX_ITERATIONS)]

TARGET_EXAMPLE = [1.5, -14.0, 2.0]
_STRICT = ConfigDict(strict=True, extra="forbid")


class SolveRequest(BaseModel):
    model_config = ConfigDict(
        **_STRICT, json_schema_extra={"examples": [{"target": TARGET_EXAMPLE}, {"target": TARGET_EXAMPLE, "refine": True}]}
    )

    target: Vector3
    refine: bool = Field(False, description="pull the posture onto the target (limited CCD)")
    tolerance: Distance | None = Field(None, description="refinement stops within this distance (default 0.0001 × limb length)")
    max_iterations: Iterations | None = Field(None, description="refinement iteration cap (default 100)")


class BatchRequest(BaseModel):
    model_config = ConfigDict(
        **_STRICT, json_schema_extra={"examples": [{"targets": [TARGET_EXAMPLE, [0.0, -15.0, 3.0]], "refine": False}]}
    )

    targets: list[Vector3] = Field(description="at most the batch limit (default 10,000) targets")
    refine: bool = False
    tolerance: Distance | None = None
    max_iterations: Iterations | None = None


class CandidatesRequest(BaseModel):
    model_config = ConfigDict(**_STRICT, json_schema_extra={"examples": [{"target": TARGET_EXAMPLE, "max_candidates": 4}]})

    target: Vector3
    max_candidates: Annotated[int, Field(strict=True, ge=1, le=MAX_CANDIDATES)] = 8
    max_distance: Distance | None = Field(None, description="end-effector radius (default 0.05 × limb length)")


class RefineRequest(BaseModel):
    model_config = ConfigDict(
        **_STRICT, json_schema_extra={"examples": [{"target": TARGET_EXAMPLE, "dofs": [0.0] * 9, "max_iterations": 50}]}
    )

    target: Vector3
    dofs: list[Number] = Field(description="starting posture: one value per DOF of the model (degrees)")
    tolerance: Distance | None = None
    max_iterations: Iterations | None = None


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


class Solutions(BaseModel):
    solutions: list[Solution]


class Candidates(BaseModel):
    candidates: list[Solution] = Field(description="distinct postures, best first")


class ModelSummary(BaseModel):
    id: str = Field(examples=["cmu/right_leg"])
    skeleton: str
    limb: str
    joints: list[str]
    end_effector_joint: str
    dof: int
    neurons: int
    limb_length: float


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
        422: "malformed body: invalid JSON, a non-finite number, a wrong vector length, an unknown field",
    }
    return {status: {"model": ErrorBody, "description": described[status]} for status in statuses}
