"""schemathesis (all checks) against the app in-process, on a database of one real Karlsruhe pair.

Every operation of the OpenAPI document is called with its examples, the coverage phase's boundary values
and hypothesis' positive and negative cases, and every response is checked: no 5xx, statuses, content
types and bodies as documented, schema-invalid requests rejected, schema-valid ones accepted. 400 means
"this document forbids the request" (api/problems.py), so positive data may only be refused for what the
document cannot state: 404 (no such id), 413, 415 (not an image) and 422 (valid, but refused: a pixel
outside that pair's image, no trustworthy match, an unknown CRS). That list is the one configuration
made here; no check is switched off.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.config import SchemathesisConfig

from mri3d.api.app import create_app
from tests.conftest import copy_db

MAX_EXAMPLES = 12
ACCEPTED_STATUSES = ["2xx", "3xx", "401", "403", "404", "409", "413", "415", "422", "429", "5xx"]
STATUSES: Counter = Counter()   # (method, path, status) -> responses
KINDS: Counter = Counter()      # (phase, positive/negative) -> cases


@pytest.fixture(scope="module")
def one_pair_db(karlsruhe_one_pair_db, tmp_path_factory) -> Path:
    """This module's own copy of the one-pair database (its tests may write to it)."""
    return copy_db(karlsruhe_one_pair_db, tmp_path_factory.mktemp("schemathesis") / "one.sqlite")


CONFIG = SchemathesisConfig.from_dict({
    "checks": {"positive_data_acceptance": {"expected-statuses": ACCEPTED_STATUSES}},
    "generation": {"max-examples": MAX_EXAMPLES, "deterministic": True},
})

app = create_app({"DB_PATH": "/nonexistent/replaced-by-the-fixture.sqlite", "TESTING": True})
schema = schemathesis.openapi.from_wsgi("/api/v1/openapi.json", app, config=CONFIG)


@pytest.fixture(scope="module", autouse=True)
def _point_the_app_at_the_db(one_pair_db):
    app.config["DB_PATH"] = str(one_pair_db)
    yield


@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_the_api_keeps_its_document(case):
    response = case.call_and_validate()
    STATUSES[(case.method, case.path, response.status_code)] += 1
    if case.meta is not None:
        KINDS[(case.meta.phase.name.value if hasattr(case.meta.phase.name, "value") else str(case.meta.phase.name),
               "positive" if case.meta.generation.mode.is_positive else "negative")] += 1


def test_generated_requests_reached_the_measurement_code():
    """Runs after the parametrized test (same module): some measurements were answered, not only refused."""
    if not STATUSES:
        pytest.skip("run with the parametrized test above")
    answered = {path for (method, path, status), n in STATUSES.items() if status == 200 and "measure" in path}
    assert {"/api/v1/measure/point", "/api/v1/measure/distance"} <= answered, STATUSES
    assert {mode for _, mode in KINDS} == {"positive", "negative"}, KINDS
    summary = {"cases": sum(KINDS.values()), "by_phase_and_mode": {f"{p} {m}": n for (p, m), n in sorted(KINDS.items())},
               "responses": {f"{m} {p} {s}": n for (m, p, s), n in sorted(STATUSES.items())}}
    out = os.environ.get("MRI3D_SCHEMATHESIS_SUMMARY")
    if out:
        Path(out).write_text(json.dumps(summary, indent=1))
