"""The pose service: FastAPI REST and WebSocket over ``iik_core``, its ``iik serve`` command and a client.

``service.app.create_app(settings)`` builds the application; ``service.client`` talks to it.
"""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("iik")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"
