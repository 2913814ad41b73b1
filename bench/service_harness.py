"""What the service benchmarks share: a real `megcal serve` on a free loopback port, and its keys."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_up(url: str, process: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{url}: the server exited with {process.returncode}")
        try:
            httpx.get(url, timeout=1)
            return
        except httpx.TransportError:
            time.sleep(0.1)
    raise RuntimeError(f"{url} did not come up in {timeout} s")


def peak_rss_bytes(pid: int) -> int:
    """The process's peak resident set size (VmHWM)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc status")


@dataclass
class Service:
    url: str
    process: subprocess.Popen
    tokens: dict[str, str]

    def client(self, role: str = "technician", **kwargs) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {self.tokens[role]}"}, **kwargs)

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=60)


def start_service(data_dir: Path, **settings: str) -> Service:
    env = os.environ | {"MEGCAL_DATA_DIR": str(data_dir)} | {f"MEGCAL_{k.upper()}": v for k, v in settings.items()}
    megcal = [sys.executable, "-m", "service.cli"]
    tokens = {
        role: subprocess.run(
            [*megcal, "keys", "create", "--role", role, "--name", f"bench-{role}"],
            env=env, check=True, capture_output=True, text=True,
        ).stdout.strip().splitlines()[-1]
        for role in ("pipeline", "technician", "admin")
    }
    port = free_port()
    process = subprocess.Popen(
        [*megcal, "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env, stdout=subprocess.DEVNULL, stderr=(data_dir / "serve.log").open("w"),
    )
    url = f"http://127.0.0.1:{port}"
    wait_until_up(f"{url}/v1/health", process)
    return Service(url, process, tokens)


def register_session(client: httpx.Client, device, calibrator, session) -> str:
    for kind, model in (("calibrators", calibrator), ("devices", device)):
        client.post(f"/v1/{kind}", content=model.model_dump_json(), headers={"Content-Type": "application/json"}).raise_for_status()
    r = client.post(f"/v1/devices/{device.id}/sessions", json=session.model_dump(exclude={"device"}))
    r.raise_for_status()
    return r.json()["id"]
