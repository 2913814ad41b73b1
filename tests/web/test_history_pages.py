"""The device page's trend view and audit trail, and the compare page, in a real browser (issue 15).

Five cooldowns of a 306-channel helmet (tests/service/history_docs.py) are
stored through the real server's jobs transition; the trend view must name
the drifting sensor, the compare page list exactly the three moved sensors
with both helmet figures drawn. A small device's session is uploaded for
real (31 recordings by one technician) to see the audit trail fold and page.
The `page` fixture fails the test on any console or page error.
"""

from __future__ import annotations

import os

import pytest
from history_docs import DRIFTING, FLAGGED, JUMPED, five_cooldowns, helmet, store
from http_helpers import register, upload_all
from test_browser import _figure_contents, _session_dir, sign_in

from service.db import Database

LONG = "x" * 300  # an unbreakable reason: it must wrap, not widen the page


def _no_sideways_scroll(page, width: int) -> None:
    page.set_viewport_size({"width": width, "height": 900})
    assert page.evaluate("document.documentElement.scrollWidth") <= width


@pytest.mark.timeout(180)
def test_trend_view_compare_page_and_folded_audit_in_a_browser(page, server, tokens, tmp_path, artifacts):
    device = helmet(f"web-history-{os.getpid()}")
    database = Database(server.database_url)
    try:
        with server.client(tokens["technician"]) as tech:
            assert store(tech, database, device, five_cooldowns(device)) == [1, 2, 3, 4, 5]
    finally:
        database.dispose()
    with server.client(tokens["admin"]) as admin:
        r = admin.post(f"/v1/devices/{device.id}/calibrations/4/activate", json={"reason": LONG})
        assert r.status_code == 200, r.text
    name = {i: device.channels[i].name for i in (*JUMPED, DRIFTING, FLAGGED)}

    # The device page: the drifting sensor named, the jumps most changed, the heatmap drawn.
    sign_in(page, server, tokens["pipeline"], f"/devices/{device.id}")
    page.locator("#trend-svg[data-loaded=true]").wait_for(timeout=30_000)
    drifts = page.locator("#trend-drifts").inner_text()
    assert drifts.startswith("Drifting (1): ") and name[DRIFTING] in drifts and "from v3 to v5" in drifts, drifts
    top = page.locator("#trend-top tbody th").all_inner_texts()
    assert set(top[:3]) == {name[i] for i in JUMPED}, top
    assert page.locator("#trend-svg").evaluate("img => img.naturalWidth") > 100
    v3 = page.locator("#timeline li.version", has_text="Version 3").inner_text()
    assert "Moved sensors\n3: " in v3 or "Moved sensors\t3: " in v3, v3
    assert all(name[i] in v3 for i in JUMPED) and name[FLAGGED] not in v3.split("Moved sensors")[1].split("\n")[1]
    _no_sideways_scroll(page, 1280)
    page.screenshot(path=artifacts / "device-trend.png", full_page=True)
    _no_sideways_scroll(page, 390)
    page.screenshot(path=artifacts / "device-trend-390px.png", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 900})

    # The compare form leads to the compare page of the two newest versions; then 2 against 3.
    page.get_by_role("button", name="Compare", exact=True).click()
    page.wait_for_url(f"**/devices/{device.id}/compare?a=4&b=5")
    page.goto(f"{server.url}/devices/{device.id}/compare?a=2&b=3")
    page.locator("#compare-plots img[data-loaded=true]").nth(1).wait_for(timeout=60_000)
    moved = page.locator("#moved tbody th").all_inner_texts()
    assert sorted(moved) == sorted(name[i] for i in JUMPED), moved
    cells = page.locator("#moved tbody tr").first.locator("td").all_inner_texts()
    assert 0.2 < float(cells[0]) < 0.4 and 7 < float(cells[2]) < 13, cells  # mm and z of a 0.3 mm, 10 sd move
    assert page.locator("#excluded tbody th").all_inner_texts() == [name[FLAGGED]]
    assert "3 of 305 sensors moved" in page.locator("#compare-summary").inner_text()
    for figure in [_figure_contents(page, img) for img in page.locator("#compare-plots img").element_handles()]:
        assert figure["width"] > 500 and figure["markers"] and all(n >= 300 for n in figure["markers"]), figure
        assert figure["colorbars"] and all(c["ticks"] >= 3 for c in figure["colorbars"]), figure
    _no_sideways_scroll(page, 390)
    page.screenshot(path=artifacts / "compare-390px.png", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 900})

    # A session uploaded for real, 31 recordings by one technician: one row, across the audit's pages.
    session = _session_dir(tmp_path, f"web-uploads-{os.getpid()}", seed=5)
    with server.client(tokens["technician"]) as tech:
        upload_all(tech, register(tech, session), session)
    page.goto(f"{server.url}/devices/web-uploads-{os.getpid()}")
    page.wait_for_selector("#audit tbody tr")
    technician = f"web-technician-{os.getpid()}"
    assert page.locator("#audit tbody tr").first.locator("td").nth(2).inner_text() == f"30 recordings by {technician}"
    page.get_by_role("button", name="Show older records").click()
    page.wait_for_selector("#audit tbody tr:has-text('session.registered')")
    rows = page.locator("#audit tbody tr").all_inner_texts()
    assert f"31 recordings by {technician}" in rows[0] and sum("recordings by" in r for r in rows) == 1, rows
    assert page.locator("#audit-older").is_hidden()
