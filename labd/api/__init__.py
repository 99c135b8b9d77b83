"""labd's REST API (FastAPI): runs, e-stop/reset, rig status, metrics, the live stream."""

from labd.api.app import create_app

__all__ = ["create_app"]
