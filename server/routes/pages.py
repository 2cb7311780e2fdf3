"""HTML pages: the landing page and the labelling page (Jinja2, autoescaped)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from server import services
from server.deps import ServerDep
from server.routes.queries import Slug
from server.schemas import DEMOGRAPHIC_OPTIONS

WEBUI = Path(__file__).resolve().parents[2] / "webui"
templates = Jinja2Templates(directory=str(WEBUI / "templates"))
router = APIRouter(tags=["pages"], include_in_schema=True)

DEMOGRAPHIC_LABELS = {"country": "Country of residence", "nationality": "Nationality", "gender": "Gender",
                      "age_group": "Age group", "education": "Highest education", "ethnicity": "Ethnicity"}
# the form's options are the API's (server.schemas.DEMOGRAPHIC_OPTIONS): what it sends is what is stored
DEMOGRAPHIC_FIELDS = [(field, label, DEMOGRAPHIC_OPTIONS[field]) for field, label in DEMOGRAPHIC_LABELS.items()]


@router.get("/", response_class=HTMLResponse)
async def landing(request: Request, server: ServerDep) -> Response:
    """The active experiments, or straight to the only one."""
    experiments = await server.db.run(services.active_experiments, broker=server.broker)
    if len(experiments) == 1:
        return RedirectResponse(f"/e/{experiments[0].name}", status_code=303)
    return templates.TemplateResponse(request, "index.html", {"experiments": experiments})


@router.get("/e/{experiment}", response_class=HTMLResponse, responses={404: {"description": "unknown experiment"}})
async def labelling_page(experiment: Slug, request: Request, server: ServerDep) -> Response:
    """The labelling page; for an experiment no trainer has announced (yet), a page that says so
    (404) and lists those running, for the person who followed the link."""
    try:
        exp = await server.db.run(services.get_experiment, broker=server.broker, name=experiment)
    except services.NotFound:
        experiments = await server.db.run(services.active_experiments, broker=server.broker)
        return templates.TemplateResponse(request, "index.html", {"experiments": experiments, "missing": experiment},
                                          status_code=404)
    return templates.TemplateResponse(request, "label.html", {
        "experiment": exp.name, "target": server.settings.labels_target, "demographic_fields": DEMOGRAPHIC_FIELDS})
