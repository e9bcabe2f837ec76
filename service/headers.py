"""Security headers on every HTTP answer, added by service/edge.py as the answer starts.

Every answer carries ``X-Content-Type-Options: nosniff`` (a browser never reads an answer as
another type than it says), ``X-Frame-Options: DENY`` and ``Referrer-Policy: no-referrer``,
and a ``Content-Security-Policy``:

- the API's answers are data, never a page: ``default-src 'none'; frame-ancestors 'none'``;
- the viewer is self-contained: scripts, styles, images and connections (its WebSocket
  included) from this server only; its one inline script, the import map, is allowed by its
  SHA-256, read from the shipped page at start;
- the API documentation pages (``/docs``, ``/redoc``) are generated with an inline script that
  starts them, and Swagger UI and ReDoc set inline styles and draw data: images (ReDoc also
  runs a worker from a blob), so those are allowed there, and nothing from another server.

None of them may be framed (``frame-ancestors 'none'``): a page of another site cannot lay the
viewer under its own clicks.
"""
from __future__ import annotations

import base64
import hashlib
import re
from pathlib import Path

_VIEWER_PAGE = Path(__file__).resolve().parent / "viewer" / "static" / "index.html"
_INLINE_SCRIPT = re.compile(r"<script(?![^>]*\bsrc=)[^>]*>(.*?)</script>", re.S)


def _inline_script_hashes(page: Path) -> str:
    """The CSP sources ``'sha256-…'`` of the page's inline scripts."""
    text = page.read_text(encoding="utf-8")
    return " ".join("'sha256-%s'" % base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
                    for body in _INLINE_SCRIPT.findall(text))


_COMMON = [(b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
           (b"referrer-policy", b"no-referrer")]
API = [*_COMMON, (b"content-security-policy", b"default-src 'none'; frame-ancestors 'none'")]
VIEWER = [*_COMMON, (b"content-security-policy", (
    "default-src 'self'; script-src 'self' %s; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
    "object-src 'none'; base-uri 'self'; form-action 'none'; frame-ancestors 'none'"
    % _inline_script_hashes(_VIEWER_PAGE)).encode())]
DOCS = [*_COMMON, (b"content-security-policy", (
    b"default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    b"img-src 'self' data:; worker-src 'self' blob:; connect-src 'self'; object-src 'none'; "
    b"base-uri 'self'; form-action 'self'; frame-ancestors 'none'"))]


def for_path(path: str) -> list[tuple[bytes, bytes]]:
    """The headers an answer to ``path`` carries."""
    if path.startswith("/v1/"):
        return API
    if path.startswith("/viewer"):
        return VIEWER
    if path.startswith(("/docs", "/redoc")):
        return DOCS
    return API
