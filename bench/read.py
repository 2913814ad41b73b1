"""Reading the active geometry of a 306-channel device: requests/s at 32 clients, and p99 during a solve.

Targets (issue 3): at least 1,000 requests/s at 32 concurrent clients on a
2-core machine, and the API still answering under 100 ms while a calibration
runs. The clients are asyncio connections speaking plain HTTP/1.1 with
keep-alive, so that the load generator takes as little of the two cores as
it can; every response is read in full and its status checked. Loopback only,
bounded in time.

    .venv/bin/python bench/read.py [--seconds 10] [--clients 32]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import tempfile
import time
from pathlib import Path

import numpy as np
from service_harness import register_session, start_service

from megcal_core.simulate import simulate_session


async def _client(host: str, port: int, request: bytes, stop_at: float, latencies: list[float], statuses: dict) -> None:
    reader, writer = await asyncio.open_connection(host, port)
    try:
        while time.monotonic() < stop_at:
            started = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head[9:12])
            length = 0
            for line in head.split(b"\r\n"):
                if line.lower().startswith(b"content-length:"):
                    length = int(line.split(b":")[1])
            await reader.readexactly(length)
            latencies.append(time.perf_counter() - started)
            statuses[status] = statuses.get(status, 0) + 1
    finally:
        writer.close()


async def _load(url: str, path: str, token: str, clients: int, seconds: float, extra: str = "") -> tuple[list[float], dict]:
    host, port = url.removeprefix("http://").split(":")
    request = (
        f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {token}\r\n{extra}\r\n"
    ).encode()
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    stop_at = time.monotonic() + seconds
    await asyncio.gather(*(_client(host, int(port), request, stop_at, latencies, statuses) for _ in range(clients)))
    return latencies, statuses


def _report(label: str, latencies: list[float], statuses: dict, seconds: float) -> None:
    ordered = sorted(latencies)
    p50, p99 = ordered[len(ordered) // 2], ordered[int(len(ordered) * 0.99)]
    print(
        f"{label:<34} {len(latencies) / seconds:8.0f} req/s   p50 {p50 * 1e3:6.1f} ms   "
        f"p99 {p99 * 1e3:6.1f} ms   max {max(latencies) * 1e3:6.1f} ms   statuses {statuses}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--clients", type=int, default=32)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="megcal-bench-read-") as tmp:
        service = start_service(Path(tmp), workers="1")
        try:
            sim = simulate_session(306, seed=1, duration=10.0)
            device = sim.device.id
            with service.client(timeout=120) as tech:
                for cooldown in range(2):  # the second one is the solve that runs under load below
                    session_id = register_session(tech, sim.device, sim.calibrator, sim.session)
                    for k in range(len(sim.calibrator.coils)):
                        buffer = io.BytesIO()
                        np.save(buffer, sim.recording(k, np.float32), allow_pickle=False)
                        tech.put(f"/v1/sessions/{session_id}/recordings/{k}", content=buffer.getvalue()).raise_for_status()
                    if cooldown == 0:
                        job = tech.post(f"/v1/sessions/{session_id}/calibrate").json()["job"]
                        while tech.get(f"/v1/jobs/{job}").json()["status"] in ("queued", "running"):
                            time.sleep(0.2)
                active = tech.get(f"/v1/devices/{device}/calibrations/active")
                active.raise_for_status()
                print(f"active geometry of {device}: {len(active.content)} bytes, ETag {active.headers['etag']}")
                path = f"/v1/devices/{device}/calibrations/active"
                token = service.tokens["pipeline"]

                _report(f"GET active, {args.clients} clients", *asyncio.run(
                    _load(service.url, path, token, args.clients, args.seconds)), args.seconds)
                _report(f"GET active 304, {args.clients} clients", *asyncio.run(
                    _load(service.url, path, token, args.clients, args.seconds,
                          f"If-None-Match: {active.headers['etag']}\r\n")), args.seconds)

                # Under load while the worker solves: slices of 0.5 s, kept only while the job runs.
                job = tech.post(f"/v1/sessions/{session_id}/calibrate").json()["job"]
                while tech.get(f"/v1/jobs/{job}").json()["status"] == "queued":
                    time.sleep(0.05)
                latencies, statuses, loaded = [], {}, 0.0
                while tech.get(f"/v1/jobs/{job}").json()["status"] == "running" and loaded < 60:
                    more, counts = asyncio.run(_load(service.url, path, token, args.clients, 0.5))
                    latencies += more
                    statuses = {k: statuses.get(k, 0) + counts.get(k, 0) for k in statuses.keys() | counts.keys()}
                    loaded += 0.5
                final = tech.get(f"/v1/jobs/{job}").json()
                _report("GET active during a solve", latencies, statuses, loaded)
                print(f"(measured over {loaded:.1f} s while the job ran; it then {final['status']})")
        finally:
            service.stop()


if __name__ == "__main__":
    main()
