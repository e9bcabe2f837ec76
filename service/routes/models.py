"""``GET /v1/models`` and ``GET /v1/models/{skeleton}/{limb}``: what is loaded (pre-encoded)."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from ..deps import ModelDep, RegistryDep
from ..schemas import ModelDetail, ModelList, error_responses, model_path_doc

router = APIRouter(prefix="/v1/models", tags=["models"])


@router.get("", response_model=ModelList, summary="List the loaded models")
async def list_models(registry: RegistryDep) -> Response:
    return Response(registry.listing_json, media_type="application/json")


@router.get("/{skeleton}/{limb}", response_model=ModelDetail, responses=error_responses(404),
            openapi_extra=model_path_doc(), summary="One model: summary, channels, DOF ranges, training")
async def model_detail(entry: ModelDep) -> Response:
    return Response(entry.detail_json, media_type="application/json")
