"""The upload page at / and the parameters schema it builds its form from."""

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from worker.params import SkinParams

WEB_DIR = Path(__file__).resolve().parents[1] / "web"
router = APIRouter()


@router.get("/", include_in_schema=False)
def page() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html")


@router.get("/v1/params", tags=["params"], summary="JSON Schema of SkinParams, with defaults and descriptions")
def params_schema() -> dict:
    return SkinParams.model_json_schema()
