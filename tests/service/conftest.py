"""Fixtures of the service tests."""

from __future__ import annotations

import pytest

from tests.service.test_api import Service


@pytest.fixture()
def service(tmp_path):
    """The service (`hilserve serve`) under a real uvicorn, on free loopback ports."""
    svc = Service(tmp_path / "data")
    svc.start()
    yield svc
    svc.stop()
