"""``GET /v1/models`` and ``GET /v1/models/{skeleton}/{limb}``: what is loaded (pre-encoded).

``GET /v1/models/{skeleton}/{limb}/space`` says what limb space is for this model: the model
detail's ``space`` member on its own (origin and frame, the chain's rest positions, and the
units, up axis, facing and handedness of the capture data as given at training; null where
not given). See :func:`iik_core.serialize.limb_space`.

Plus a fallback for every other path under ``/v1/models/``: a model id without its skeleton
(``POST /v1/models/right_leg/solve``) would otherwise match the detail route's pattern and get
405; it is an unknown model (404 ``unknown_model``, listing the loaded ones). A loaded model's
route asked with the wrong method stays 405. A loaded model's route with a trailing slash
(``.../solve/``) is 404 ``not_found`` naming the path without it: its 405 would have said
"POST is not allowed … use POST".
"""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from starlette.requests import Request

from iik_core.serialize import limb_space

from .. import codec
from ..deps import ModelDep, RegistryDep
from ..errors import ApiError
from ..schemas import ModelDetail, ModelList, error_responses, model_path_doc

router = APIRouter(prefix="/v1/models", tags=["models"])

# What may follow SKELETON/LIMB, and the methods each answers.
OPERATIONS = {"": "GET", "space": "GET", "solve": "POST", "solve/batch": "POST", "candidates": "POST", "refine": "POST"}
ALL_METHODS = ["GET", "POST", "PUT", "PATCH", "DELETE"]

@router.get("", response_model=ModelList, summary="List the loaded models")
async def list_models(registry: RegistryDep) -> Response:
    return Response(registry.listing_json, media_type="application/json")


@router.get("/{skeleton}/{limb}", response_model=ModelDetail, responses=error_responses(404),
            openapi_extra=model_path_doc(), summary="One model: summary, channels, DOF ranges, training")
async def model_detail(entry: ModelDep) -> Response:
    return Response(entry.detail_json, media_type="application/json")


@router.get("/{skeleton}/{limb}/space", responses=error_responses(404), openapi_extra=model_path_doc(),
            summary="What limb space is for one model: origin, frame, rest positions, units and axes of the data")
async def model_space(entry: ModelDep) -> Response:
    return Response(entry.space_json or codec.dumps(limb_space(entry.model)), media_type="application/json")


@router.api_route("/{rest:path}", methods=ALL_METHODS, include_in_schema=False)
async def other_model_paths(rest: str, request: Request) -> Response:
    registry = request.app.state.registry
    parts = [p for p in rest.split("/") if p]
    model_id, operation = "/".join(parts[:2]), "/".join(parts[2:])
    if registry.get(model_id) is not None:
        if rest.endswith("/") and operation in OPERATIONS:
            right = request.url.path.rstrip("/")
            raise ApiError(404, "not_found", f"no route {request.method} {request.url.path[:200]}: the path has a "
                           f"trailing slash; use {OPERATIONS[operation]} {right[:200]}")
        if operation in OPERATIONS:
            raise ApiError(405, "method_not_allowed", f"{request.method} is not allowed on {request.url.path[:200]}; "
                           f"use {OPERATIONS[operation]}", headers={"Allow": OPERATIONS[operation]})
        raise ApiError(404, "not_found", f"no route {request.method} {request.url.path[:200]}")
    # The model part is what precedes a known operation (``right_leg`` in ``right_leg/solve``).
    for suffix in sorted(OPERATIONS, key=len, reverse=True):
        if suffix and (rest == suffix or rest.endswith("/" + suffix)):
            model_id = rest[: -len(suffix)].strip("/")
            break
    else:
        model_id = rest.strip("/")
    known = ", ".join(registry.ids) or "none"
    shown = repr(model_id[:64]) + ("…" if len(model_id) > 64 else "")
    raise ApiError(404, "unknown_model", f"no model {shown} is loaded: a model id is SKELETON/LIMB, e.g. "
                   f"cmu/right_leg (available: {known})")
