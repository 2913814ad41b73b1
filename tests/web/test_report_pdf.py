"""The report PDF read back with poppler's pdftotext: every table cell is on the page, whole, and nothing overlaps.

pdftotext drops characters outside the page, so a cell that ran off the
right edge loses its tail and is not found; ``-bbox`` gives each word's box,
so headers drawn over each other are caught as overlapping boxes.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from html import unescape
from itertools import combinations

import pytest
from http_helpers import cooldown
from test_browser import _session_dir

from service.reports.service import GATE_LABELS, SENSOR_COLUMNS

A4_WIDTH_PT = 595.0


def _pdftotext(pdf: bytes, tmp_path, *args: str) -> str:
    if shutil.which("pdftotext") is None:
        pytest.fail("pdftotext is missing: install Debian's poppler-utils (make test and .ci/run do, as root)")
    path = tmp_path / "report.pdf"
    path.write_bytes(pdf)
    return subprocess.run(["pdftotext", *args, str(path), "-"], capture_output=True, text=True, check=True, timeout=60).stdout


def _squash(text: str) -> str:
    return re.sub(r"\s+", "", text)


@pytest.mark.timeout(180)
def test_every_table_cell_of_the_pdf_is_on_the_page_and_nothing_overlaps(server, tokens, tmp_path):
    device = f"pdf-helmet-{os.getpid()}"
    with server.client(tokens["technician"]) as tech:
        cooldown(tech, _session_dir(tmp_path, device, seed=3))
        base = f"/v1/devices/{device}/calibrations/1"
        report, geometry = tech.get(f"{base}/report").json(), tech.get(base).json()
        pdf = tech.get(f"{base}/report.pdf").content
    # -raw keeps the drawing order, so a wrapped cell's lines stay together; the summary's tables flow
    # over as many pages as they need, each titled "Calibration report: ..." (continued), then "Flags: ..."
    text = [_squash(_pdftotext(pdf, tmp_path, "-raw", "-f", str(n), "-l", str(n))) for n in range(1, 5)]
    summary = [n for n, t in enumerate(text) if _squash("Calibration report:") in t]
    flags = next(n for n, t in enumerate(text) if _squash("Flags:") in t)
    assert summary == list(range(flags)), (summary, flags)  # the report's pages first, in one run
    page_1, page_2 = "".join(text[n] for n in summary), text[flags]
    cells = [geometry["frame"], report["session"], device, "UTC"]
    for gate in report["gates"]:
        cells += [gate["message"], GATE_LABELS[gate["name"]][0]]
    cells += [s["name"] for s in report["worst"]]
    cells += [c for c in SENSOR_COLUMNS if c != "from previous (mm)"]  # version 1: no previous column
    missing = [cell for cell in cells if _squash(cell) not in page_1]
    assert not missing, f"cells cut off or missing on the report's pages: {missing}"
    assert "frompreviou" not in page_1  # version 1: nothing to compare with
    for s in report["flagged_channels"][:45]:
        assert _squash(s["name"]) in page_2
    # Every word inside the page, and no two words of one line drawn over each other (0.5 pt of slack for
    # kerning; words of neighbouring lines are left alone: pdftotext boxes them by the font's full height).
    for n in [*summary, flags]:
        boxes = [tuple(float(v) for v in m.groups()[:4]) + (unescape(m.group(5)),) for m in re.finditer(
            r'<word xMin="([\d.]+)" yMin="([\d.]+)" xMax="([\d.]+)" yMax="([\d.]+)">(.*?)</word>',
            _pdftotext(pdf, tmp_path, "-bbox", "-f", str(n + 1), "-l", str(n + 1)))]
        assert len(boxes) > 5  # the page was read: at least its title and headings
        assert max(b[2] for b in boxes) <= A4_WIDTH_PT
        overlaps = [(a[4], b[4]) for a, b in combinations(boxes, 2)
                    if min(a[2], b[2]) - max(a[0], b[0]) > 0.5
                    and min(a[3], b[3]) - max(a[1], b[1]) > 0.5 * min(a[3] - a[1], b[3] - b[1])]
        assert not overlaps, f"words drawn over each other on page {n + 1}: {overlaps[:10]}"
