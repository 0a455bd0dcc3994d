"""The API keeps its contract: schemathesis' CLI (``st run --checks all``) against the real
service's own ``/openapi.json``, a tokenless service and one with a token, jobs accepted but
not started (``HILSERVE_START_JOBS=false``). Any failure of any check fails the test: a 5xx,
an undocumented status or body, a valid request refused, an invalid one accepted, a
declared security scheme the service ignores."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.service.test_api import Service

ST = str(Path(sys.executable).parent / "st")
CONFIG = Path(__file__).with_name("schemathesis.toml")


@pytest.mark.parametrize("token", [None, "fuzz-token"])
def test_schemathesis_finds_no_failure(tmp_path, token):
    os.environ["HILSERVE_START_JOBS"] = "false"  # accept and queue jobs, start none
    svc = Service(tmp_path / "data", token=token)
    try:
        svc.start()
    finally:
        os.environ.pop("HILSERVE_START_JOBS")
    try:
        # the run with a token fuzzes every route in depth (every phase); the tokenless one
        # checks the same contract with the coverage phase's boundary cases and the stateful
        # links only (random fuzzing took 60 of its 110 s here and is the token run's job)
        cmd = [ST, "--config-file", str(CONFIG), "run", "--checks", "all", "--max-examples", "25",
               "--seed", "1", "--no-color", f"{svc.url}/openapi.json"]  # fmt: skip
        if token:
            cmd += ["--header", f"Authorization: Bearer {token}"]
        else:
            cmd += ["--phases", "coverage,stateful"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stdout[-6000:] + p.stderr[-2000:]
    finally:
        svc.stop()
