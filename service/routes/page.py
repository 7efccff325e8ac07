"""The upload page at /, and the references it (and every client) builds from: the parameters
schema and the format registry."""

from pathlib import Path

from fastapi import APIRouter
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse

from worker import registry
from worker.params import SkinParams

WEB_DIR = Path(__file__).resolve().parents[1] / "web"
router = APIRouter()


@router.get("/", include_in_schema=False)
def page() -> FileResponse:
    return FileResponse(WEB_DIR / "index.html")


@router.get("/docs", include_in_schema=False)
def docs() -> HTMLResponse:
    """Swagger UI from the service's own copy (settings.docs_vendor_dir), so /docs works offline."""
    return get_swagger_ui_html(
        openapi_url="/openapi.json",
        title="Heatskin API",
        swagger_js_url="/vendor/swagger-ui/swagger-ui-bundle.js",
        swagger_css_url="/vendor/swagger-ui/swagger-ui.css",
        swagger_favicon_url="/vendor/swagger-ui/favicon-32x32.png",
        swagger_ui_parameters={"validatorUrl": None},  # the default badge asks swagger.io to validate the spec
    )


@router.get("/v1/params", tags=["params"], summary="JSON Schema of SkinParams, with defaults and descriptions")
def params_schema() -> dict:
    return SkinParams.model_json_schema()


@router.get("/v1/formats", tags=["params"], summary="Every file format Heatskin reads and writes, with its roles")
def formats() -> dict:
    return registry.describe()
