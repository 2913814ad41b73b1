"""The worker room: a thin supervisor of solver processes and heartbeats.

Every change of a job's state is a transition in service/jobs/queue.py
(claim, progress, renew, succeed, requeue, fail); this module decides when
to make them. A worker claims the oldest queued job (or a running one whose
lease has run out: its worker died). While the job runs, a
heartbeat thread renews the lease; should the lease be lost (another worker
reclaimed the job, or it was cancelled) the run is abandoned and its solve
killed. The numerical work happens in a child process started with the
``spawn`` method, so that a crash or an out-of-memory kill of the solve ends
the child only. Parent and child speak JSON over a pipe: nothing is
unpickled from the engine's side.

Finishing is idempotent: a session yields at most one calibration version
(a unique constraint), so a job that was run twice stores one version.

The database may go away for a while (a restart, a failover): a worker then
keeps its child solving, keeps trying to renew its lease, retries its finish
and its next claim with a growing pause, and never exits for it. Leases are
judged by the database's clock, so workers on hosts whose clocks differ still
agree on when one has run out.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import signal
import socket
import threading
import time
import traceback
from dataclasses import dataclass

from megcal_core.contract import GeometryDocument
from megcal_core.errors import SessionError

from .calibrators import service as calibrators
from .db import DATABASE_UNAVAILABLE, Database
from .devices import service as devices
from .jobs import queue
from .jobs.queue import Claim
from .sessions import service as sessions
from .settings import Settings
from .storage import BlobStore

log = logging.getLogger("megcal.worker")

METHOD = "lm"

# Each stage's share of the job's progress; the engine reports 0..1 within a stage.
STAGES = {"lock-in": (0.0, 0.45), "init": (0.45, 0.55), "solve": (0.55, 0.95), "gates": (0.95, 1.0)}

# Progress is written to the job row at most this often (s), and at each new stage.
PROGRESS_INTERVAL = 0.25

# While the database is unavailable a worker retries after a pause that
# doubles from its poll interval up to this (s).
MAX_RETRY_PAUSE = 5.0


@dataclass(frozen=True)
class Outcome:
    """How a run ended: a document, or an error and whether to try again."""

    document: GeometryDocument | None = None
    error: str | None = None
    retry: bool = False
    abandoned: bool = False  # the lease was lost or the worker is stopping: leave the row as it is


class Worker:
    """Runs jobs one at a time until :meth:`stop` (or SIGTERM/SIGINT)."""

    def __init__(self, settings: Settings, *, name: str | None = None, parent_pid: int | None = None) -> None:
        """``parent_pid``: stop when that process is gone (a worker started by ``megcal serve``)."""
        self.settings = settings
        self._parent_pid = parent_pid
        self.db = Database(settings.sqlalchemy_url)
        self.store = BlobStore(settings.data_dir)
        self.name = name or f"{socket.gethostname()}:{os.getpid()}"
        self._stop = threading.Event()

    def stop(self, *_signal) -> None:
        self._stop.set()

    def run_forever(self) -> None:
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)
        log.info("worker %s polling for jobs", self.name)
        pause = self.settings.poll_seconds
        try:
            while not self._stop.is_set():
                if self._parent_pid is not None and os.getppid() != self._parent_pid:
                    log.warning("worker %s: megcal serve has gone; stopping", self.name)
                    break
                try:
                    claim = self.claim()
                    if claim is None:
                        self._stop.wait(self.settings.poll_seconds)
                    else:
                        self.run(claim)
                    pause = self.settings.poll_seconds
                except DATABASE_UNAVAILABLE as exc:
                    log.warning("worker %s: database unavailable (%s); retrying in %.1f s", self.name, _first_line(exc), pause)
                    self._stop.wait(pause)
                    pause = min(2 * pause, MAX_RETRY_PAUSE)
        finally:
            self.db.dispose()

    # ---------------------------------------------------------------- claim

    def claim(self) -> Claim | None:
        """Claim the oldest claimable job, or return None if there is none."""
        with self.db.write() as db:
            return queue.claim(
                db, worker=self.name, lease_seconds=self.settings.lease_seconds, max_attempts=self.settings.max_attempts
            )

    # ------------------------------------------------------------------ run

    def run(self, claim: Claim) -> None:
        """Run one claimed job to its end and record how it ended."""
        log.info("job %s: attempt %d", claim.job_id, claim.attempt)
        started = time.monotonic()
        # The lease is renewed from the claim until the outcome is recorded:
        # waiting for the child to exit or for the device's lock to finish
        # must not let the lease run out under a live worker.
        heartbeat = _Heartbeat(self, claim)
        heartbeat.start()
        try:
            try:
                spec = self._spec(claim)
            except SessionError as exc:
                outcome = Outcome(error=str(exc))
            else:
                outcome = self._solve(claim, spec, heartbeat)
            heartbeat.finishing = True
            self._finish(claim, outcome)
        finally:
            heartbeat.stop()
        how = outcome.error or ("abandoned" if outcome.abandoned else "done")
        log.info("job %s: %s after %.1f s", claim.job_id, how, time.monotonic() - started)

    def _spec(self, claim: Claim) -> str:
        """What the child needs, as JSON: the contract documents and the recording paths."""
        with self.db.read() as db:
            session = sessions.get_row(db, claim.session_id)
            device = devices.get_row(db, session.device_id)
            calibrator = calibrators.get_row(db, session.calibrator_id)
            received = sessions.recordings(db, claim.session_id)
            missing, n_blocks = sessions.missing(db, session)  # one recording per block (coil by coil: per coil)
        if missing:
            raise SessionError(f"the recordings of {sessions.recording_word(session)}(s) {missing} are missing")
        return json.dumps(
            {
                "session_id": claim.session_id,
                "device": device.document,
                "calibrator": calibrator.document,
                "session": session.document,
                "recordings": [str(self.store.path(received[b].blob)) for b in range(n_blocks)],
                "method": METHOD,
            }
        )

    def _solve(self, claim: Claim, spec: str, heartbeat: _Heartbeat) -> Outcome:
        context = multiprocessing.get_context("spawn")
        receiver, sender = context.Pipe(duplex=False)
        child = context.Process(target=solve_in_child, args=(spec, sender), name=f"megcal-solve-{claim.job_id}")
        child.start()
        sender.close()  # the child holds the only writing end now: EOF means it has gone
        outcome = Outcome(abandoned=True)
        try:
            outcome = self._follow(claim, receiver, child, heartbeat)
            return outcome
        finally:
            if not outcome.abandoned:
                child.join(2)  # a child that has sent its result is exiting anyway
            if child.is_alive():
                child.kill()
                child.join()
            receiver.close()

    def _follow(self, claim: Claim, receiver, child, heartbeat: _Heartbeat) -> Outcome:
        """Relay the child's progress to the job row until it sends its result or dies."""
        stage, last_write = None, 0.0
        while True:
            if self._stop.is_set() or heartbeat.lost.is_set():
                return Outcome(abandoned=True)
            if not receiver.poll(0.2):
                continue
            try:
                message = json.loads(receiver.recv_bytes())
            except EOFError:
                child.join(5)
                code = child.exitcode
                how = f"was killed by signal {-code}" if code is not None and code < 0 else f"exited with code {code}"
                return Outcome(error=f"the solver process {how} before it sent a result (out of memory?)", retry=True)
            if "progress" in message:
                new_stage, fraction = message["progress"]
                if new_stage != stage or time.monotonic() - last_write >= PROGRESS_INTERVAL:
                    self._progress(claim, new_stage, fraction)
                    stage, last_write = new_stage, time.monotonic()
            elif "document" in message:
                return Outcome(document=GeometryDocument.model_validate_json(message["document"]))
            else:
                return Outcome(error=message["error"])

    def _progress(self, claim: Claim, stage: str, fraction: float) -> None:
        """Write the job's progress; best effort: a database outage skips it, the solve goes on."""
        start, end = STAGES.get(stage, (0.0, 0.0))
        value = start + (end - start) * min(max(fraction, 0.0), 1.0)
        try:
            with self.db.write() as db:
                queue.progress(db, claim, stage=stage, value=value)
        except DATABASE_UNAVAILABLE as exc:
            log.warning("job %s: progress not recorded, database unavailable (%s)", claim.job_id, _first_line(exc))

    # --------------------------------------------------------------- finish

    def _finish(self, claim: Claim, outcome: Outcome) -> None:
        """Record the outcome, retrying while the database is unavailable.

        Should the wait outlast the lease, another worker runs the job again
        and this record is refused as not owned (or, were it not, made
        harmless by the one-version-per-session rule).
        """
        pause = self.settings.poll_seconds
        while True:
            try:
                return self._record_outcome(claim, outcome)
            except DATABASE_UNAVAILABLE as exc:
                if self._stop.is_set():
                    log.warning("job %s: stopping with its outcome unrecorded; its lease will run out", claim.job_id)
                    return
                log.warning("job %s: outcome not recorded yet, database unavailable (%s); retrying in %.1f s",
                            claim.job_id, _first_line(exc), pause)
                self._stop.wait(pause)
                pause = min(2 * pause, MAX_RETRY_PAUSE)

    def _record_outcome(self, claim: Claim, outcome: Outcome) -> None:
        """The outcome as its transition; one refused as not ours (reclaimed or cancelled meanwhile) is dropped."""
        with self.db.write() as db:
            if outcome.abandoned:
                queue.requeue(db, claim)  # stopping: hand the job back rather than wait for the lease to run out
            elif outcome.document is not None:
                queue.succeed(db, claim, outcome.document)
            elif outcome.retry and claim.attempt < self.settings.max_attempts:
                queue.requeue(db, claim, error=outcome.error)
            else:
                queue.fail(db, claim, outcome.error or "failed")


