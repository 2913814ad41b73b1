"""Two requirements of issue 8 the main browser test leaves out, in a real browser.

- The devices page marks a device whose newest version is `needs_review` with a
  badge (and a device whose newest version passed, with none).
- The upload page takes a session directory's files dropped onto its drop zone:
  a real `drop` event carrying a DataTransfer of File objects, not the file input.

The `page` fixture fails the test on any console or page error.
"""

from __future__ import annotations

import base64
import os
from itertools import count
from pathlib import Path

import pytest
from http_helpers import cooldown
from test_browser import sign_in

from megcal_core.contract import Device, Session
from megcal_core.io import write_json
from megcal_core.simulate import Faults, simulate_session, write_simulated

N_SENSORS = 40
_ids = count()

# Build File objects from the bytes the test passes, put them in a DataTransfer,
# and drop it on the zone: dragenter/dragover first, as a real drag does.
DROP = """
(zone, files) => {
  const transfer = new DataTransfer();
  for (const f of files) {
    const raw = atob(f.data);
    const bytes = new Uint8Array(raw.length);
    for (let i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
    transfer.items.add(new File([bytes], f.name, { type: f.type }));
  }
  const init = { bubbles: true, cancelable: true, dataTransfer: transfer };
  zone.dispatchEvent(new DragEvent("dragenter", init));
  zone.dispatchEvent(new DragEvent("dragover", init));
  const over = zone.classList.contains("over");
  const drop = new DragEvent("drop", init);
  const delivered = zone.dispatchEvent(drop);
  return { over, handled: !delivered && drop.defaultPrevented, n: transfer.files.length };
}
"""


def _session_dir(root: Path, device_id: str, seed: int, faults: Faults | None = None) -> Path:
    sim = simulate_session(n_sensors=N_SENSORS, duration=1.0, seed=seed, faults=faults)
    path = write_simulated(root / device_id, sim)
    write_json(path / "device.json", Device.model_validate(sim.device.model_dump() | {"id": device_id}))
    write_json(path / "session.json", Session.model_validate(sim.session.model_dump() | {"device": device_id}))
    return path


def _row(page, device_id: str):
    return page.locator("#devices tbody tr").filter(has=page.get_by_role("link", name=device_id, exact=True))


@pytest.mark.timeout(120)
def test_needs_review_badge_and_dropped_upload(page, server, tokens, tmp_path, artifacts):
    run = f"{os.getpid()}-{next(_ids)}"
    flawed_id, passing_id = f"review-helmet-{run}", f"dropped-helmet-{run}"

    # A cooldown whose 16 flat channels fail a quality gate, calibrated over the API.
    flawed = _session_dir(tmp_path, flawed_id, seed=1, faults=Faults(flat_channels=tuple(range(16))))
    with server.client(tokens["technician"]) as tech:
        job = cooldown(tech, flawed)
        assert job["calibration"] == {"device": flawed_id, "version": 1}
        overview = {d["id"]: d for d in tech.get("/v1/reports/devices").json()["items"]}
    assert overview[flawed_id]["newest_status"] == "needs_review", overview[flawed_id]
    assert overview[flawed_id]["active_version"] is None

    # A passing cooldown of another device, dropped onto the upload page's drop zone.
    passing = _session_dir(tmp_path, passing_id, seed=1)
    sign_in(page, server, tokens["technician"], "/upload")
    files = sorted(passing.iterdir())
    payload = [
        {"name": f.name, "type": "application/json" if f.suffix == ".json" else "application/octet-stream",
         "data": base64.b64encode(f.read_bytes()).decode()}
        for f in files
    ]
    assert page.locator("#file-list").is_hidden()
    dropped = page.locator("#drop-zone").evaluate(DROP, payload)
    assert dropped == {"over": True, "handled": True, "n": len(files)}
    coils = sorted(passing.glob("coil_*.npy"))
    assert page.locator("#file-list progress").count() == len(coils) == 31
    assert page.locator("#file-list tbody th").all_inner_texts().count("device.json") == 1
    assert page.locator("#drop-zone").evaluate("z => z.classList.contains('over')") is False
    assert page.locator("#status").inner_text() == f"{len(files)} file(s) chosen."
    page.get_by_role("button", name="Upload and calibrate").click()
    page.wait_for_selector("#job[data-status=succeeded]", timeout=60_000)
    bars = page.eval_on_selector_all("#file-list progress", "bars => bars.map(b => [b.value, b.dataset.done])")
    assert bars == [[1, "true"]] * len(coils)
    assert page.get_by_role("link", name="Open the report of version 1").is_visible()

    # The devices page: a badge on the device that needs review, none on the one that passed.
    page.get_by_role("link", name="Devices").click()
    flawed_row, passing_row = _row(page, flawed_id), _row(page, passing_id)
    flawed_row.wait_for()
    passing_row.wait_for()
    cells = flawed_row.locator("td").all_inner_texts()
    assert cells[1:3] == [str(N_SENSORS), "none"] and cells[4].startswith("v1"), cells
    badge = flawed_row.locator("td").last.locator(".badge")
    assert badge.count() == 1
    assert badge.is_visible() and badge.inner_text() == "needs review"
    assert "badge-needs_review" in badge.get_attribute("class")
    look = badge.evaluate(
        """b => { const s = getComputedStyle(b), r = b.getBoundingClientRect();
                  return { color: s.color, background: s.backgroundColor, size: parseFloat(s.fontSize),
                           width: r.width, height: r.height, clipped: b.scrollWidth > b.clientWidth + 1 }; }"""
    )
    assert look["color"] != look["background"] and look["size"] >= 11, look
    assert look["width"] > 40 and look["height"] >= look["size"] and not look["clipped"], look
    assert passing_row.locator(".badge").count() == 0
    assert passing_row.locator("td").all_inner_texts()[2:5:2] == ["v1", "v1"]
    page.screenshot(path=artifacts / "devices-review.png", full_page=True)
