"""``GET /v1/models`` and ``GET /v1/models/{skeleton}/{limb}``: what is loaded (pre-encoded).

``GET /v1/models/{skeleton}/{limb}/space`` says what limb space is for this model (its origin and frame, the rest
positions of the chain, and the units, up axis, facing and handedness of the capture data).
BVH files record no units and no axes, so those come from what the shipped capture data is known
to be, recognised by the training clips' sha256; for other data they are null and the rest
positions are the guide.

Plus a fallback for every other path under ``/v1/models/``: a model id without its skeleton
(``POST /v1/models/right_leg/solve``) would otherwise match the detail route's pattern and get
405; it is an unknown model (404 ``unknown_model``, listing the loaded ones). A loaded model's
route asked with the wrong method stays 405.
"""
from __future__ import annotations

import numpy as np
from fastapi import APIRouter
from fastapi.responses import Response
from starlette.requests import Request

from .. import codec
from ..deps import ModelDep, RegistryDep
from ..errors import ApiError
from ..schemas import ModelDetail, ModelList, error_responses, model_path_doc

router = APIRouter(prefix="/v1/models", tags=["models"])

# What may follow SKELETON/LIMB, and the methods each answers.
OPERATIONS = {"": "GET", "space": "GET", "solve": "POST", "solve/batch": "POST", "candidates": "POST", "refine": "POST"}
ALL_METHODS = ["GET", "POST", "PUT", "PATCH", "DELETE"]

# The capture data of the shipped models, as its documentation states it (see docs/engines.md).
_CMU = {
    "units": "CMU length units: 1 unit = 1/0.45 inch, about 5.64 cm (a hip-to-toe leg is about 16.3 units)",
    "metres_per_unit": 0.0254 / 0.45, "up": "+Y", "forward": "+Z", "right": "-X", "handedness": "right",
    "data": "CMU Graphics Lab Motion Capture Database, subject 131 (BVH conversion by B. Hahne)",
}
_DEEPMIMIC = {
    "units": "metres", "metres_per_unit": 1.0, "up": "+Y", "forward": "+X", "right": "+Z", "handedness": "right",
    "data": "DeepMimic humanoid motions (pybullet), at the scale the DeepMimic environment loads them",
}
KNOWN_CLIPS = {
    **dict.fromkeys([
        "525a261b085d44ea302205f7bbdf824c20ca8256b9e0797aeae43183326fce27",  # 131_01.bvh
        "fe7882961ae1ecaf62273424a7ac64905fd20b0596051c78f3d1488dfa66d708",  # 131_02.bvh
        "f8b19d31da5d596e523c9bab7ace69756afd02c38f61e5cac3141e5b579dbb4a",  # 131_03.bvh
    ], _CMU),
    **dict.fromkeys([
        "722eb65a4f00278faa64f85532724323e6881a54c61a579829d6b6da8dfa6dca", "0b0056adb84839b8c4768c6db939c8cfcf2303323b29a0c36d6b7568a8b7c0ce",
        "a02b1e56b34e27556f98d4991a94d8b906eafb6154f0588cf2b02b46e39f5465", "8e91acfded23e13e9a9a902dca8e5b91cf91d2f22ad4f51f5e6e9aa43accc76d",
        "82507d026670633ca261d4d978c6a462fcb855dc464c5534e2e9ad92000f32fb", "a9e62b3537338e81cc0202ddf21b826b2f9050f35a2eef7dab66ae4d0b5b2723",
        "a894f2bbad9f020cfd7cfb597652d5108075bd3f39e18981fd87fc8b8528f840", "d88bb3ed33cfef0f1c026e4a72ed803f17f0240d6f04c40e1b6d64dca492246b",
        "d83a857d7f1bed655f58617e8cff7145c3182242a1611017ccbd0437eb1fcdcf", "607bb08c793dbdf51d9d6b0fcbc4ea92e6689be2509d8122cef65da6c3e4e1ff",
        "f0d45a3bea95af3600979ea0caba513d15cb75eb9668b1e93f573d667494e497", "adb63619a4e052d1c0d3224f88e64d234280d46810f56e83b38047c4a1a5e3a7",
        "d5791ddf21a55f8f9c54c22d71d52b912732070f3a185ceda6b20b9c6b1a4dd9", "36411408cdce0bf3e07c95109eac5ac34419fa7c89d917f73cddcb783ff57996",
        "77a8312947ef84052a8b4fc8857df4892d215dd5805929d69d09eccbf92a7179",
    ], _DEEPMIMIC),
}
UNKNOWN_SOURCE = {
    "units": None, "metres_per_unit": None, "up": None, "forward": None, "right": None, "handedness": "right",
    "data": "not one of the shipped data sets: units and axes are those of your BVH files (BVH is right-handed; "
            "most files are Y up)",
}


@router.get("", response_model=ModelList, summary="List the loaded models")
async def list_models(registry: RegistryDep) -> Response:
    return Response(registry.listing_json, media_type="application/json")


@router.get("/{skeleton}/{limb}", response_model=ModelDetail, responses=error_responses(404),
            openapi_extra=model_path_doc(), summary="One model: summary, channels, DOF ranges, training")
async def model_detail(entry: ModelDep) -> Response:
    return Response(entry.detail_json, media_type="application/json")


@router.get("/{skeleton}/{limb}/space", responses=error_responses(404), openapi_extra=model_path_doc(),
            summary="What limb space is for one model: origin, frame, rest positions, units and axes of the data")
async def model_space(entry: ModelDep, request: Request) -> Response:
    cache = getattr(request.app.state, "model_spaces", None)
    if cache is None:
        cache = request.app.state.model_spaces = {}
    body = cache.get(entry.id)
    if body is None:  # once per model: it never changes
        body = cache[entry.id] = codec.dumps(space_of(entry.model))
    return Response(body, media_type="application/json")


def space_of(model) -> dict:
    """What limb space is for this model (see the module's docstring)."""
    limb = model.limb
    clips = [c["sha256"] for c in model.training_info().get("clips", [])]
    sources = [KNOWN_CLIPS.get(sha) for sha in clips]
    source = sources[0] if sources and all(s is sources[0] for s in sources) and sources[0] else UNKNOWN_SOURCE
    rest = limb.forward(np.zeros(limb.dof))
    return {
        "origin": f"the first joint, {limb.joint_names[0]}",
        "frame": f"the frame of {limb.joint_names[0]}'s parent joint, in the capture data's axes",
        "rest_positions": rest.tolist(),
        "limb_length": limb.limb_length,
        **source,
    }


@router.api_route("/{rest:path}", methods=ALL_METHODS, include_in_schema=False)
async def other_model_paths(rest: str, request: Request) -> Response:
    registry = request.app.state.registry
    parts = [p for p in rest.split("/") if p]
    model_id, operation = "/".join(parts[:2]), "/".join(parts[2:])
    if registry.get(model_id) is not None:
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
