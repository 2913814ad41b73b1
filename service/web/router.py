"""The dashboard's pages and their static files, served by the API's own app.

The pages hold no data and need no token: each is a shell whose script asks
the /v1 API, with the token the user pasted, kept in the tab's
sessionStorage. So a page's URL can be bookmarked and shared without
carrying anything secret, and the API's role checks are the only ones.
The static files are a fixed list, each its own route, so that every route
of the app has its entry in the route table.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request, Response
from fastapi.responses import HTMLResponse
from fastapi.templating import Jinja2Templates

HERE = Path(__file__).parent
STATIC = {"megcal.css": "text/css; charset=utf-8", "megcal.js": "text/javascript; charset=utf-8"}
# Scripts and styles from this origin only (no inline code); figures arrive as blob: URLs
# (made by the page's own script, so reading one back is no leak).
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' blob: data:; connect-src 'self' blob:; script-src 'self'; style-src 'self'; "
        "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
}

templates = Jinja2Templates(directory=HERE / "templates")
router = APIRouter(tags=["web"], default_response_class=HTMLResponse)


def _page(request: Request, template: str, **context: object) -> HTMLResponse:
    response = templates.TemplateResponse(request, template, {"page": template.removesuffix(".html"), **context})
    response.headers.update(SECURITY_HEADERS)
    return response


@router.get("/")
def sign_in_page(request: Request) -> HTMLResponse:
    return _page(request, "signin.html")


@router.get("/devices")
def devices_page(request: Request) -> HTMLResponse:
    return _page(request, "devices.html")


@router.get("/devices/{device_id}")
def device_page(request: Request, device_id: str) -> HTMLResponse:
    return _page(request, "device.html", device_id=device_id)


@router.get("/devices/{device_id}/compare")
def compare_page(request: Request, device_id: str) -> HTMLResponse:
    """Two versions side by side: ``?a=3&b=7`` (the script reads them; changes are b minus a)."""
    return _page(request, "compare.html", device_id=device_id)


@router.get("/devices/{device_id}/calibrations/{version}")
def report_page(request: Request, device_id: str, version: int) -> HTMLResponse:
    return _page(request, "report.html", device_id=device_id, version=version)


@router.get("/upload")
def upload_page(request: Request) -> HTMLResponse:
    return _page(request, "upload.html")


def _static_route(name: str, media_type: str) -> None:
    body = (HERE / "static" / name).read_bytes()

    def static_file() -> Response:
        return Response(body, media_type=media_type, headers={"Cache-Control": "no-cache", **SECURITY_HEADERS})

    router.add_api_route(f"/static/{name}", static_file, methods=["GET"], response_class=Response, name=f"static {name}")


for _name, _media_type in STATIC.items():
    _static_route(_name, _media_type)
