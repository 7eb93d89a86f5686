"""The dashboard in a real headless Chromium (Debian's, driven by Playwright): submit, watch, e-stop.

Screenshots are kept in ``test-artifacts/`` (or ``$AGENTVLN_TEST_ARTIFACTS``).
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import zenoh

from tests.conftest import Network
from tests.gateway.stack import TOKEN, Gateway, running_gateway, small_stack
from tests.support import REPO

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]
ARTIFACTS = Path(os.environ.get("AGENTVLN_TEST_ARTIFACTS", REPO / "test-artifacts"))


@pytest.fixture(scope="module")
def gateway(network: Network, session: zenoh.Session, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Gateway]:
    tmp = tmp_path_factory.mktemp("dashboard")
    # rules: a task that explores for a while, so the e-stop lands on a moving robot
    small_stack(network, session, tmp, brain_env={"AGENTVLN_BRAIN_BACKEND": "rules"})
    with running_gateway(network, tmp) as gw:
        yield gw


@pytest.fixture
def page(gateway: Gateway) -> Iterator:
    if not Path(CHROMIUM).exists():
        pytest.fail("Chromium is needed for the dashboard test: apt-get install -y chromium (.ci/run does)")
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.errors = errors  # type: ignore[attr-defined]
        try:
            yield page
        finally:
            browser.close()


def test_submit_watch_and_estop_from_the_dashboard(page, gateway: Gateway, network: Network) -> None:  # noqa: ANN001
    from playwright.sync_api import expect

    page.goto(f"{gateway.url}/#token={TOKEN}")
    expect(page.locator("#robot-status")).to_contain_text(f"{network.robot}: brain up")
    assert "token=" not in page.url  # the token leaves the address bar (and the history)

    page.fill("#instruction", "Walk through the apartment and stop at the spaceship.")
    page.click("#submit")
    expect(page.locator("#tasks li").first).to_contain_text("Walk through the apartment")
    expect(page.locator("#task-state")).to_have_text("running", timeout=30_000)
    expect(page.locator("#timeline li")).not_to_have_count(0, timeout=30_000)
    expect(page.locator("#timeline li").first).to_contain_text("VLM:")
    expect(page.locator("#camera")).to_have_attribute("data-decision", re.compile(r"^[1-9]\d*$"), timeout=10_000)
    page.wait_for_function("document.getElementById('map').naturalWidth > 0", timeout=10_000)
    page.screenshot(path=str(ARTIFACTS / "dashboard-running.png"), full_page=True)

    task_id = page.locator("#task-id").inner_text()
    page.click("#estop")
    expect(page.locator("#estop")).to_have_attribute("aria-pressed", "true")
    expect(page.locator("#task-state")).to_have_text("cancelled", timeout=20_000)
    expect(page.locator("#task-reason")).to_have_text("estop")
    expect(page.locator("#robot-status")).to_contain_text("E-STOP", timeout=5_000)
    page.screenshot(path=str(ARTIFACTS / "dashboard-estop.png"), full_page=True)
    record = httpx.get(f"{gateway.url}/v1/tasks/{task_id}").json()
    assert (record["state"], record["reason"]) == ("cancelled", "estop")

    page.click("#estop")  # release
    expect(page.locator("#estop")).to_have_attribute("aria-pressed", "false")
    assert httpx.get(f"{gateway.url}/v1/estop").json()[0]["engaged"] is False
    assert page.errors == []  # type: ignore[attr-defined]


def test_the_dashboard_reports_a_refused_submission(page, gateway: Gateway) -> None:  # noqa: ANN001
    from playwright.sync_api import expect

    page.goto(f"{gateway.url}/")  # no token
    page.fill("#token", "")
    page.fill("#instruction", "go to the sofa")
    page.click("#submit")
    expect(page.locator("#submit-error")).to_have_text("missing or wrong bearer token")
