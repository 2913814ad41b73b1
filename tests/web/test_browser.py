"""The web pages end to end, in a real browser, against the real service and its workers.

One cooldown is calibrated over the API (it becomes version 1), the next is
uploaded through the upload page (version 2, compared with version 1 in its
report), then an admin rolls back to version 1 with a reason and finds it in
the audit list. The `page` fixture fails the test on any console or page
error; sign-in, upload and the rollback are driven with the keyboard.
"""

from __future__ import annotations

import os
import re
from itertools import count
from pathlib import Path
from xml.etree import ElementTree

import pytest
from http_helpers import cooldown

from megcal_core.contract import Device, Session
from megcal_core.io import write_json
from megcal_core.simulate import simulate_session, write_simulated

N_SENSORS = 40
N_PLOTS = 4  # displacement, orientation, gain, uncertainty
_ids = count()


def _session_dir(root: Path, device_id: str, seed: int) -> Path:
    sim = simulate_session(n_sensors=N_SENSORS, duration=1.0, seed=seed)
    path = write_simulated(root / f"seed-{seed}", sim)
    write_json(path / "device.json", Device.model_validate(sim.device.model_dump() | {"id": device_id}))
    write_json(path / "session.json", Session.model_validate(sim.session.model_dump() | {"device": device_id}))
    return path


def _focused(page) -> str:
    return page.evaluate("document.activeElement && document.activeElement.id")


def sign_in(page, server, token: str, path: str = "/devices") -> None:
    """Sign in with the keyboard alone: the token field has the focus, Tab reaches the button, Enter submits."""
    page.goto(f"{server.url}{path}")
    page.wait_for_url(f"**/?next=*")  # a page without a token sends the user to sign in, and back after
    # autofocus lands once the page has loaded: wait for it (a timeout fails the test)
    page.wait_for_function("document.activeElement && document.activeElement.id === 'token'", timeout=5_000)
    page.keyboard.type(token)
    page.keyboard.press("Tab")
    assert _focused(page) == "signin-submit"
    page.keyboard.press("Enter")
    page.wait_for_url(f"{server.url}{path}")
    page.locator("#whoami").wait_for(state="visible")


def sign_out(page) -> None:
    page.get_by_role("button", name="Sign out").click()
    page.wait_for_selector("#signin-form")


SVG = "{http://www.w3.org/2000/svg}"


def _figure_contents(page, img) -> dict:
    """What the figure an <img> shows holds: its SVG (the page's own blob) read back and counted."""
    text = page.evaluate("async (img) => (await fetch(img.src)).text()", img)
    root = ElementTree.fromstring(text)
    groups = {g.get("id", ""): g for g in root.iter(f"{SVG}g")}
    return {
        "name": img.get_attribute("data-plot"),
        "width": img.evaluate("img => img.naturalWidth"),
        "markers": [len(list(g.iter(f"{SVG}use"))) for gid, g in groups.items() if gid.endswith("-sensors")],
        "colorbars": [
            {"images": len(list(g.iter(f"{SVG}image"))), "ticks": len(list(g.iter(f"{SVG}text")))}
            for gid, g in groups.items() if gid.startswith("colorbar-")
        ],
        "axis_labels": sum("(mm)" in "".join(t.itertext()) for t in root.iter(f"{SVG}text")),
    }


