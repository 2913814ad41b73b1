"""The upload page with a multiplexed session (issue 12), in a real browser against the real service.

The page reads session.json and offers one file input per block, labelled
with its coils and frequencies; the directory's block_<b>.npy files fill
their blocks by name, and a file named otherwise is picked through its
block's input. The `page` fixture fails the test on any console or page error.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from test_browser import sign_in

from megcal_core.contract import Block, Device, Session
from megcal_core.io import write_json
from megcal_core.simulate import simulate_session, write_simulated

N_SENSORS, N_COILS, N_BLOCKS = 40, 31, 4
FREQUENCIES = [17.0, 23.0, 29.0, 35.0, 41.0, 67.0, 73.0, 79.0]  # 6 Hz apart: a 1 s block resolves them


def _block_dir(root, device_id: str):
    groups = np.array_split(np.arange(N_COILS), N_BLOCKS)
    blocks = [Block(coils=g.tolist(), frequencies=FREQUENCIES[: len(g)]) for g in groups]
    sim = simulate_session(N_SENSORS, seed=1, duration=1.0, blocks=blocks)
    path = write_simulated(root / "blocks", sim)
    write_json(path / "device.json", Device.model_validate(sim.device.model_dump() | {"id": device_id}))
    write_json(path / "session.json", Session.model_validate(sim.session.model_dump() | {"device": device_id}))
    return path


@pytest.mark.timeout(180)
def test_the_upload_page_takes_one_file_per_block(page, server, tokens, tmp_path, artifacts):
    device_id = f"web-blocks-{os.getpid()}"
    session = _block_dir(tmp_path, device_id)
    renamed = (session / "block_2.npy").rename(tmp_path / "third block, recorded.npy")

    sign_in(page, server, tokens["technician"], "/upload")
    page.set_input_files("#files", [str(f) for f in sorted(session.iterdir())])
    page.locator("#design").wait_for(state="visible")
    rows = page.locator("#design tbody tr")
    assert rows.count() == N_BLOCKS
    assert page.locator("#design-caption").inner_text() == "4 block(s), each one recording driving its coils at once"
    # each input is labelled with its block's coils and frequencies (Hz)
    assert page.get_by_label("Block 3: coil(s) 24, 25, 26, 27, 28, 29, 30 at 17, 23, 29, 35, 41, 67, 73 Hz").count() == 1
    assert page.locator("label[for=block-file-0]").inner_text() == (
        "Block 0: coil(s) 0, 1, 2, 3, 4, 5, 6, 7 at 17, 23, 29, 35, 41, 67, 73, 79 Hz"
    )
    assert page.locator("#design [data-chosen]").all_inner_texts() == ["block_0.npy", "block_1.npy", "none yet", "block_3.npy"]

    # Without block 2's file the page refuses before it registers anything.
    page.get_by_role("button", name="Upload and calibrate").click()
    page.locator("#error").wait_for(state="visible")
    assert "recordings missing for block(s) 2" in page.locator("#error").inner_text()
    with server.client(tokens["technician"]) as tech:
        assert tech.get(f"/v1/devices/{device_id}").status_code == 404

    # Pick block 2's file through its own input, then upload and calibrate.
    page.set_input_files("#block-file-2", str(renamed))
    assert page.locator("#design [data-chosen='2']").inner_text() == renamed.name
    assert page.locator("#file-list progress[data-block]").count() == N_BLOCKS
    page.screenshot(path=artifacts / "upload-blocks.png", full_page=True)
    page.get_by_role("button", name="Upload and calibrate").click()
    page.wait_for_selector("#job[data-status=succeeded]", timeout=90_000)
    bars = page.eval_on_selector_all("#file-list progress", "bars => bars.map(b => [b.dataset.block, b.value, b.dataset.done])")
    assert bars == [[str(b), 1, "true"] for b in range(N_BLOCKS)]
    assert page.locator("#job-outcome").get_attribute("data-status") == "active"
    with server.client(tokens["technician"]) as tech:
        session_id = tech.get(f"/v1/devices/{device_id}/calibrations/1").json()["session"]
        blocks = tech.get(f"/v1/sessions/{session_id}").json()["blocks"]
    assert all(b["state"] == "received" for b in blocks) and blocks[2]["n_times"] == 1000

    # The report says how the session was driven.
    page.get_by_role("link", name="Open the report of version 1").click()
    page.wait_for_url(f"**/devices/{device_id}/calibrations/1")
    driven = page.locator("#report-driven")
    driven.wait_for(state="visible")
    assert driven.inner_text().startswith("Driven in 4 block(s) of coils driven at once, 31 coils each at its own frequency:")
    assert "block 2 drives coil(s) 16, 17, 18, 19, 20, 21, 22, 23 at 17, 23, 29, 35, 41, 67, 73, 79 Hz (phases given)" in driven.inner_text()
    page.screenshot(path=artifacts / "upload-blocks-report.png", full_page=True)
