"""``/viewer``: the browser viewer, its static assets, and the clips it can play.

The page and every asset it loads ship in the package (``service/viewer/static``), so the
viewer works with no network. Assets are served from a list made at import time: a request
names a listed file or gets 404, never a path on disk. The page itself speaks only the public
API; the clip routes below are the one thing it needs beyond it.
"""
from __future__ import annotations

import mimetypes
from pathlib import Path

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from .. import codec
from ..errors import ApiError, unknown_model
from ..viewer.clips import ClipError, ClipLibrary, clip_answer, clips_for

STATIC = Path(__file__).resolve().parents[1] / "viewer" / "static"
_TYPES = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
          ".html": "text/html; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}

router = APIRouter(tags=["viewer"])


def _asset_list(root: Path) -> dict[str, tuple[Path, str]]:
    assets = {}
    for path in sorted(root.rglob("*")):
        if path.is_file():
            media = _TYPES.get(path.suffix) or mimetypes.guess_type(path.name)[0] or "text/plain; charset=utf-8"
            assets[path.relative_to(root).as_posix()] = (path, media)
    return assets


ASSETS = _asset_list(STATIC)


@router.get("/viewer", include_in_schema=False)
async def page() -> Response:
    return FileResponse(STATIC / "index.html", media_type=_TYPES[".html"], headers={"Cache-Control": "no-cache"})


@router.get("/viewer/", include_in_schema=False)
async def page_slash() -> Response:
    # The page's links are relative to /viewer; from /viewer/ they would miss.
    return RedirectResponse("../viewer", status_code=308)


@router.get("/viewer/static/{name:path}", include_in_schema=False)
async def asset(name: str) -> Response:
    found = ASSETS.get(name)
    if found is None:
        raise ApiError(404, "not_found", f"the viewer has no asset {name[:200]!r}")
    path, media = found
    return FileResponse(path, media_type=media, headers={"Cache-Control": "no-cache"})


def _library(request: Request) -> ClipLibrary:
    # Read once per application from IIK_VIEWER_CLIPS (see service/viewer/clips.py).
    library = getattr(request.app.state, "viewer_clips", None)
    if library is None:
        library = request.app.state.viewer_clips = ClipLibrary.from_env()
    return library


@router.get("/viewer/clips", summary="The clips the viewer can play (set by IIK_VIEWER_CLIPS)")
async def list_clips(request: Request, model: str | None = Query(
        None, description="the model id SKELETON/LIMB: list only the clips that can drive it")) -> Response:
    library = _library(request)
    if model is None:
        body = {"clips": [{"name": n} for n in library.names]}
    else:
        entry = request.app.state.registry.get(model)
        if entry is None:
            raise unknown_model(model, request.app.state.registry.ids)
        # A stat per clip, and the first time each file's head is parsed: off the event loop.
        names = await run_in_threadpool(clips_for, library, entry.id, entry.limb)
        body = {"clips": [{"name": n} for n in names], "model": entry.id, "left_out": len(library.names) - len(names)}
    return Response(codec.dumps(body), media_type="application/json")


@router.get("/viewer/clips/{name:path}", summary="One clip on one model: targets and captured positions per frame",
            responses={404: {"description": "unknown clip or model"}, 422: {"description": "the clip cannot drive the model"}})
async def clip(request: Request, name: str,
               model: str = Query(..., description="the model id SKELETON/LIMB the clip drives")) -> Response:
    library = _library(request)
    if library.path(name) is None:
        known = ", ".join(library.names[:20]) or "none"
        raise ApiError(404, "unknown_clip", f"no clip {name[:100]!r} is listed (available: {known})")
    entry = request.app.state.registry.get(model)
    if entry is None:
        raise unknown_model(model, request.app.state.registry.ids)
    try:
        body = await run_in_threadpool(clip_answer, library, name, entry.id, entry.limb)
    except ClipError as err:
        raise ApiError(422, "clip_not_playable", str(err)) from None
    return Response(codec.dumps(body), media_type="application/json")