@pytest.mark.timeout(180)
def test_upload_report_and_roll_back_in_a_browser(page, server, tokens, tmp_path, artifacts):
    device_id = f"web-helmet-{os.getpid()}-{next(_ids)}"
    with server.client(tokens["technician"]) as tech:
        first = cooldown(tech, _session_dir(tmp_path, device_id, seed=3))
    assert first["calibration"] == {"device": device_id, "version": 1}
    session = _session_dir(tmp_path, device_id, seed=1)

    # A technician signs in, and is offered the upload.
    sign_in(page, server, tokens["technician"], "/upload")
    assert page.locator("#who-role").inner_text() == "technician"
    assert page.get_by_role("link", name="Upload a cooldown").is_visible()

    # Upload the session directory's files through the page.
    files = sorted(session.iterdir())
    page.set_input_files("#files", [str(f) for f in files])
    coils = sorted(session.glob("coil_*.npy"))
    assert page.locator("#file-list progress").count() == len(coils) == 31
    assert "ignored" in page.locator("#file-list").inner_text()  # truth.json is not part of the contract
    page.focus("#activate")
    page.keyboard.press("Tab")
    assert _focused(page) == "upload-submit"
    page.keyboard.press("Enter")
    page.wait_for_selector("#job[data-status=succeeded]", timeout=90_000)
    bars = page.eval_on_selector_all("#file-list progress", "bars => bars.map(b => [b.value, b.dataset.done])")
    assert bars == [[1, "true"]] * len(coils)
    assert page.locator("#job-progress").evaluate("p => p.value") == 1
    assert page.locator("#job-stages li.done").count() >= 4  # queued, lock-in, init, solve, gates all passed
    # The page ends with the outcome, in view, and the stage chip agrees with it.
    outcome = page.locator("#job-outcome")
    assert outcome.is_visible() and outcome.get_attribute("data-status") == "active"
    assert outcome.inner_text().startswith("active Version 2 is active: every quality gate passed")
    assert page.locator("#job-stages li[aria-current]").inner_text() == "done"
    top, bottom, height = outcome.evaluate("o => [o.getBoundingClientRect().top, o.getBoundingClientRect().bottom, innerHeight]")
    assert 0 <= top and bottom <= height, (top, bottom, height)
    page.get_by_role("link", name="Open the report of version 2").click()

    # The report: tables, and four figures that hold data.
    page.wait_for_url(f"**/devices/{device_id}/calibrations/2")
    page.locator("#plots img[data-loaded=true]").nth(N_PLOTS - 1).wait_for(timeout=30_000)
    assert page.locator("#plots img").count() == N_PLOTS
    assert "compared with version 1" in page.locator("#report-context").inner_text()
    assert page.locator("#worst tbody tr").count() == 10
    assert page.locator("#gates tbody tr").count() >= 1
    assert page.locator("#fit tbody").inner_text().count("\n") >= 5
    # Units: sd in micrometres (tens of them here, not "0.01"), gates and residual with their units, no snake_case.
    headers = page.locator("#worst thead th").all_inner_texts()
    sd = [float(t) for t in page.locator("#worst tbody tr td:nth-child(6)").all_inner_texts()]
    assert headers[5] == "Position sd (\u00b5m)" and all(1 < v < 1000 for v in sd), (headers, sd)
    gate_labels = page.locator("#gates tbody th").all_inner_texts()
    assert gate_labels and not [g for g in gate_labels if "_" in g], gate_labels
    assert page.locator("#gates tbody tr", has_text="Largest displacement").locator("td").nth(0).inner_text().endswith("m")
    assert re.fullmatch(r"[\d.]+ [fpn]T", page.locator("#fit tbody tr", has_text="Residual RMS").locator("td").inner_text())
    assert " UTC" in page.locator("#report-context").inner_text()
    assert page.locator("#report-context a", has_text="version 1").get_attribute("href") == f"/devices/{device_id}/calibrations/1"
    figures = [_figure_contents(page, img) for img in page.locator("#plots img").element_handles()]
    assert [f["name"] for f in figures] == ["displacement", "orientation", "gain", "uncertainty"]
    for figure in figures:
        assert figure["width"] > 500, figure
        # every row of every figure draws all 40 sensors on both helmet views, with a colour bar and its ticks
        assert figure["markers"] and all(n >= N_SENSORS for n in figure["markers"]), figure
        assert len(figure["colorbars"]) == len(figure["markers"]) // 2, figure
        assert all(c["images"] == 1 and c["ticks"] >= 3 for c in figure["colorbars"]), figure
        assert figure["axis_labels"] >= 4, figure
    with page.expect_download() as download:
        page.get_by_role("button", name="Download the report as PDF").click()
    pdf = Path(download.value.path()).read_bytes()
    assert pdf.startswith(b"%PDF") and len(pdf) > 20_000
    assert download.value.suggested_filename == f"megcal-{device_id}-v2.pdf"
    page.screenshot(path=artifacts / "report.png", full_page=True)

    # On a phone (390 px wide) the report does not scroll sideways: wide tables scroll inside themselves.
    page.set_viewport_size({"width": 390, "height": 844})
    page.reload()
    page.locator("#plots img[data-loaded=true]").nth(N_PLOTS - 1).wait_for(timeout=30_000)
    assert page.evaluate("document.documentElement.scrollWidth") <= 390
    page.screenshot(path=artifacts / "report-390px.png", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 900})

    # A version that does not exist: the error alone, no empty tables and no PDF button.
    page.goto(f"{server.url}/devices/{device_id}/calibrations/99")
    page.locator("#error").wait_for(state="visible")
    assert "99" in page.locator("#error").inner_text()
    assert not page.locator("#download-pdf").is_visible() and not page.locator("#worst").is_visible()
    page.problems[:] = [p for p in page.problems if "404" not in p]  # the browser logs the refused fetch

    # A technician is not offered activation.
    page.goto(f"{server.url}/devices/{device_id}")
    page.wait_for_selector("#audit tbody tr")
    assert page.locator("button[data-activate]").count() == 0
    sign_out(page)

    # An admin rolls back to version 1, with a reason, using the keyboard, while the trend is still
    # loading: held here, the page once attached the button's handler only after it (and under load,
    # an Enter on the button did nothing)
    held = []
    page.route("**/trend", held.append)
    sign_in(page, server, tokens["admin"], f"/devices/{device_id}")
    page.wait_for_selector("#audit tbody tr")
    rollback = page.get_by_role("button", name="Roll back to version 1")
    rollback.focus()
    page.keyboard.press("Enter")
    dialog = page.locator("#activate-dialog")
    dialog.wait_for(state="visible")
    assert held, "the trend request was not held"
    for route in held:
        route.continue_()
    page.unroute("**/trend")
    assert _focused(page) == "activate-reason"
    page.keyboard.press("Tab")
    assert _focused(page) == "activate-submit"
    page.keyboard.press("Enter")  # no reason: the form refuses to submit
    assert dialog.is_visible()
    reason = f"v2 moved the frontal sensors; back to v1 ({next(_ids)})"
    page.focus("#activate-reason")
    page.keyboard.type(reason)
    page.keyboard.press("Tab")
    page.keyboard.press("Enter")
    page.wait_for_selector(f"#audit tbody tr:has-text('{reason}')")
    entry = page.locator("#audit tbody tr", has_text=reason).first.locator("td").all_inner_texts()
    assert entry[1:] == [f"web-admin-{os.getpid()}", "calibration.activated", "1", reason]
    assert "version 1 is active" in page.locator("#device-summary").inner_text()
    version_1 = page.locator("#timeline li.version", has_text="Version 1")
    assert "active" in version_1.locator(".badge").inner_text() and reason in version_1.inner_text()
    assert "Not activated automatically" not in page.locator("#timeline").inner_text() or "needs review" in page.locator("#timeline").inner_text()
    assert "last calibrated cooldown 20" in page.locator("#device-summary").inner_text()
    assert page.get_by_role("button", name="Activate version 2").is_visible()
    page.screenshot(path=artifacts / "device.png", full_page=True)

    # The devices page lists it with its active version and last cooldown.
    page.get_by_role("link", name="Devices").click()
    row = page.locator("#devices tbody tr", has_text=device_id)
    row.wait_for()
    cells = row.locator("td").all_inner_texts()
    assert cells[1:3] == [str(N_SENSORS), "v1"] and cells[3].startswith("20") and cells[4] == "v2"
    page.screenshot(path=artifacts / "devices.png", full_page=True)
