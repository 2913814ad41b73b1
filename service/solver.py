"""The worker room's solver process: one warm child per worker, given job after job.

A solve runs in a child process started with the ``spawn`` method, so that a
crash or an out-of-memory kill of the solve ends the child only. The child
imports the engine once and then serves jobs one at a time: the worker
sends a job's spec (JSON) down a pipe, the child answers ``accepted``, its
progress, and the document or an error (JSON, each with the child's CPU
time so far, for the job's timeline): nothing is unpickled from the engine's
side. A child that dies mid-job (a segfault, the OOM killer) fails
that job only; a job the worker abandons (cancelled, lease lost, stopping)
is ended by killing the child. Either way the worker starts a fresh one.
The child is also retired after ``MEGCAL_SOLVER_MAX_JOBS`` jobs or once its
resident memory passes ``MEGCAL_SOLVER_MAX_RSS_MB``, which returns whatever
the engine's allocations left behind.
"""

from __future__ import annotations

import ctypes
import gc
import json
import logging
import multiprocessing
import os
import signal
import threading
import time
import traceback
from pathlib import Path

from megcal_core.errors import SessionError

log = logging.getLogger("megcal.solver")

# Scheduling priority of solver processes relative to the API and the worker (0 to 19).
SOLVER_NICENESS = 10

# How long a retired child may take to exit on its own before it is killed (s).
RETIRE_SECONDS = 5.0


class SolverProcess:
    """The parent's handle on its warm solver child; starts one on demand."""

    def __init__(self, *, max_jobs: int, max_rss_bytes: int) -> None:
        self.max_jobs, self.max_rss_bytes = max_jobs, max_rss_bytes
        self._child: multiprocessing.process.BaseProcess | None = None
        self._conn = None
        self._jobs = 0

    @property
    def pid(self) -> int | None:
        return self._child.pid if self._child is not None else None

    def start(self) -> None:
        """Start a child unless one is running; it imports the engine while the worker waits for a job."""
        if self._child is not None and self._child.is_alive():
            return
        self.kill()  # a dead one's pipe
        context = multiprocessing.get_context("spawn")
        self._conn, child_end = context.Pipe(duplex=True)
        self._child = context.Process(target=serve, args=(child_end,), name="megcal-solver", daemon=True)
        self._child.start()
        child_end.close()  # the child holds the only other end now: EOF means it has gone
        self._jobs = 0

    def submit(self, spec: str) -> bool:
        """Send a job's spec; False if the child is gone already (then :meth:`death` says how)."""
        self.start()
        try:
            self._conn.send_bytes(spec.encode())
        except OSError:  # BrokenPipeError: it died between jobs or as the job was sent
            return False
        return True

    def receive(self, timeout: float) -> dict | None:
        """The child's next message, None if there is none within ``timeout``; EOFError if it died."""
        try:
            if not self._conn.poll(timeout):
                return None
            return json.loads(self._conn.recv_bytes())
        except ConnectionResetError as exc:  # killed with our spec unread in its pipe
            raise EOFError from exc

    def death(self) -> str:
        """How the child ended, once its pipe said it had; it is replaced at the next start."""
        self._child.join(5)
        code = self._child.exitcode
        self.kill()
        return f"was killed by signal {-code}" if code is not None and code < 0 else f"exited with code {code}"

    def finished_job(self) -> None:
        """Count a job the child finished, and retire the child if it has served enough or grown too large."""
        if self._child is None:  # it died with the job
            return
        self._jobs += 1
        rss = _rss_bytes(self._child.pid)
        if self._jobs >= self.max_jobs or (rss is not None and rss > self.max_rss_bytes):
            log.info("solver %d: retired after %d job(s) at %.0f MB resident", self._child.pid, self._jobs,
                     (rss or 0) / 2**20)
            self.retire()

    def retire(self) -> None:
        """End the child between jobs: its pipe closes, it exits; killed if it does not."""
        if self._child is None:
            return
        self._conn.close()
        self._child.join(RETIRE_SECONDS)
        self.kill()

    def kill(self) -> None:
        """End the child now (a job abandoned mid-solve, or a dead child's remains)."""
        if self._child is not None:
            if self._child.is_alive():
                self._child.kill()
            self._child.join()
            self._child.close()
        if self._conn is not None:
            self._conn.close()
        self._child = self._conn = None


def _rss_bytes(pid: int) -> int | None:
    """A process's resident set size (VmRSS), or None where /proc does not say."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


# ------------------------------------------------------------------ the child


def _exit_with_parent(parent_pid: int) -> None:
    """End the solve if the worker is killed (kill -9 leaves no one to read the result)."""
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(1)


def serve(conn) -> None:
    """The child process: import the engine once, then solve each spec that arrives until the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the worker decides when the child stops
    # A solve may take every core it is given; the API on the same host must keep answering.
    os.nice(SOLVER_NICENESS)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name="exit-with-parent", daemon=True).start()
    import megcal_core.calibrate  # noqa: F401  the imports are the warm-up: done before the first job arrives
    from . import storage  # noqa: F401

    def send(message: dict) -> None:
        conn.send_bytes(json.dumps(message).encode())

    while True:
        try:
            spec = json.loads(conn.recv_bytes())
        except EOFError:  # retired
            return
        send({"accepted": True, "cpu": time.process_time()})
        if spec.get("segfault"):  # tests only (MEGCAL_SOLVER_SEGFAULT_SESSION): a real SIGSEGV
            ctypes.string_at(0)
        send(_solve(spec, send) | {"cpu": time.process_time()})
        gc.collect()  # what the job left in cycles goes before the worker reads this process's size


def _solve(spec: dict, send) -> dict:
    """One job: open the recordings, calibrate; the document, or the error to fail the job with."""
    from megcal_core.calibrate import calibrate
    from megcal_core.contract import Calibrator, Device
    from megcal_core.contract import Session as ContractSession
    from megcal_core.io import recording_label

    from .storage import open_stored_recording

    try:
        device = Device.model_validate_json(spec["device"])
        session = ContractSession.model_validate_json(spec["session"])
        recordings = [  # one per block of the design (coil by coil: per coil); the statistics summed at upload when they are there
            open_stored_recording(path, n_channels=len(device.channels), name=recording_label(session, k))
            for k, path in enumerate(spec["recordings"])
        ]
        result = calibrate(
            device,
            Calibrator.model_validate_json(spec["calibrator"]),
            session,
            recordings,
            method=spec["method"],
            session_id=spec["session_id"],
            progress=lambda stage, fraction: send({"progress": [stage, float(fraction)], "cpu": time.process_time()}),
        )
        return {"document": result.document.model_dump_json()}
    except SessionError as exc:
        return {"error": str(exc)}
    except Exception as exc:  # the job's error says what; the worker's log has the traceback
        traceback.print_exc()
        return {"error": f"the calibration failed unexpectedly: {type(exc).__name__}: {exc}"}
