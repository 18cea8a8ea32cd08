"""GET /viewer: the plan viewer, a static page (plain JavaScript + canvas, no build step) and its files.

The page talks to the public API only (``/maps``, ``/maps/{map_id}``, ``/plan``, ``/openapi.json``); what
this module serves besides it is static: the page's scripts and style (``service/static/``), the colour
table it shares with ``planner render-plan`` (``core/plan_colors.json``) and the bundled example request
(``examples/plan_request.json``).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, Response

from core.render_plan import COLORS_PATH
from service.api.errors import error_response

router = APIRouter(tags=["viewer"])

STATIC = Path(__file__).resolve().parents[2] / "static"
# The example lives in the repository, not in the package: found next to the sources (a checkout, an
# editable install) or under the working directory (an image that copies examples/ there).
EXAMPLE_CANDIDATES = (Path(__file__).resolve().parents[3] / "examples" / "plan_request.json",
                      Path("examples") / "plan_request.json")
ASSETS = {
    "viewer.js": (STATIC / "viewer.js", "text/javascript"),
    "draw.js": (STATIC / "draw.js", "text/javascript"),
    "scene.js": (STATIC / "scene.js", "text/javascript"),
    "panels.js": (STATIC / "panels.js", "text/javascript"),
    "viewer.css": (STATIC / "viewer.css", "text/css"),
    "colors.json": (COLORS_PATH, "application/json"),
}
NO_CACHE = {"Cache-Control": "no-cache"}      # a new release shows at once; files are small


@router.get("/viewer", include_in_schema=False)
def viewer_page() -> Response:
    return FileResponse(STATIC / "viewer.html", media_type="text/html", headers=NO_CACHE)


@router.get("/viewer/example.json", include_in_schema=False)
def viewer_example() -> Response:
    for path in EXAMPLE_CANDIDATES:
        if path.is_file():
            return FileResponse(path, media_type="application/json", headers=NO_CACHE)
    return error_response(404, "not_found", "this install has no bundled example (examples/plan_request.json)")


@router.get("/viewer/{asset}", include_in_schema=False)
def viewer_asset(asset: str) -> Response:
    if asset not in ASSETS:
        return error_response(404, "not_found", f"no viewer file {asset!r}")
    path, media_type = ASSETS[asset]
    return FileResponse(path, media_type=media_type, headers=NO_CACHE)
