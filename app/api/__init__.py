"""The JSON API for machines, base /api/v1 (DESIGN §6)."""

from apiflask import APIBlueprint

bp = APIBlueprint("api", __name__, url_prefix="/api/v1", tag="api")

from app.api import cameras, health, sites, tokens  # noqa: E402,F401  (routes register on bp)