class _Heartbeat(threading.Thread):
    """Renews a claim's lease; sets ``lost`` if the job is no longer this worker's."""

    def __init__(self, worker: Worker, claim: Claim) -> None:
        super().__init__(name=f"heartbeat-{claim.job_id}", daemon=True)
        self._worker, self._claim = worker, claim
        self._done = threading.Event()
        self.lost = threading.Event()
        self.finishing = False  # set once the outcome is being recorded: a renewal refused then is no loss

    def run(self) -> None:
        settings, claim = self._worker.settings, self._claim
        while not self._done.wait(settings.heartbeat_seconds):
            try:
                renewed = self._renew(settings.lease_seconds)
            except DATABASE_UNAVAILABLE as exc:
                # Keep solving and keep trying: the lease outlasts a few missed beats.
                log.warning("job %s: lease not renewed, database unavailable (%s)", claim.job_id, _first_line(exc))
                continue
            if not renewed:
                if self.finishing:
                    return  # the finish itself finds out whether the job was still ours
                if self._cancelled():
                    log.info("job %s: cancelled; stopping its solve", claim.job_id)
                else:
                    log.warning("job %s: lease lost (another worker holds the job now); abandoning", claim.job_id)
                self.lost.set()
                return

    def _renew(self, lease_seconds: float) -> bool:
        with self._worker.db.write() as db:
            return queue.renew(db, self._claim, lease_seconds=lease_seconds)

    def _cancelled(self) -> bool:
        try:
            with self._worker.db.read() as db:
                return queue.is_cancelled(db, self._claim.job_id)
        except DATABASE_UNAVAILABLE:
            return False

    def stop(self) -> None:
        self._done.set()
        self.join()


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def _exit_with_parent(parent_pid: int) -> None:
    """In the child: end the solve if the worker is killed (kill -9 leaves no one to read the result)."""
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(1)


# Scheduling priority of solver processes relative to the API and the worker (0 to 19).
SOLVER_NICENESS = 10


def solve_in_child(spec_json: str, sender) -> None:
    """The child process: open the recordings, calibrate, send the document back."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the worker decides when the child stops
    # A solve may take every core it is given; the API on the same host must keep answering.
    os.nice(SOLVER_NICENESS)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name="exit-with-parent", daemon=True).start()

    def send(message: dict) -> None:
        sender.send_bytes(json.dumps(message).encode())

    try:
        from megcal_core.calibrate import calibrate
        from megcal_core.contract import Calibrator, Device
        from megcal_core.contract import Session as ContractSession
        from megcal_core.io import recording_label

        from .storage import open_stored_recording

        spec = json.loads(spec_json)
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
            progress=lambda stage, fraction: send({"progress": [stage, float(fraction)]}),
        )
        send({"document": result.document.model_dump_json()})
    except SessionError as exc:
        send({"error": str(exc)})
    except Exception as exc:  # the job's error says what; the worker's log has the traceback
        traceback.print_exc()
        send({"error": f"the calibration failed unexpectedly: {type(exc).__name__}: {exc}"})
    finally:
        sender.close()
