"""Reading the active geometry of a 306-channel device: megcal beside a bare endpoint, and p99 during a solve.

Targets (issue 18): ``GET .../calibrations/active`` at least 0.6x the
requests/s of a bare FastAPI endpoint serving the same bytes the same way
(bench/bare_endpoint.py), for the 200 and for the 304 (If-None-Match), with
p99 under 25 ms at 32 keep-alive clients; (issue 3) the API still answering
under 100 ms while a calibration runs. The side-by-side load is wrk (Debian's
``wrk``), 32 connections over ``--threads`` threads, megcal and bare
alternately so that the machine's load falls on both alike. The load during
a solve is asyncio connections speaking plain HTTP/1.1 with keep-alive,
every response read in full and its status checked. Loopback only, bounded
in time.

    .venv/bin/python bench/read.py [--seconds 10] [--clients 32] [--duration 10]
"""

from __future__ import annotations

import argparse
import asyncio
import io
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from service_harness import free_port, register_session, start_service, wait_until_up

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


# The acceptance figures of issue 18.
MIN_RATIO, MAX_P99_MS = 0.6, 25.0


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (every thread of it), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wrk(url: str, token: str, seconds: float, clients: int, threads: int, extra: dict[str, str],
         pid: int) -> tuple[float, float, float]:
    """wrk's requests/s and p99 (ms) for one URL, and the server's CPU ms per request; fails on any non-2xx/3xx."""
    headers = [f"--header=Authorization: Bearer {token}"] + [f"--header={k}: {v}" for k, v in extra.items()]
    cpu = _cpu_seconds(pid)
    out = subprocess.run(
        ["wrk", f"--threads={threads}", f"--connections={clients}", f"--duration={seconds:g}s", "--latency", *headers, url],
        check=True, capture_output=True, text=True,
    ).stdout
    if "Non-2xx or 3xx responses" in out:
        raise RuntimeError(f"wrk saw errors:\n{out}")
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    value, unit = re.search(r"99%\s+([\d.]+)(us|ms|s)", out).groups()
    requests = int(re.search(r"(\d+) requests in", out).group(1))
    return rate, float(value) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit], (_cpu_seconds(pid) - cpu) / requests * 1e3


def _side_by_side(megcal: tuple[str, int], bare: tuple[str, int], token: str, etag: str, args) -> None:
    """megcal and the bare endpoint (url, server pid), alternately, for the 200 and the 304; ratios against the target.

    Besides wrk's rate, each server's CPU time per request: on a machine
    others share, the rate follows their load, the CPU per request much less.
    """
    # The machine's load beside the figures: on a shared machine the rates follow it.
    print("load average (1, 5, 15 min) before: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    print(f"| request ({args.clients} clients, wrk) | megcal req/s | p99 | CPU/req | bare req/s | p99 | CPU/req "
          "| ratio req/s | ratio CPU/req (bare/megcal) | target |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for label, extra in (("200", {}), ("304 (If-None-Match)", {"If-None-Match": etag})):
        ours = _wrk(*megcal[:1], token, args.seconds, args.clients, args.threads, extra, megcal[1])
        theirs = _wrk(*bare[:1], token, args.seconds, args.clients, args.threads, extra, bare[1])
        ratio = ours[0] / theirs[0]
        met = ratio >= MIN_RATIO and ours[1] < MAX_P99_MS
        print(f"| {label} | {ours[0]:,.0f} | {ours[1]:.1f} ms | {ours[2]:.3f} ms | {theirs[0]:,.0f} | {theirs[1]:.1f} ms "
              f"| {theirs[2]:.3f} ms | {ratio:.2f} | {theirs[2] / ours[2]:.2f} "
              f"| >= {MIN_RATIO}x, p99 < {MAX_P99_MS:g} ms: {'met' if met else 'NOT met'} |")
    print("load average (1, 5, 15 min) after: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


def _start_bare(tmp: Path, body: bytes, etag: str) -> tuple[subprocess.Popen, int]:
    (tmp / "body.json").write_bytes(body)
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("bare_endpoint.py")), str(tmp / "body.json"), etag, str(port)]
    )
    wait_until_up(f"http://127.0.0.1:{port}/docs", process)
    return process, port


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1, help="wrk's threads")
    parser.add_argument("--duration", type=float, default=10.0, help="s of drive per coil (the solve under load)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="megcal-bench-read-") as tmp:
        service = start_service(Path(tmp), workers="1")
        try:
            sim = simulate_session(306, seed=1, duration=args.duration)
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

                bare, port = _start_bare(Path(tmp), active.content, active.headers["etag"])
                try:
                    _side_by_side((service.url + path, service.process.pid), (f"http://127.0.0.1:{port}{path}", bare.pid),
                                  token, active.headers["etag"], args)
                finally:
                    bare.terminate()
                    bare.wait(timeout=30)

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
