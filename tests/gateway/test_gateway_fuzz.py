"""Property-based fuzzing of the gateway's OpenAPI surface (schemathesis): no request gets a 5xx.

Its own stack, because fuzzed submissions fill the brain's queue with nonsense tasks.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
import schemathesis
from schemathesis import GenerationMode
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable

from tests.conftest import Network
from tests.gateway.stack import AUTH, Gateway, running_gateway, small_stack

EXAMPLES = 60  # per operation and variant


@pytest.fixture(scope="module")
def gateway(network: Network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gateway]:
    tmp = tmp_path_factory.mktemp("fuzz")
    # replay by default: fuzzed tasks end at once; max_queued 2 makes the queue-full path common too
    small_stack(network, session, tmp, brain_env={"AGENTVLN_BRAIN_BACKEND": "replay", "AGENTVLN_BRAIN_MAX_QUEUED": "2"})
    with running_gateway(network, tmp) as gw:
        yield gw


def operations(gateway: Gateway) -> list:
    schema = schemathesis.openapi.from_url(f"{gateway.url}/openapi.json")
    found = [result.ok() for result in schema.get_all_operations()]
    assert len(found) >= 14
    return found


@pytest.mark.parametrize(("authorised", "mode"), [(True, GenerationMode.POSITIVE), (True, GenerationMode.NEGATIVE),
                                                (False, GenerationMode.POSITIVE)],
                         ids=["valid-with-token", "invalid-with-token", "valid-without-token"])
def test_no_request_gets_a_server_error(gateway: Gateway, authorised: bool, mode: GenerationMode) -> None:
    failures: list[str] = []
    statuses: dict[int, int] = {}
    for operation in operations(gateway):
        if operation.path.endswith("/events"):
            continue  # a stream; its inputs are the path, query and header checked in the e2e tests

        @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy(generation_mode=mode))
        def fuzz(case) -> None:  # noqa: ANN001 - a schemathesis Case
            headers = dict(case.headers or {})
            if authorised:
                headers.update(AUTH)
            response = case.call(base_url=gateway.url, headers=headers, timeout=20)
            statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
            if response.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path} {case.query} -> {response.status_code}: "
                                f"{response.text[:200]}")

        try:
            fuzz()
        except Unsatisfiable:  # nothing to make invalid (an operation without inputs)
            assert mode is GenerationMode.NEGATIVE
    assert not failures, "\n".join(failures[:20])
    assert sum(statuses.values()) >= 100 and any(code < 300 for code in statuses) or mode is GenerationMode.NEGATIVE, statuses
    if not authorised:
        assert 401 in statuses
    assert httpx.get(f"{gateway.url}/healthz", timeout=5).status_code == 200
    assert gateway.proc is not None and gateway.proc.alive()
