"""``/docs`` (Swagger UI) and ``/redoc``, with their scripts and styles served by the service.

FastAPI's own pages load Swagger UI and ReDoc from a CDN and stay blank with no network. The
same pages here point at the copies the ``fastapi-offline`` package ships (kept current with
Swagger UI 5 and ReDoc 2); only its files are used, the application stays a plain FastAPI.
"""
from __future__ import annotations

from importlib.resources import files

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, Response

from ..errors import ApiError

ASSET_DIR = files("fastapi_offline") / "static"
ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "redoc.standalone.js": "text/javascript; charset=utf-8",
    "favicon.png": "image/png",
}
PREFIX = "/docs/assets"

# ReDoc's sidebar footer always loads Redocly's logo from their CDN (no option turns it off):
# offline that is a request to the network and a console error. The bundle is served with
# that one address replaced by an empty inline picture; nothing else in it changes.
_REDOC_LOGO = b'"https://cdn.redoc.ly/redoc/logo-mini.svg"'
_NO_LOGO = b'"data:image/svg+xml,%3Csvg xmlns=%27http://www.w3.org/2000/svg%27/%3E"'


def _redoc_bundle() -> bytes:
    return (ASSET_DIR / "redoc.standalone.js").read_bytes().replace(_REDOC_LOGO, _NO_LOGO)


_REDOC_BUNDLE = _redoc_bundle()
OAUTH2_REDIRECT = "/docs/oauth2-redirect"

router = APIRouter(include_in_schema=False)


def _root(request: Request) -> str:
    return request.scope.get("root_path", "").rstrip("/")


@router.get("/docs")
async def swagger_ui(request: Request) -> Response:
    root, app = _root(request), request.app
    return get_swagger_ui_html(
        openapi_url=root + app.openapi_url, title=f"{app.title} - Swagger UI",
        swagger_js_url=f"{root}{PREFIX}/swagger-ui-bundle.js", swagger_css_url=f"{root}{PREFIX}/swagger-ui.css",
        swagger_favicon_url=f"{root}{PREFIX}/favicon.png", oauth2_redirect_url=root + OAUTH2_REDIRECT,
        # No online validator badge: it would be fetched from the validator's site.
        swagger_ui_parameters={"validatorUrl": None},
    )


@router.get(OAUTH2_REDIRECT)
async def swagger_ui_redirect() -> Response:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/redoc")
async def redoc(request: Request) -> Response:
    root, app = _root(request), request.app
    return get_redoc_html(
        openapi_url=root + app.openapi_url, title=f"{app.title} - ReDoc",
        redoc_js_url=f"{root}{PREFIX}/redoc.standalone.js", redoc_favicon_url=f"{root}{PREFIX}/favicon.png",
        with_google_fonts=False,
    )


@router.get(PREFIX + "/{name}")
async def asset(name: str) -> Response:
    media = ASSETS.get(name)
    if media is None:
        raise ApiError(404, "not_found", f"the API docs have no asset {name[:200]!r}")
    headers = {"Cache-Control": "public, max-age=86400"}
    if name == "redoc.standalone.js":
        return Response(_REDOC_BUNDLE, media_type=media, headers=headers)
    return FileResponse(str(ASSET_DIR / name), media_type=media, headers=headers)
