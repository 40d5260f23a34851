"""Schemathesis against the live server, as an operator would run it: no 5xx, no answer that breaks
the schema, no status the document does not list. Bounded and seeded, so the suite stays short.

Driven through its Python API (one Hypothesis run per operation) rather than its pytest plugin,
whose fixture loader does not work with this pytest."""

import pytest
import schemathesis
from hypothesis import HealthCheck, given, seed, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.service.live import live_server

pytestmark = pytest.mark.full  # a fuzzing run: not in make test-fast

EXAMPLES = 30  # per operation
# What the contract promises. Left out: "schema-valid data is accepted", because one rule is not
# in the schema's language: the groups of a support or batch must have the same number of rows.
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module")
def live(trained, tmp_path_factory):
    db = tmp_path_factory.mktemp("fuzz") / "fuzz.db"
    limits = {"min_support": 10, "max_support": 40, "max_batch": 20}  # keeps generated bodies small
    with live_server(checkpoint=trained, database_url=f"sqlite:///{db}", **limits) as (url, keys):
        yield url, keys


def _fuzz(url: str, key: str, examples: int) -> tuple[int, dict]:
    api = schemathesis.openapi.from_url(url + "/openapi.json")
    headers = {"Authorization": f"Bearer {key}"}
    failures, ran = {}, 0
    for result in api.get_all_operations():
        operation = result.ok()

        @seed(20261215)
        @settings(max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
        @given(case=operation.as_strategy())
        def check(case):
            case.call_and_validate(base_url=url, headers=headers, checks=CHECKS)

        try:
            check()
        except Exception as e:  # one report per operation, all operations run
            failures[operation.label] = f"{type(e).__name__}: {str(e)[:1500]}"
        ran += 1
    return ran, failures


def test_the_live_service_keeps_its_contract(live):
    url, keys = live
    ran, failures = _fuzz(url, keys["operator"], EXAMPLES)
    assert ran >= 10
    assert not failures, "\n\n".join(f"{k}\n{v}" for k, v in failures.items())


@pytest.fixture(scope="module")
def planes(trained, tmp_path_factory):
    """A control-plane and a predict-plane server on one store (the control plane migrates it)."""
    db = f"sqlite:///{tmp_path_factory.mktemp('fuzz_planes') / 'planes.db'}"
    limits = {"min_support": 10, "max_support": 40, "max_batch": 20, "sync_interval_s": 0.1}
    with live_server(checkpoint=trained, database_url=db, plane="control", **limits) as (control, keys):
        with live_server(checkpoint=trained, database_url=db, plane="predict", **limits) as (predict, _):
            yield {"control": control, "predict": predict}, keys


@pytest.mark.parametrize("plane", ["control", "predict"])
@pytest.mark.parametrize("role", ["robot", "dashboard", "operator"])
def test_each_plane_keeps_its_contract_for_each_role(planes, plane, role):
    urls, keys = planes
    ran, failures = _fuzz(urls[plane], keys[role], EXAMPLES // 6)
    assert ran >= 5
    assert not failures, "\n\n".join(f"{k}\n{v}" for k, v in failures.items())
