"""Property-based fuzzing of the OpenAPI schema with schemathesis, against a real `megcal serve` over HTTP.

Every operation of the schema gets a bounded number of generated requests
(valid and invalid ones), sent with an admin token so that they get past
authorisation and reach validation and the services. No response may be a
5xx, and each must conform to the schema: its status, content type and body
as the operation declares them (errors as problem+json, declared as every
route's 4XX and 5XX).
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from http_helpers import start_server, stop_server
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

EXAMPLES = 12  # per operation: the whole module stays well under a minute
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module")
def fuzzed_server(tmp_path_factory):
    server, process = start_server(tmp_path_factory.mktemp("fuzz"), workers="0", max_upload_bytes="100000")
    token = server.megcal("keys", "create", "--role", "admin", "--name", "fuzzer").stdout.strip().splitlines()[-1]
    yield server, token
    stop_server(process)
    log = server.log.read_text()
    assert "Traceback" not in log, log[-4000:]


def _fuzz(operation, server, token) -> list[int]:
    """Fuzz one operation; returns the status of every response."""
    statuses: list[int] = []

    @given(case=operation.as_strategy())
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        derandomize=True,  # the same examples every run: a failure here is reproducible
        suppress_health_check=list(HealthCheck),
        phases=[Phase.explicit, Phase.generate],
        database=None,
    )
    def run(case) -> None:
        response = case.call_and_validate(
            base_url=server.url, headers={"Authorization": f"Bearer {token}"}, checks=CHECKS
        )
        statuses.append(response.status_code)

    run()
    return statuses


def test_no_server_error_and_every_response_conforms(fuzzed_server):
    """Each operation fuzzed in turn (schemathesis' pytest plugin predates this pytest); all failures reported."""
    server, token = fuzzed_server
    api = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    failures, fuzzed, statuses = [], [], []
    for result in api.get_all_operations():
        operation = result.ok()
        fuzzed.append(operation.label)
        try:
            statuses += _fuzz(operation, server, token)
        except Exception as exc:  # noqa: BLE001 - collected, then reported together
            failures.append(f"{operation.label}: {exc}")
    assert len(fuzzed) >= 15, fuzzed
    assert not failures, "\n\n".join(failures)
    # The fuzzer reached the services, not only the front door: both refusals and successes came back.
    assert len(statuses) >= 3 * len(fuzzed) and any(s < 300 for s in statuses) and any(400 <= s < 500 for s in statuses)
    print(f"{len(statuses)} requests over {len(fuzzed)} operations; statuses {sorted(set(statuses))}")
