"""FIF fuzzing of the upload path: thousands of seeded mutants through a real `megcal serve`.

Each mutant (``tests/service/fif_mutations.py``: flipped bytes, a tag's
kind, type, size or next set to a value a reader must distrust, the file
cut short, a slice repeated) is PUT as one coil's recording. Targets
(issue 17): 0 responses of 5xx, 0 hangs (no response slower than the
cage's limit plus a margin), the server's resident memory bounded, no
spool left behind. Loopback only, one client.

    .venv/bin/python bench/fuzz_fif.py [--count 3000] [--seed 17]
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from service_harness import peak_rss_bytes, register_session, start_service

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "service"))
from fif_mutations import fif_bytes, mutants  # noqa: E402

from megcal_core.simulate import simulate_session  # noqa: E402

PARSE_SECONDS = 5.0  # MEGCAL_FIF_PARSE_SECONDS of the server under test
HANG_SECONDS = PARSE_SECONDS + 10.0  # slower than this is a hang


def _rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc status")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=17)
    args = parser.parse_args()
    sim = simulate_session(12, seed=1, duration=1.0)
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "data"
        data_dir.mkdir()
        service = start_service(data_dir, workers="0", fif_parse_seconds=str(PARSE_SECONDS), max_upload_bytes="2000000")
        try:
            with service.client(timeout=HANG_SECONDS + 30) as client:
                session_id = register_session(client, sim.device, sim.calibrator, sim.session)
                names = [c.name for c in sim.device.channels]
                good = fif_bytes(sim.recording(0), names, sim.session.sfreq, Path(tmp) / "good_raw.fif")
                rss_before = _rss(service.process.pid)
                statuses, slowest, server_errors, hangs = collections.Counter(), 0.0, [], []
                start = time.monotonic()
                for description, data in mutants(good, args.seed, args.count):
                    t0 = time.monotonic()
                    r = client.put(f"/v1/sessions/{session_id}/recordings/0", content=data)
                    elapsed = time.monotonic() - t0
                    slowest = max(slowest, elapsed)
                    statuses[r.status_code] += 1
                    if r.status_code >= 500:
                        server_errors.append((description, r.text[:200]))
                    if elapsed > HANG_SECONDS:
                        hangs.append((description, elapsed))
                total = time.monotonic() - start
                rss_after, rss_peak = _rss(service.process.pid), peak_rss_bytes(service.process.pid)
                spools = list((data_dir / "tmp").glob("fif-*"))
        finally:
            service.stop()
    print(f"mutants            {args.count} (seed {args.seed}), {total:.1f} s, {total / args.count * 1000:.0f} ms each")
    print(f"statuses           {dict(sorted(statuses.items()))}")
    print(f"5xx                {len(server_errors)}")
    print(f"hangs (> {HANG_SECONDS:g} s)    {len(hangs)}; slowest response {slowest:.2f} s")
    print(f"server RSS         {rss_before / 2**20:.0f} MB before, {rss_after / 2**20:.0f} MB after, peak {rss_peak / 2**20:.0f} MB")
    print(f"spools left        {len(spools)}")
    for description, text in server_errors[:10]:
        print(f"  5xx: {description}: {text}")
    return 1 if server_errors or hangs or spools else 0


if __name__ == "__main__":
    raise SystemExit(main())
