"""The admin dashboard pages: login with HUGE_ADMIN_TOKEN, then a live page fed by the admin API."""

from __future__ import annotations

from urllib.parse import parse_qs

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from server.routes.pages import templates
from server.security import ADMIN_COOKIE, token_matches

router = APIRouter(tags=["pages"])


@router.get("/admin", response_class=HTMLResponse, responses={303: {"description": "not logged in: to /admin/login"}})
def dashboard(request: Request) -> Response:
    if not request.app.state.signer.is_admin_cookie(request.cookies.get(ADMIN_COOKIE)):
        return RedirectResponse("/admin/login", status_code=303)
    return templates.TemplateResponse(request, "admin.html",
                                      {"run_plots": bool(request.app.state.server.settings.run_dir)})


@router.get("/admin/login", response_class=HTMLResponse)
def login_form(request: Request) -> Response:
    return templates.TemplateResponse(request, "login.html", {"error": None})


@router.post("/admin/login", response_class=HTMLResponse, responses={401: {"description": "wrong token"}})
async def login(request: Request) -> Response:
    token = parse_qs((await request.body()).decode("utf-8", "replace")).get("token", [""])[0]
    if not token_matches(token, request.app.state.server.settings.admin_token):
        return templates.TemplateResponse(request, "login.html", {"error": "That token is not right."}, status_code=401)
    response = RedirectResponse("/admin", status_code=303)
    response.set_cookie(ADMIN_COOKIE, request.app.state.signer.admin_cookie(), max_age=12 * 3600, httponly=True,
                        samesite="strict", secure=request.app.state.server.settings.cookie_secure)
    return response


@router.post("/admin/logout")
def logout() -> Response:
    response = RedirectResponse("/admin/login", status_code=303)
    response.delete_cookie(ADMIN_COOKIE)
    return response
