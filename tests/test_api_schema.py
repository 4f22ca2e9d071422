"""The OpenAPI document describes every answer, and the API's models are the services' own."""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import pytest

from app.config import Settings
from app.main import create_app
from app.services.analyses import AnalysisSettings
from app.storage.repo import EpisodeInfo
from app.web.schemas import AnalysisQuery, EpisodeOut

# The controller's answers are relayed as the controller gives them (app/web/runner.py): their
# schema is an open object by design. Every other JSON answer names its fields.
RELAYED = {
    ("post", "/api/controller/estop"),
    ("post", "/api/controller/estop/release"),
    ("post", "/api/controller/stop"),
    ("get", "/api/controller/state"),
}


@pytest.fixture(scope="module")
def openapi(tmp_path_factory) -> dict[str, Any]:
    url = f"sqlite:///{tmp_path_factory.mktemp('openapi') / 'never-opened.db'}"
    return create_app(Settings(env="test", database_url=url)).openapi()


def _named(schema: dict[str, Any], components: dict[str, Any]) -> bool:
    """A schema that says what the answer holds: a model's fields, or a list or choice of them."""
    if "$ref" in schema:
        return _named(components[schema["$ref"].rsplit("/", 1)[1]], components)
    if "properties" in schema:
        return True
    for key in ("oneOf", "anyOf"):
        if key in schema:
            alts = [s for s in schema[key] if s != {"type": "null"}]
            return bool(alts) and all(_named(s, components) for s in alts)
    if schema.get("type") == "array":
        return _named(schema.get("items", {}), components)
    return False


def test_every_json_answer_has_a_documented_schema(openapi):
    components = openapi["components"]["schemas"]
    missing, open_objects = [], []
    for path, ops in openapi["paths"].items():
        for method, op in ops.items():
            ok = {code: r for code, r in op["responses"].items() if code.startswith("2")}
            assert ok, f"{method.upper()} {path}: no success answer documented"
            for code, answer in ok.items():
                content = answer.get("content", {})
                if code == "204":
                    continue
                assert content, f"{method.upper()} {path} {code}: no content documented"
                if "application/json" not in content:
                    continue  # a file or a stream: its media type is what is documented
                schema = content["application/json"].get("schema", {})
                if not schema:
                    missing.append(f"{method.upper()} {path} {code}")
                elif not _named(schema, components):
                    open_objects.append((method, path))
    assert missing == []
    assert set(open_objects) == RELAYED


def test_json_answers_of_the_data_api_are_named_models(openapi):
    paths = openapi["paths"]
    expect = {
        "/api/episodes": "EpisodePage",
        "/api/episodes/{episode_id}": "EpisodeDetail",
        "/api/episodes/{episode_id}/segmentation": "EpisodeSegmentation",
        "/api/studies/{study_id}": "StudyDetail",
        "/api/studies/{study_id}/results": "StudyResults",
        "/api/studies/{study_id}/ratings": "RatingRowPage",
        "/api/studies/{study_id}/questionnaires": "AnswerRowPage",
    }
    for path, model in expect.items():
        schema = paths[path]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
        assert schema == {"$ref": f"#/components/schemas/{model}"}, path
    results = openapi["components"]["schemas"]["StudyResults"]
    assert results["discriminator"]["propertyName"] == "kind"
    export = paths["/api/studies/{study_id}/export"]["get"]["responses"]["200"]["content"]
    assert export["application/zip"]["schema"] == {"type": "string", "format": "binary"}


def test_component_names_are_not_module_qualified(openapi):
    # Two models of one name in different modules make pydantic qualify both with the module.
    assert [n for n in openapi["components"]["schemas"] if n.startswith("app__")] == []


def test_episode_out_is_episode_info_less_its_internal_fields():
    info = {f.name: f for f in fields(EpisodeInfo)}
    assert list(EpisodeOut.model_fields) == [n for n in info if n in EpisodeOut.model_fields]
    internal = set(info) - set(EpisodeOut.model_fields)
    assert internal == {
        "participant_id", "participant_ref", "participant_excluded", "section_id", "trial_id",
        "created_at", "ended_at",
    }  # fmt: skip


def test_analysis_query_defaults_are_the_settings_defaults():
    assert set(AnalysisQuery.model_fields) <= {f.name for f in fields(AnalysisSettings)}
    assert AnalysisSettings(**AnalysisQuery().model_dump()) == AnalysisSettings()


@pytest.mark.parametrize("t", ["inf", "-inf", "1e309", "nan", "0", "-1", "x"])
def test_non_finite_or_non_positive_t_is_invalid(db, client_for, t):
    r = client_for(db).get("/api/studies/1/results", params={"t": t})
    assert r.status_code == 422
    assert r.json()["detail"].startswith("query.t: ")
    assert r.json()["errors"][0]["loc"] == ["query", "t"]


def test_analysis_query_errors_name_the_parameter(db, client_for):
    c = client_for(db)
    r = c.get("/api/studies/1/results", params={"k": 0, "scaling": "bad"})
    assert r.status_code == 422
    assert {tuple(e["loc"]) for e in r.json()["errors"]} == {("query", "k"), ("query", "scaling")}
    # The rules across parameters keep their own message.
    r = c.get("/api/studies/1/results", params={"selection": "fixed"})
    assert r.json() == {"detail": "n_rep: required when selection is 'fixed'"}
    # A valid query reaches the study lookup.
    r = c.get("/api/studies/1/results", params={"t": "0.5", "exclude_flags": ["a", "b"]})
    assert r.status_code == 404
