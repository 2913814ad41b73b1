"""From the last recording's upload answer to the new active version, for a 306 x 31 x 10 s session, step by step.

Target (issue 18): the time from the answer to the last recording's upload
to ``GET .../calibrations/active`` returning the new version is at most
1.0 s. A real ``megcal serve`` with one worker; a first cooldown (1 s per
coil) makes the device's first version, then the measured one uploads its
31 recordings (float32), asks to calibrate and polls the active version
every 5 ms. The breakdown comes from the worker's timeline of the job (its
log): when it claimed the job, when the warm solver accepted it, when each
stage of the engine began, when the result came back and was stored; and
the solve alone (initialisation, fit and gates) beside the whole. The
solver's CPU time per step is printed too: on a machine others share, the
wall times of a solver at niceness 10 follow their load.

With ``--blocks 1`` the measured session is one 10 s recording driving all
31 coils at once at the frequencies ``megcal plan-drive`` proposes.

    .venv/bin/python bench/latency.py [--duration 10] [--sensors 306] [--blocks 1]
"""

from __future__ import annotations

import argparse
import io
import json
import re
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from service_harness import register_session, start_service

from megcal_core.plan import plan_drive
from megcal_core.simulate import simulate_session

TARGET_SECONDS = 1.0


def _upload(tech: httpx.Client, sim) -> tuple[str, float]:
    """Register and upload a session; its id and the wall time of the last upload's answer."""
    session_id = register_session(tech, sim.device, sim.calibrator, sim.session)
    for k in range(len(sim.design)):  # one recording per block (coil by coil: per coil)
        buffer = io.BytesIO()
        np.save(buffer, sim.recording(k, np.float32), allow_pickle=False)
        tech.put(f"/v1/sessions/{session_id}/recordings/{k}", content=buffer.getvalue()).raise_for_status()
    return session_id, time.time()


def _wait_for_version(pipeline: httpx.Client, device: str, version: int, timeout: float = 300) -> float:
    """Poll the active version until it is ``version``; the wall time it first was."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = pipeline.get(f"/v1/devices/{device}/calibrations/active")
        if r.status_code == 200 and r.json()["version"] == version:
            return time.time()
        time.sleep(0.005)
    raise RuntimeError(f"version {version} of {device} was not active after {timeout} s")


def _timeline(log: Path, job: str) -> dict[str, float]:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        found = re.search(rf"job {job}: timeline (\{{.*\}})", log.read_text())
        if found:
            return json.loads(found.group(1))
        time.sleep(0.05)
    raise RuntimeError(f"no timeline of job {job} in {log}")


def _cooldown(tech: httpx.Client, pipeline: httpx.Client, sim, version: int) -> tuple[dict[str, float], str]:
    session_id, uploaded = _upload(tech, sim)
    r = tech.post(f"/v1/sessions/{session_id}/calibrate")
    r.raise_for_status()
    marks = {"upload answered": uploaded, "calibrate answered": time.time()}
    marks["activation visible"] = _wait_for_version(pipeline, sim.device.id, version)
    return marks, r.json()["job"]


def _print(marks: dict[str, float], timeline: dict) -> None:
    """The steps in order; beside the wall times, the solver's CPU time from the previous solver step to this one."""
    cpu = timeline.pop("solver cpu")
    steps = sorted({**marks, **timeline}.items(), key=lambda item: item[1])
    start = marks["upload answered"]
    print("| step | at (s after the last upload's answer) | since the previous step (s) | solver CPU since (s) |")
    print("|---|---|---|---|")
    previous, previous_cpu = start, None
    for name, at in steps:
        spent = "" if name not in cpu or previous_cpu is None else f"{cpu[name] - previous_cpu:.3f}"
        previous_cpu = cpu.get(name, previous_cpu)
        print(f"| {name} | {at - start:.3f} | {at - previous:.3f} | {spent} |")
        previous = at
    total = marks["activation visible"] - start
    solve = timeline["result"] - timeline.get("init", timeline["result"])
    print(f"\nlast upload answered -> new version active: {total:.2f} s (target <= {TARGET_SECONDS} s: "
          f"{'met' if total <= TARGET_SECONDS else 'NOT met'}); the solve alone (init to result): {solve:.2f} s; "
          f"the lock-in: {timeline.get('init', 0) - timeline.get('lock-in', timeline.get('init', 0)):.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="s of drive per coil")
    parser.add_argument("--sensors", type=int, default=306)
    parser.add_argument("--blocks", type=int, default=0,
                        help="drive the 31 coils in this many blocks as plan-drive proposes (default 0: coil by coil)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="megcal-bench-latency-") as tmp:
        service = start_service(Path(tmp), workers="1")
        try:
            with service.client(timeout=120) as tech, service.client("pipeline", timeout=120) as pipeline:
                _cooldown(tech, pipeline, simulate_session(args.sensors, seed=1, duration=1.0), version=1)
                blocks = plan_drive(31, 1000.0, args.duration, n_blocks=args.blocks) if args.blocks else None
                sim = simulate_session(args.sensors, seed=1, duration=args.duration, blocks=blocks)
                marks, job = _cooldown(tech, pipeline, sim, version=2)
            _print(marks, _timeline(Path(tmp) / "serve.log", job))
        finally:
            service.stop()


if __name__ == "__main__":
    main()
