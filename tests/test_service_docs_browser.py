"""The API docs page in a real headless Chromium (Debian's ``chromium``) against a live service on loopback.

Every request the pages make is recorded; any to another host than the service is refused and fails the test,
so the page must work without internet: Swagger UI renders the control route, and its "Try it out" of
``POST /v1/control`` with the example body answers 200. (ReDoc was dropped: its bundle fetches its logo from a
public host, which this test caught.) The browser is driven with
playwright's Python package, whose wheel carries its driver (no browser download: ``executable_path`` is
Debian's). Without chromium the test is skipped; ``.ci/run`` installs it.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from playwright.sync_api import BrowserContext, Route, sync_playwright

from tests.fixtures.live_service import LiveService, live_service
from tests.fixtures.onnx_models import write_policy_onnx

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveService]:
    root = tmp_path_factory.mktemp("docs")
    write_policy_onnx(root / "models" / "policy.onnx", ny=3, nu=2, nd=2, past_window=6, horizon=10)
    with live_service(root / "models", log=root / "service.log") as live:
        yield live


@pytest.fixture()
def browser(tmp_path: Path, server: LiveService) -> Iterator[tuple[BrowserContext, list[str]]]:
    """A fresh headless Chromium profile, and the URLs it was refused (any host but the service's)."""
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium; .ci/run installs it)")
    refused: list[str] = []
    own = urlsplit(server.url).netloc

    def only_the_service(route: Route) -> None:
        if urlsplit(route.request.url).netloc == own:
            route.continue_()
        else:
            refused.append(route.request.url)
            route.abort()

    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=CHROMIUM, headless=True, args=FLAGS,
            viewport={"width": 1280, "height": 1400})
        context.route("**/*", only_the_service)
        try:
            yield context, refused
        finally:
            context.close()


def test_swagger_ui_works_offline_and_try_it_out_answers_200(server: LiveService, tmp_path: Path,
                                                            browser: tuple[BrowserContext, list[str]]) -> None:
    context, refused = browser
    page = context.new_page()
    page.goto(f"{server.url}/docs")
    operation = page.locator("#operations-v1-control_v1_control_post")
    operation.wait_for(timeout=30_000)
    assert "The control trajectory for one building" in operation.inner_text()
    page.screenshot(path=str(tmp_path / "api-docs-offline.png"))  # docs/api-docs-offline.png is one of these
    operation.locator(".opblock-summary").click()
    operation.get_by_role("button", name="Try it out").click()
    body = operation.locator("textarea.body-param__text")
    assert '"model": "policy"' in body.input_value() and '"past_outputs"' in body.input_value()
    with page.expect_response(lambda r: r.url == f"{server.url}/v1/control" and r.request.method == "POST") as sent:
        operation.get_by_role("button", name="Execute").click()
    assert sent.value.status == 200 and len(sent.value.json()["controls"]) == 10
    status = operation.locator(".live-responses-table tbody .response-col_status").first
    status.wait_for()
    assert status.inner_text().strip() == "200"
    operation.locator(".live-responses-table").scroll_into_view_if_needed()
    page.screenshot(path=str(tmp_path / "api-docs-try-it-out.png"))  # and docs/api-docs-try-it-out.png
    assert refused == []
