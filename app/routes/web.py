"""``GET /``: the web demo page (plain HTML and ES modules, no build step). Its files, the vendored three.js and
js-yaml (``static/vendor/``) and the example frames (``static/examples/``) are under ``/static`` (app/main.py
mounts ``STATIC_DIR``): the page needs nothing from another host."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"

router = APIRouter(tags=["web"])


@router.get("/", operation_id="web_demo", summary="The web demo page", response_class=FileResponse)
async def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html; charset=utf-8",
                        headers={"Cache-Control": "no-cache"})
