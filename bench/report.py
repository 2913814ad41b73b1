"""Rendering a 306-channel calibration report: the four SVG figures with the tables, and the PDF.

Target (issue 8): the report of a 306-channel version renders in under 2 s.
Two versions are calibrated from simulated lock-in amplitudes (seeds 1 and
2), the second compared with the first as its previous active version; the
render cache is emptied before each repeat, so every figure is drawn anew.

    .venv/bin/python bench/report.py [--repeat 3] [--channels 306]
"""

from __future__ import annotations

import argparse
import asyncio
import time
from datetime import UTC, datetime

from megcal_core.calibrate import calibrate_amplitudes
from megcal_core.simulate import simulate_session
from service.calibrations.models import CalibrationVersion
from service.reports import plots, service

TARGET_SECONDS = 2.0


def _document(n_channels: int, seed: int):
    sim = simulate_session(n_channels, seed=seed)
    amplitudes, sigma = sim.noisy_amplitudes(seed)
    return sim.device, calibrate_amplitudes(sim.device, sim.calibrator, amplitudes, sigma, session_id=f"ses_{seed}").document


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--channels", type=int, default=306)
    args = parser.parse_args(argv)

    device, previous = _document(args.channels, 1)
    _, document = _document(args.channels, 2)
    row = CalibrationVersion(
        device_id=device.id, version=2, session_id=document.session, passed=document.passed,
        created_at=datetime.now(UTC), document=document.model_dump_json().encode(),
    )
    subject = service.Subject(device, row, document, "candidate", 1, previous)

    print(f"{args.channels} channels, {len(document.coils)} coils; best of {args.repeat}, cache emptied each time")
    print(f"{'what':<36}{'seconds':>10}")
    svg_times, pdf_times = [], []
    for _ in range(args.repeat):
        service.cache.clear()
        start = time.perf_counter()
        service.report(subject)
        sizes = [len(asyncio.run(service.plot_svg(subject, name))) for name in plots.PLOTS]
        svg_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        pdf_size = len(asyncio.run(service.report_pdf(subject)))
        pdf_times.append(time.perf_counter() - start)
    svg_best, pdf_best = min(svg_times), min(pdf_times)
    print(f"{'report: tables + ' + str(len(sizes)) + ' SVG figures':<36}{svg_best:>10.3f}   ({sum(sizes) / 1e3:.0f} kB)")
    print(f"{'report as one PDF':<36}{pdf_best:>10.3f}   ({pdf_size / 1e3:.0f} kB)")
    verdict = "within" if svg_best < TARGET_SECONDS else "OVER"
    print(f"target {TARGET_SECONDS:.1f} s for the report: {verdict}")
    return 0 if svg_best < TARGET_SECONDS else 1


if __name__ == "__main__":
    raise SystemExit(main())
