"""The upload page at /, and the references it (and every client) builds from: the parameters
schema and the format registry."""

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from worker import registry
from worker.params import SkinParams

WEB_DIR = Path(__file__).resolve().parents[1] / "web"
router = APIRouter()


@router.get("/", include_in_schema=False)
def page() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html")


@router.get("/v1/params", tags=["params"], summary="JSON Schema of SkinParams, with defaults and descriptions")
def params_schema() -> dict:
    return SkinParams.model_json_schema()


@router.get("/v1/formats", tags=["params"], summary="Every file format Heatskin reads and writes, with its roles")
def formats() -> dict:
    return registry.describe()
