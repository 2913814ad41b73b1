"""A small client of the API, for the ``megcal`` commands: send a session directory, calibrate, wait.

Progress goes to stderr: bars on a terminal, plain one-line logs otherwise
(a log file or CI gets no bar debris).
"""

from __future__ import annotations

import base64
import hashlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
from tqdm import tqdm

from megcal_core.io import load_session_dir

CHUNK_BYTES = 1 << 20
POLL_SECONDS = 0.5


class ApiError(Exception):
    """The server refused a request; the message is its problem detail."""


class Client:
    """The API at ``server`` with ``token``; ``progress`` shows bars (or log lines) on stderr."""

    def __init__(self, server: str, token: str, *, progress: bool = True) -> None:
        self.server = server.rstrip("/")
        self._http = httpx.Client(base_url=self.server, headers={"Authorization": f"Bearer {token}"}, timeout=httpx.Timeout(60.0))
        self._progress = progress
        self._bars = progress and sys.stderr.isatty()

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise ApiError(f"{method} {self.server}{path}: cannot reach the server at {self.server} ({exc or type(exc).__name__})") from exc
        if response.is_error:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise ApiError(f"{method} {path}: {response.status_code} {detail}")
        return response

    def upload_session(self, directory: Path, *, activate: bool = True) -> str:
        """Register the device and calibrator (if new), the session, and upload every recording; returns the session id.

        A recording is a coil's (``coil_<k>.npy``) or, when the session has
        ``blocks``, a block's (``block_<b>.npy``): the session directory's
        reader tells which, and recording ``b`` goes to ``.../recordings/<b>``.
        """
        sd = load_session_dir(directory)
        for kind, model in (("calibrators", sd.calibrator), ("devices", sd.device)):
            # Registration is idempotent: 201 when new, 200 when the same, 409 when different.
            self.request("POST", f"/v1/{kind}", content=model.model_dump_json(), headers={"Content-Type": "application/json"})
        body = sd.session.model_dump(exclude={"device"}) | {"activate": activate}
        session_id = self.request("POST", f"/v1/devices/{sd.device.id}/sessions", json=body).json()["id"]
        n, what = len(sd.recording_paths), "block" if sd.session.multiplexed else "coil"
        for index, path in enumerate(sd.recording_paths):
            self.upload_recording(session_id, index, path, label=f"{what} {index + 1}/{n}")
        return session_id

    def upload_recording(self, session_id: str, coil: int, path: Path, *, label: str | None = None) -> dict:
        """PUT one recording, a block's (coil by coil: a coil's), ``coil`` counting from 0; ``label`` names it in the progress."""
        size = path.stat().st_size
        digest = _sha256(path)
        label = label or f"coil {coil + 1}"
        with tqdm(total=size, unit="B", unit_scale=True, desc=label, disable=not self._bars, leave=False) as bar:
            response = self.request(
                "PUT",
                f"/v1/sessions/{session_id}/recordings/{coil}",
                content=_chunks(path, bar),
                headers={
                    "Content-Type": "application/octet-stream",
                    "Content-Length": str(size),
                    "Repr-Digest": f"sha-256=:{base64.b64encode(digest).decode()}:",
                },
            )
        if self._progress and not self._bars:
            print(f"{label} uploaded ({size / 1e6:.1f} MB)", file=sys.stderr, flush=True)
        return response.json()

    def calibrate(self, session_id: str) -> str:
        return self.request("POST", f"/v1/sessions/{session_id}/calibrate").json()["job"]

    def wait(self, job_id: str) -> dict:
        """Poll a job until it ends, showing its stage, progress and elapsed time; returns the final job."""
        fmt = "{desc:<24} {bar} {percentage:3.0f}% {elapsed}"
        start, shown = time.monotonic(), None
        with tqdm(total=1.0, desc="calibration", disable=not self._bars, bar_format=fmt) as bar:
            while True:
                job = self.request("GET", f"/v1/jobs/{job_id}").json()
                stage = job["stage"] or job["status"]
                done = job["status"] not in ("queued", "running")
                if done:
                    stage = job["status"]
                bar.n = job["progress"]
                bar.set_description(f"calibration: {stage}")
                if self._progress and not self._bars and stage != shown:
                    print(f"job {job_id}: {stage} ({time.monotonic() - start:.0f} s)", file=sys.stderr, flush=True)
                    shown = stage
                if done:
                    return job
                time.sleep(POLL_SECONDS)


def _sha256(path: Path) -> bytes:
    sha = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(CHUNK_BYTES):
            sha.update(chunk)
    return sha.digest()


def _chunks(path: Path, bar: tqdm) -> Iterator[bytes]:
    with path.open("rb") as f:
        while chunk := f.read(CHUNK_BYTES):
            bar.update(len(chunk))
            yield chunk
