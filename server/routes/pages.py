"""HTML pages: the landing page and the labelling page (Jinja2, autoescaped)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from server import services
from server.deps import ServerDep
from server.routes.queries import Slug

WEBUI = Path(__file__).resolve().parents[2] / "webui"
templates = Jinja2Templates(directory=str(WEBUI / "templates"))
router = APIRouter(tags=["pages"], include_in_schema=True)

PREFER_NOT = "Prefer not to say"
COUNTRIES = ["Argentina", "Australia", "Brazil", "Canada", "China", "Colombia", "Egypt", "France", "Germany",
             "India", "Indonesia", "Iran", "Italy", "Japan", "Kenya", "Mexico", "Netherlands", "Nigeria",
             "Pakistan", "Philippines", "Poland", "Portugal", "Russia", "South Africa", "South Korea", "Spain",
             "Sweden", "Switzerland", "Turkey", "Ukraine", "United Kingdom", "United States", "Venezuela",
             "Vietnam", "Other"]
DEMOGRAPHIC_FIELDS = [
    ("country", "Country of residence", [*COUNTRIES, PREFER_NOT]),
    ("nationality", "Nationality", [*COUNTRIES, PREFER_NOT]),
    ("gender", "Gender", ["Woman", "Man", "Non-binary", "Other", PREFER_NOT]),
    ("age_group", "Age group", ["18-24", "25-34", "35-44", "45-54", "55-64", "65 or older", PREFER_NOT]),
    ("education", "Highest education", ["Primary school", "High school", "Bachelor's degree", "Master's degree",
                                         "Doctorate", "Other", PREFER_NOT]),
    ("ethnicity", "Ethnicity", ["Asian", "Black", "Hispanic or Latino", "Middle Eastern or North African",
                                "White", "Mixed", "Other", PREFER_NOT]),
]


@router.get("/", response_class=HTMLResponse)
async def landing(request: Request, server: ServerDep) -> Response:
    """The active experiments, or straight to the only one."""
    experiments = await server.db.run(services.active_experiments, broker=server.broker)
    if len(experiments) == 1:
        return RedirectResponse(f"/e/{experiments[0].name}", status_code=303)
    return templates.TemplateResponse(request, "index.html", {"experiments": experiments})


@router.get("/e/{experiment}", response_class=HTMLResponse, responses={404: {"description": "unknown experiment"}})
async def labelling_page(experiment: Slug, request: Request, server: ServerDep) -> Response:
    exp = await server.db.run(services.get_experiment, broker=server.broker, name=experiment)
    return templates.TemplateResponse(request, "label.html", {
        "experiment": exp.name, "target": server.settings.labels_target, "demographic_fields": DEMOGRAPHIC_FIELDS})
