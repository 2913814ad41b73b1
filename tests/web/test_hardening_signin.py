"""Sign-in hardening in a real Chromium: without JavaScript the key never lands in a URL; ``next`` stays on this origin."""

from __future__ import annotations

from urllib.parse import quote

import pytest


def test_without_javascript_the_token_never_appears_in_a_url(browser, server, tokens):
    context = browser.new_context(java_script_enabled=False)
    page = context.new_page()
    page.set_default_timeout(20_000)
    urls: list[str] = []
    page.on("request", lambda request: urls.append(request.url))
    try:
        page.goto(f"{server.url}/")
        field = page.locator("#token")
        assert field.get_attribute("name") is None  # nothing a form submission could carry
        assert field.is_disabled() and page.locator("#signin-submit").is_disabled()
        assert "needs JavaScript" in page.locator("noscript").inner_text()
        field.focus()
        page.keyboard.type(tokens["technician"])
        page.keyboard.press("Enter")
        page.wait_for_timeout(500)  # a submission, had there been one, would have navigated by now
        urls.append(page.url)
    finally:
        context.close()
    assert urls and not [u for u in urls if tokens["technician"] in u or "token" in u]


# As they stand in the query: "/\\evil", "/<tab>/evil" (both read as "//evil" by a browser), "//evil", a full URL
@pytest.mark.parametrize("next_query", ["/%5Cevil.example/", "/%09/evil.example/", "//evil.example/", "https%3A%2F%2Fevil.example%2F"])
def test_a_next_that_leaves_the_origin_is_refused(page, server, tokens, next_query):
    page.goto(f"{server.url}/?next={next_query}")
    page.locator("#token").fill(tokens["technician"])
    page.keyboard.press("Enter")
    page.wait_for_url(f"{server.url}/devices")
    assert page.url == f"{server.url}/devices"


def test_a_next_on_this_origin_is_followed(page, server, tokens):
    page.goto(f"{server.url}/?next={quote('/upload?x=1', safe='')}")
    page.locator("#token").fill(tokens["technician"])
    page.keyboard.press("Enter")
    page.wait_for_url(f"{server.url}/upload?x=1")
