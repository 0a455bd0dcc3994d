"""Property-based fuzzing of the REST API from its own OpenAPI schema (schemathesis +
hypothesis) against a real uvicorn server: no input may produce a 5xx.

schemathesis' pytest plugin does not run under pytest 9 (it reads ``Function._nodeid``), so
each operation's strategy is driven by hypothesis directly."""

from __future__ import annotations

import os

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from tests.service.test_api import Service


@pytest.fixture(scope="module")
def service_url(tmp_path_factory):
    os.environ["HILSERVE_START_JOBS"] = "false"  # accept and queue jobs, start none
    svc = Service(tmp_path_factory.mktemp("fuzz") / "data")
    try:
        svc.start()
    finally:
        os.environ.pop("HILSERVE_START_JOBS")
    yield svc.url
    svc.stop()


def test_no_input_makes_the_service_fail(service_url):
    schema = schemathesis.openapi.from_url(service_url + "/openapi.json")
    tested, calls = [], []
    for result in schema.get_all_operations():
        op = result.ok()

        @given(case=op.as_strategy())
        @settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck),
                  database=None)  # fmt: skip
        def fuzz(case):
            resp = case.call_and_validate(base_url=service_url, checks=[not_a_server_error])
            calls.append(resp.status_code)

        fuzz()
        tested.append(f"{op.method.upper()} {op.path}")
    assert len(tested) >= 15, tested  # every route was exercised
    assert len(calls) >= 10 * len(tested)
    assert any(c == 422 for c in calls) and any(c < 300 for c in calls)  # both sides reached
