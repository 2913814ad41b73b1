"""Upload throughput of a 1 GB recording: the service against a bare streaming endpoint, side by side.

The bare endpoint (``bare_app`` below) does only what no upload can skip:
stream the body to a temporary file while hashing it with sha256, fsync,
rename. The service does that and also checks the .npy header, the byte
count and that every sample is finite, then records the recording. The two
run in the same uvicorn, on the same file system, with repetitions
interleaved so that a busy moment of the machine hits both. Targets (issue
3): at least 80% of the bare throughput, and a server peak RSS (VmHWM)
under 300 MB while the gigabyte streams in. Loopback only.

    .venv/bin/python bench/upload.py [--repeat 3] [--gigabytes 1.0]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from fastapi import FastAPI, Request
from service_harness import free_port, peak_rss_bytes, register_session, start_service, wait_until_up

CHUNK_BYTES = 1 << 20
N_CHANNELS = 306

bare_app = FastAPI()


@bare_app.put("/upload")
async def bare_upload(request: Request) -> dict:
    directory = Path(os.environ["BARE_DIR"])
    tmp = directory / "upload.part"
    sha = hashlib.sha256()
    with tmp.open("wb") as f:
        async for chunk in request.stream():
            sha.update(chunk)
            f.write(chunk)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, directory / "upload.bin")
    return {"sha256": sha.hexdigest()}


def _write_recording(path: Path, gigabytes: float) -> None:
    n_times = int(gigabytes * 1e9) // (N_CHANNELS * 4)
    data = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(N_CHANNELS, n_times))
    rng = np.random.default_rng(0)
    for start in range(0, n_times, 65536):
        stop = min(start + 65536, n_times)
        data[:, start:stop] = rng.standard_normal((N_CHANNELS, stop - start), dtype=np.float32) * 1e-13
    data.flush()
    del data


def _chunks(path: Path):
    with path.open("rb") as f:
        while chunk := f.read(CHUNK_BYTES):
            yield chunk


def _put(client: httpx.Client, url: str, path: Path) -> float:
    size = path.stat().st_size
    started = time.perf_counter()
    response = client.put(url, content=_chunks(path), headers={"Content-Length": str(size)})
    elapsed = time.perf_counter() - started
    response.raise_for_status()
    return size / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--gigabytes", type=float, default=1.0)
    args = parser.parse_args()
    from megcal_core.simulate import simulate_session

    with tempfile.TemporaryDirectory(prefix="megcal-bench-upload-", dir=Path.home()) as tmp:
        tmp = Path(tmp)
        recording = tmp / "coil_0.npy"
        _write_recording(recording, args.gigabytes)
        print(f"recording: {recording.stat().st_size / 1e9:.2f} GB, float32, {N_CHANNELS} channels")

        bare_dir = tmp / "bare"
        bare_dir.mkdir()
        port = free_port()
        bare = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "upload:bare_app", "--app-dir", str(Path(__file__).parent),
             "--host", "127.0.0.1", "--port", str(port), "--no-access-log", "--log-level", "warning"],
            env=os.environ | {"BARE_DIR": str(bare_dir)},
        )
        service = start_service(tmp / "service", workers="0")
        try:
            wait_until_up(f"http://127.0.0.1:{port}/docs", bare)
            sim = simulate_session(N_CHANNELS, seed=0, duration=0.1)
            with service.client(timeout=600) as tech, httpx.Client(timeout=600) as plain:
                session_id = register_session(tech, sim.device, sim.calibrator, sim.session)
                rates: dict[str, list[float]] = {"bare": [], "service": []}
                for rep in range(args.repeat):
                    rates["bare"].append(_put(plain, f"http://127.0.0.1:{port}/upload", recording))
                    rates["service"].append(_put(tech, f"{service.url}/v1/sessions/{session_id}/recordings/0", recording))
                    print(f"  repetition {rep + 1}: bare {rates['bare'][-1] / 1e6:7.0f} MB/s   "
                          f"service {rates['service'][-1] / 1e6:7.0f} MB/s")
                peak = peak_rss_bytes(service.process.pid)
                bare_peak = peak_rss_bytes(bare.pid)
            bare_rate, service_rate = statistics.median(rates["bare"]), statistics.median(rates["service"])
            print(f"median: bare {bare_rate / 1e6:.0f} MB/s, service {service_rate / 1e6:.0f} MB/s, "
                  f"ratio {service_rate / bare_rate:.2f} (target >= 0.80)")
            print(f"server peak RSS (VmHWM): service {peak / 2**20:.0f} MiB (target < 300 MB), bare {bare_peak / 2**20:.0f} MiB")
        finally:
            service.stop()
            bare.terminate()
            bare.wait(timeout=60)


if __name__ == "__main__":
    main()
