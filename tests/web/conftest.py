"""A real `megcal serve` and a real headless Chromium (Debian's), driven by Playwright.

Playwright's own browser downloads are never used: the browser is the
system's /usr/bin/chromium, which .ci/run installs with apt-get.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from http_helpers import Server, start_server, stop_server  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-default-apps",
    "--disable-extensions", "--metrics-recording-only", "--mute-audio",
]
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Server:
    server, process = start_server(tmp_path_factory.mktemp("megcal-web"))
    yield server
    stop_server(process)


@pytest.fixture(scope="module")
def tokens(server) -> dict[str, str]:
    """A key per role, named after this process so that reruns on one database keep apart."""
    return {
        role: server.megcal("keys", "create", "--role", role, "--name", f"web-{role}-{os.getpid()}").stdout.strip().splitlines()[-1]
        for role in ("pipeline", "technician", "admin")
    }


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium (apt-get install chromium), as .ci/run does")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture
def page(browser):
    """A fresh tab that fails the test on any console error or uncaught page error."""
    context = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(20_000)
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text} at {m.location}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.problems = problems
    yield page
    context.close()
    assert not problems, "the pages logged errors:\n" + "\n".join(problems)


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS
