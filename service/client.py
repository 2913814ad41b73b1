"""A small client of the API, for ``megcal upload``: send a session directory, calibrate, wait."""

from __future__ import annotations

import base64
import hashlib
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
    def __init__(self, server: str, token: str, *, progress: bool = True) -> None:
        self._http = httpx.Client(
            base_url=server.rstrip("/"), headers={"Authorization": f"Bearer {token}"}, timeout=httpx.Timeout(60.0)
        )
        self._progress = progress

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        response = self._http.request(method, path, **kwargs)
        if response.is_error:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise ApiError(f"{method} {path}: {response.status_code} {detail}")
        return response

    def upload_session(self, directory: Path, *, activate: bool = True) -> str:
        """Register the device and calibrator (if new), the session, and upload every coil; returns the session id."""
        sd = load_session_dir(directory)
        for kind, model in (("calibrators", sd.calibrator), ("devices", sd.device)):
            # Registration is idempotent: 201 when new, 200 when the same, 409 when different.
            self.request("POST", f"/v1/{kind}", content=model.model_dump_json(), headers={"Content-Type": "application/json"})
        body = sd.session.model_dump(exclude={"device"}) | {"activate": activate}
        session_id = self.request("POST", f"/v1/devices/{sd.device.id}/sessions", json=body).json()["id"]
        for coil, path in enumerate(sd.recording_paths):
            self.upload_recording(session_id, coil, path)
        return session_id

    def upload_recording(self, session_id: str, coil: int, path: Path) -> dict:
        size = path.stat().st_size
        digest = _sha256(path)
        with tqdm(
            total=size, unit="B", unit_scale=True, desc=f"coil {coil}", disable=not self._progress, leave=False
        ) as bar:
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
        return response.json()

    def calibrate(self, session_id: str) -> str:
        return self.request("POST", f"/v1/sessions/{session_id}/calibrate").json()["job"]

    def wait(self, job_id: str) -> dict:
        """Poll a job until it ends, showing its progress; returns the final job."""
        with tqdm(total=1.0, desc="calibration", disable=not self._progress, bar_format="{l_bar}{bar}| {postfix}") as bar:
            while True:
                job = self.request("GET", f"/v1/jobs/{job_id}").json()
                bar.n = job["progress"]
                bar.set_postfix_str(job["stage"] or job["status"])
                if job["status"] not in ("queued", "running"):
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
