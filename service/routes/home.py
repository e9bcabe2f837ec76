"""``/``: a small page for a person who opens the server's address in a browser.

The service is an API, but the first thing a new user does is open ``http://host:port/`` and
a JSON 404 there says nothing about where to go. The page names the service and version,
lists the models served, and links the viewer, the API documents and the health routes. A
client that asks for JSON (``Accept: application/json`` without ``text/html``) gets the same
links as JSON instead.
"""
from __future__ import annotations

from html import escape

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from .. import __version__, codec

router = APIRouter(include_in_schema=False)

LINKS = (
    ("/viewer", "the viewer: the models' postures in 3-D, clips played through the service"),
    ("/docs", "the API: every route, tried from the browser (OpenAPI, Swagger UI)"),
    ("/redoc", "the API as one reference page (ReDoc)"),
    ("/openapi.json", "the OpenAPI document"),
    ("/v1/models", "the models served (JSON)"),
    ("/readyz", "readiness: 200 once models are loaded"),
    ("/metrics", "Prometheus metrics"),
)


def _wants_json(request: Request) -> bool:
    accept = request.headers.get("accept", "")
    return "application/json" in accept and "text/html" not in accept


@router.get("/")
async def home(request: Request) -> Response:
    models = sorted(request.app.state.registry.entries)
    if _wants_json(request):
        return Response(codec.dumps({"service": "iik pose service", "version": __version__, "models": models,
                                     "links": {path: what for path, what in LINKS}}), media_type="application/json")
    items = "\n".join(f'<li><a href="{path}">{escape(path)}</a>: {escape(what)}</li>' for path, what in LINKS)
    served = ", ".join(escape(m) for m in models) or "none (see the server's log)"
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>iik pose service</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>body{{font-family:system-ui,sans-serif;max-width:44em;margin:2em auto;padding:0 1em;line-height:1.5}}</style>
</head><body>
<h1>iik pose service <small>{escape(__version__)}</small></h1>
<p>Natural postures for limb targets, over HTTP (<code>/v1</code>) and WebSocket (<code>/v1/stream</code>).</p>
<ul>
{items}
</ul>
<p>Models served: {served}.</p>
</body></html>
"""
    return HTMLResponse(page, headers={"Cache-Control": "no-cache"})
