"""The admin dashboard pages: login with HUGE_ADMIN_TOKEN, then a live page fed by the admin API."""

from __future__ import annotations

from urllib.parse import parse_qs

import redis
from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response

from server.deps import ServerDep, admin_failure_key, client_address
from server.routes.pages import templates
from server.security import ADMIN_COOKIE, ADMIN_MAX_AGE, token_matches

router = APIRouter(tags=["pages"])


@router.get("/admin", response_class=HTMLResponse, responses={303: {"description": "not logged in: to /admin/login"}})
async def dashboard(request: Request, server: ServerDep) -> Response:
    if not await server.admin_sessions.valid(request.cookies.get(ADMIN_COOKIE)):
        return RedirectResponse("/admin/login", status_code=303)
    return templates.TemplateResponse(request, "admin.html", {"run_plots": bool(server.settings.run_dir)})


@router.get("/admin/login", response_class=HTMLResponse)
def login_form(request: Request) -> Response:
    return templates.TemplateResponse(request, "login.html", {"error": None})


@router.post("/admin/login", response_class=HTMLResponse,
             openapi_extra={"requestBody": {"required": True, "content": {"application/x-www-form-urlencoded": {
                 "schema": {"type": "object", "required": ["token"], "properties": {"token": {"type": "string"}}}}}}},
             responses={303: {"description": "logged in: to /admin, with the session cookie"},
                        401: {"description": "wrong token"},
                        429: {"description": "too many wrong tokens from this address (Retry-After)"},
                        503: {"description": "the session could not be stored (Redis unreachable)"}})
async def login(request: Request, server: ServerDep) -> Response:
    """A new dashboard session for the right token; wrong ones count against the address's limit."""
    key = admin_failure_key("login", client_address(request))
    wait = await server.limits.retry_after(server.limits.admin_failures, key)
    if wait is not None:
        return templates.TemplateResponse(request, "login.html", {"error": f"Too many wrong tokens from this "
                                          f"address; try again in {wait} s."},
                                          status_code=429, headers={"Retry-After": str(wait)})
    token = parse_qs((await request.body()).decode("utf-8", "replace")).get("token", [""])[0]
    if not token_matches(token, server.settings.admin_token):
        await server.limits.hit(server.limits.admin_failures, key)
        return templates.TemplateResponse(request, "login.html", {"error": "That token is not right."}, status_code=401)
    try:
        cookie = await server.admin_sessions.start()
    except redis.RedisError as exc:
        return templates.TemplateResponse(request, "login.html", {"error": f"The session could not be stored: "
                                          f"Redis is unreachable ({exc})."}, status_code=503)
    response = RedirectResponse("/admin", status_code=303)
    response.set_cookie(ADMIN_COOKIE, cookie, max_age=ADMIN_MAX_AGE, httponly=True, samesite="strict",
                        secure=server.settings.cookie_secure)
    return response


@router.post("/admin/logout")
async def logout(request: Request, server: ServerDep) -> Response:
    """Ends the session on the server too: the cookie, if kept, no longer works."""
    try:
        await server.admin_sessions.end(request.cookies.get(ADMIN_COOKIE))
        response: Response = RedirectResponse("/admin/login", status_code=303)
    except redis.RedisError as exc:
        response = JSONResponse({"detail": f"the session could not be ended on the server: Redis is unreachable "
                                           f"({exc}); its cookie is deleted here, and it lapses within "
                                           f"{ADMIN_MAX_AGE // 3600} h"}, status_code=503)
    response.delete_cookie(ADMIN_COOKIE)
    return response
