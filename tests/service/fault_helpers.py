"""What the fault tests share: a service they can kill and restart, lone workers, waiting with deadlines.

Every deadline is generous and every wait polls: these tests must hold on a
loaded two-core machine. Leases and heartbeats are short, set per test.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import httpx
from http_helpers import MEGCAL, Server, admin_token, kill_group, start_server, stop_server


class Service:
    """`megcal serve` on a data dir and database of its own, killable and restartable on both."""

    def __init__(self, base: Path, database_url: str | None, /, **settings: str) -> None:
        self.base = base
        self.settings = ({"database_url": database_url} if database_url else {}) | settings
        self.process: subprocess.Popen | None = None
        self.server: Server | None = None
        self.token: str | None = None
        self.workers: list[subprocess.Popen] = []
        self._starts = 0

    def start(self) -> Server:
        self._starts += 1
        data_dir = Path(self.settings.get("data_dir", self.base / "data"))
        # Each start logs to a file of its own, outside the data dir (which a test may fill).
        log_dir = self.base / f"run-{self._starts}"
        args = ("--print-admin-token",) if self.token is None else ()
        server, self.process = start_server(log_dir, *args, **({"data_dir": str(data_dir)} | self.settings))
        server.data_dir = data_dir
        self.server = server
        if self.token is None:
            self.token = admin_token(server)
        return server

    def client(self) -> httpx.Client:
        return self.server.client(self.token)

    def kill(self) -> None:
        """kill -9 of the whole service: the API, its workers and their solvers."""
        kill_group(self.process)

    def start_worker(self) -> subprocess.Popen:
        """A `megcal worker` on its own, as on another host: same database, same data dir."""
        log = (self.base / f"worker-{len(self.workers)}.log").open("w")
        worker = subprocess.Popen(
            [*MEGCAL, "worker"], env=self.server.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        log.close()
        self.workers.append(worker)
        return worker

    def close(self) -> None:
        for worker in self.workers:
            if worker.poll() is None:
                kill_group(worker)
        if self.process is not None and self.process.poll() is None:
            stop_server(self.process)


def wait_until(condition: Callable[[], object], what: str, timeout: float = 90, interval: float = 0.05):
    """Poll until ``condition()`` is truthy and return it; fail naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def solvers_of(pid: int) -> list[int]:
    """The live solver processes (multiprocessing spawn children) of worker ``pid``."""
    return [child for child in children_of(pid) if b"spawn_main" in _cmdline(child)]


def _cmdline(pid: int) -> bytes:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return b""


def children_of(pid: int) -> list[int]:
    """The live child processes of ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)": state, ppid, ...
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def sigkill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def job(client: httpx.Client, job_id: str) -> dict:
    r = client.get(f"/v1/jobs/{job_id}")
    assert r.status_code == 200, r.text
    return r.json()


def versions_of_session(client: httpx.Client, device: str, session_id: str) -> list[int]:
    items = client.get(f"/v1/devices/{device}/calibrations", params={"limit": 1000}).json()["items"]
    return [item["version"] for item in items if item["session"] == session_id]


def audit(client: httpx.Client, device: str) -> list[dict]:
    r = client.get(f"/v1/devices/{device}/audit", params={"limit": 1000})
    assert r.status_code == 200, r.text
    return r.json()["items"]
