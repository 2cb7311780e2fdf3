"""Inputs that pass the shape checks must still never give a 5xx (issue 23): ids that are not
UUIDs, NUL and other control characters, integers past what the columns hold, a validly signed
cookie for an annotator the database lacks, and demographics outside the form's options."""

import json
import uuid

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.models import Annotator
from server.security import ANNOTATOR_COOKIE
from tests.utils.api import BASE

BIGINT_MAX = 2**63 - 1


def client_of(service) -> TestClient:
    """A client that sees a server error as the 500 a browser would get, not as an exception."""
    return TestClient(service.app, base_url=BASE, raise_server_exceptions=False)


def annotator_of(service) -> TestClient:
    client = client_of(service)
    assert client.post("/api/v1/annotators").status_code == 201
    return client


def stored(service, annotator_id: str) -> Annotator:
    with service.app.state.sessions() as session:
        return session.scalars(select(Annotator).where(Annotator.id == annotator_id)).one()


@pytest.mark.parametrize("value", ["Spa\x00in", "Spain\n", "\x7f", "\x85"])
def test_control_characters_in_demographics_are_a_422_naming_the_field(service, value):
    annotator = annotator_of(service)
    response = annotator.put("/api/v1/annotators/me/demographics", json={"country": value})
    assert response.status_code == 422
    (error,) = response.json()["detail"]
    assert error["loc"] == ["body", "country"] and "country" in error["msg"] and "control character" in error["msg"]


