"""The bundled web pages (static HTML + ES modules), with the operator token for this machine's browser only."""

from __future__ import annotations

import html
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse

from tactilab.app.security import may_receive_token

FRONTEND_DIR = Path(__file__).resolve().parents[2] / "frontend"
PAGES = ("live", "demos", "training", "trials", "results", "analysis", "study")

router = APIRouter(include_in_schema=False)


@router.get("/")
def index() -> RedirectResponse:
    return RedirectResponse("/live")


def render_page(request: Request, page: str) -> str:
    text = (FRONTEND_DIR / f"{page}.html").read_text()
    services = request.app.state.services
    meta = [f'<meta name="tactilab-page" content="{page}">']
    view = services.live_view
    if view is not None:
        meta.append(f'<meta name="tactilab-viser-port" content="{view.port}">')
    channel = getattr(request.app.state, "stop_channel", None)
    if channel is not None and channel.port is not None:  # the e-stop button posts there first (common.js)
        meta.append(f'<meta name="tactilab-stop-port" content="{channel.port}">')
    if may_receive_token(request):  # loopback client that asked for this server by its loopback address
        meta.append(f'<meta name="tactilab-token" content="{html.escape(request.app.state.operator_token)}">')
    return text.replace("<head>", "<head>\n" + "\n".join(meta), 1)


def _page_route(page: str):
    def serve(request: Request) -> HTMLResponse:
        return HTMLResponse(render_page(request, page))

    serve.__name__ = f"page_{page}"
    return serve


for _page in PAGES:
    router.add_api_route(f"/{_page}", _page_route(_page), methods=["GET"], response_class=HTMLResponse)