@pytest.mark.parametrize("path", ["/api/v1/annotators/me/demographics", "/api/v1/queries/{query_id}/label"])
def test_a_lone_surrogate_is_a_422_not_a_500(service, path):
    """JSON may escape one ("\\ud800"); the 422 echoes the input, which as UTF-8 was a 500."""
    (q,) = service.seed()
    annotator = annotator_of(service)
    annotator.get("/api/v1/experiments/exp-a/queries/next")
    field = "country" if "demographics" in path else "choice"
    method = "PUT" if "demographics" in path else "POST"
    response = annotator.request(method, path.format(query_id=q.query_id), content=json.dumps({field: "\ud800"}),
                                 headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert [error["loc"] for error in response.json()["detail"]] == [["body", field]]


@pytest.mark.parametrize("body", ['{"choice": "left", "response_ms": 1e400}', '{"choice": -1e400}'])
def test_a_number_json_cannot_hold_is_a_422_not_a_500(service, body):
    """1e400 reads as inf; the 422 echoes it, and JSON has no inf (found by `huge bench crowd-abuse`)."""
    (q,) = service.seed()
    annotator = annotator_of(service)
    annotator.get("/api/v1/experiments/exp-a/queries/next")
    response = annotator.post(f"/api/v1/queries/{q.query_id}/label", content=body,
                              headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    assert "inf" in response.text


@pytest.mark.parametrize("field", ["prolific_pid", "study_id", "session_id"])
def test_a_nul_in_a_study_id_is_a_422_naming_the_field(service, field):
    client = client_of(service)
    response = client.post("/api/v1/annotators", json={field: "5f\x00e1"})
    assert response.status_code == 422
    (error,) = response.json()["detail"]
    assert error["loc"] == ["body", field] and field in error["msg"]
    assert client.post("/api/v1/annotators", json={field: "5fe1"}).status_code == 201


@pytest.mark.parametrize("query_id", ["q" * 5000, "not-a-uuid", "00000000-0000-0000-0000-00000000000G"])
def test_query_ids_that_are_not_uuids_are_a_404(service, query_id):
    service.seed()
    annotator = annotator_of(service)
    assert annotator.get("/api/v1/experiments/exp-a/queries/next").status_code == 200
    answered = annotator.post(f"/api/v1/queries/{query_id}/label", json={"choice": "left"})
    assert answered.status_code == 404 and "UUID" in answered.json()["detail"]
    for which in ("goal", "left", "right"):
        image = annotator.get(f"/api/v1/queries/{query_id}/images/{which}.png")
        assert image.status_code == 404 and "UUID" in image.json()["detail"]
    admin = client_of(service).get(f"/api/v1/admin/queries/{query_id}", headers=service.admin_headers())
    assert admin.status_code == 404 and "UUID" in admin.json()["detail"]


def test_the_backfill_cursor_takes_any_bigint_and_refuses_more(service):
    (q,) = service.seed()
    annotator = annotator_of(service)
    annotator.get("/api/v1/experiments/exp-a/queries/next")
    assert annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 201
    client, headers = client_of(service), service.admin_headers()
    for after in (2**31, 2**40, BIGINT_MAX):  # past the INTEGER seq column: nothing follows
        page = client.get("/api/v1/experiments/exp-a/labels", params={"after": after}, headers=headers)
        assert page.status_code == 200, after
        assert page.json()["data"] == [] and page.json()["next_after"] == after and page.json()["latest_seq"] == 1
    for after in (BIGINT_MAX + 1, 2**70):
        refused = client.get("/api/v1/experiments/exp-a/labels", params={"after": after}, headers=headers)
        assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["query", "after"], after


def test_a_signed_cookie_for_a_missing_annotator_is_a_401_and_takes_no_lease(service):
    (q,) = service.seed()
    ghost = client_of(service)
    ghost.cookies.set(ANNOTATOR_COOKIE, service.app.state.signer.annotator_cookie(str(uuid.uuid4())))
    for method, path, body in [("GET", "/api/v1/experiments/exp-a/queries/next", None),
                               ("POST", f"/api/v1/queries/{q.query_id}/label", {"choice": "left"}),
                               ("GET", "/api/v1/annotators/me", None),
                               ("PUT", "/api/v1/annotators/me/demographics", {"country": "Spain"})]:
        response = ghost.request(method, path, json=body)
        assert response.status_code == 401, path
        assert "unknown" in response.json()["detail"] and "POST /api/v1/annotators" in response.json()["detail"]
    assert service.broker.queue_depth("exp-a") == 1
    real = annotator_of(service)  # the query was not leased to the ghost: the next annotator gets it at once
    leased = real.get("/api/v1/experiments/exp-a/queries/next")
    assert leased.status_code == 200 and leased.json()["query_id"] == q.query_id
    assert real.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"}).status_code == 201


def test_an_annotator_deleted_after_its_first_calls_gets_a_401_on_the_answer(service):
    """A server that has seen the annotator (its per-process cache) still answers 401, not 500,
    when the row is gone (a database reset while the server runs)."""
    (q,) = service.seed()
    annotator = annotator_of(service)
    annotator_id = annotator.get("/api/v1/annotators/me").json()["annotator_id"]
    assert annotator.get("/api/v1/experiments/exp-a/queries/next").status_code == 200
    with service.app.state.sessions() as session:
        session.delete(session.get(Annotator, annotator_id))
        session.commit()
    answered = annotator.post(f"/api/v1/queries/{q.query_id}/label", json={"choice": "left"})
    assert answered.status_code == 401 and "unknown" in answered.json()["detail"]
    assert annotator.get("/api/v1/annotators/me").status_code == 401


def test_demographics_outside_the_forms_options_are_stored_as_other(service):
    from server.schemas import DEMOGRAPHIC_OPTIONS

    annotator = annotator_of(service)
    annotator_id = annotator.get("/api/v1/annotators/me").json()["annotator_id"]
    response = annotator.put("/api/v1/annotators/me/demographics",
                             json={"country": "Atlantis", "nationality": "spain", "gender": " woman ",
                                   "age_group": "17", "education": "<script>alert(1)</script>", "ethnicity": ""})
    assert response.status_code == 200
    row = stored(service, annotator_id)
    assert (row.country, row.nationality, row.gender, row.age_group, row.education, row.ethnicity) == (
        "Other", "Spain", "Woman", "Other", "Other", None)
    tables = client_of(service).get("/api/v1/admin/demographics", headers=service.admin_headers()).json()["tables"]
    assert {r["value"] for r in tables["country"]} == {"Other"}
    assert all(r["value"] in (*DEMOGRAPHIC_OPTIONS[field], "Other", "(no answer)")
               for field, rows in tables.items() for r in rows)


def test_every_option_of_the_form_is_stored_as_it_is(service):
    from server.schemas import DEMOGRAPHIC_OPTIONS

    annotator = annotator_of(service)
    annotator_id = annotator.get("/api/v1/annotators/me").json()["annotator_id"]
    for field, options in DEMOGRAPHIC_OPTIONS.items():
        for option in options:
            assert annotator.put("/api/v1/annotators/me/demographics", json={field: option}).status_code == 200
            assert getattr(stored(service, annotator_id), field) == option


def test_the_422s_are_documented_as_they_are_written(service):
    """FastAPI's validation errors ({"detail": [...]}, HTTPValidationError), never declared as ErrorPublic."""
    spec = service.client.get("/openapi.json").json()
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            documented = operation["responses"].get("422")
            if documented is not None:
                schema = documented["content"]["application/json"]["schema"]
                assert schema == {"$ref": "#/components/schemas/HTTPValidationError"}, (method, path)
    assert "422" in spec["paths"]["/api/v1/annotators/me/demographics"]["put"]["responses"]


@pytest.mark.parametrize("path", ["/api/v1/admin/experiments/exp%00a/labels.csv", "/api/v1/admin/queries/q%00",
                                  "/api/v1/experiments/exp%00a/labels", "/api/v1/experiments/exp%00a/queries/next",
                                  "/e/exp%00a"])
def test_a_nul_in_a_path_is_refused_not_a_500(service, path):
    service.seed()
    annotator = annotator_of(service)
    response = annotator.get(path, headers=service.admin_headers())
    assert response.status_code in (404, 422), response.text
