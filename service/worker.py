"""The worker room: a thin supervisor of solver processes and heartbeats.

Every change of a job's state is a transition in service/jobs/queue.py
(claim, progress, renew, succeed, requeue, fail); this module decides when
to make them. A worker claims the oldest queued job (or a running one whose
lease has run out: its worker died). While the job runs, a
heartbeat thread renews the lease; should the lease be lost (another worker
reclaimed the job, or it was cancelled) the run is abandoned and its solve
killed. The numerical work happens in the worker's warm solver process
(service/solver.py), which a crash or an out-of-memory kill ends without
the worker; the next job gets a fresh one.

Finishing is idempotent: a session yields at most one calibration version
(a unique constraint), so a job that was run twice stores one version.

The database may go away for a while (a restart, a failover): a worker then
keeps its solver solving, keeps trying to renew its lease, retries its finish
and its next claim with a growing pause, and never exits for it. Leases are
judged by the database's clock, so workers on hosts whose clocks differ still
agree on when one has run out.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import threading
import time
import weakref
from dataclasses import dataclass

from pydantic import ValidationError

from megcal_core.contract import GeometryDocument
from megcal_core.errors import SessionError

from .calibrators import service as calibrators
from .db import DATABASE_UNAVAILABLE, Database
from .devices import service as devices
from .exceptions import unprocessable
from .jobs import queue
from .jobs.queue import Claim
from .notifications.service import Notifier
from .sessions import service as sessions
from .settings import Settings
from .solver import SolverProcess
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
        self.notifier = Notifier(settings)
        self.solver = SolverProcess(max_jobs=settings.solver_max_jobs, max_rss_bytes=settings.solver_max_rss_mb * 2**20)
        # A worker dropped without close() (a test's) must not leave its solver behind.
        weakref.finalize(self, self.solver.kill)

    def close(self) -> None:
        """End the solver and the database pool."""
        self.solver.retire()
        self.db.dispose()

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
                self.solver.start()  # warm before the claim: the job finds its imports done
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
            self.close()

    # ---------------------------------------------------------------- claim

    def claim(self) -> Claim | None:
        """Claim the oldest claimable job, or return None if there is none."""
        with self.db.read() as db:
            if not queue.claimable(db):  # idle: no write transaction for it
                return None
        with self.db.write() as db:
            return queue.claim(
                db, worker=self.name, lease_seconds=self.settings.lease_seconds, max_attempts=self.settings.max_attempts,
                notifier=self.notifier,
            )

    # ------------------------------------------------------------------ run

    def run(self, claim: Claim) -> None:
        """Run one claimed job to its end and record how it ended."""
        log.info("job %s: attempt %d", claim.job_id, claim.attempt)
        started = time.monotonic()
        # Wall-clock times of the job's steps and the solver's CPU time at each, for bench/latency.py.
        timeline: dict = {"claimed": time.time(), "solver cpu": {}}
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
                outcome = self._solve(claim, spec, heartbeat, timeline)
            heartbeat.finishing = True
            self._finish(claim, outcome)
            timeline["stored"] = time.time()
        finally:
            heartbeat.stop()
        how = outcome.error or ("abandoned" if outcome.abandoned else "done")
        log.info("job %s: %s after %.1f s", claim.job_id, how, time.monotonic() - started)
        log.info("job %s: timeline %s", claim.job_id, json.dumps(timeline))

    def _spec(self, claim: Claim) -> str:
        """What the child needs, as JSON: the contract documents and the recording paths."""
        with self.db.read() as db:
            session = sessions.get_row(db, claim.session_id)
            device = devices.get_row(db, session.device_id)
            calibrator = calibrators.get_row(db, session.calibrator_id)
            received = sessions.recordings(db, claim.session_id)
            try:
                missing, n_blocks = sessions.missing(db, session)  # one recording per block (coil by coil: per coil)
            except ValidationError as exc:  # stored by a release whose contract this one no longer reads
                raise SessionError(f"the stored session does not read as this release's session contract: {unprocessable(exc.errors()).detail}") from None
        if missing:
            raise SessionError(f"the recordings of {sessions.recording_word(session)}(s) {missing} are missing")
        return json.dumps(
            {
                "segfault": claim.session_id == self.settings.solver_segfault_session,
                "session_id": claim.session_id,
                "device": device.document,
                "calibrator": calibrator.document,
                "session": session.document,
                "recordings": [str(self.store.path(received[b].blob)) for b in range(n_blocks)],
                "method": METHOD,
            }
        )

    def _solve(self, claim: Claim, spec: str, heartbeat: _Heartbeat, timeline: dict) -> Outcome:
        """Hand the spec to the warm solver and follow it; a job abandoned mid-solve kills the solver."""
        outcome = Outcome(abandoned=True)
        try:
            if self.solver.submit(spec):
                outcome = self._follow(receiver=self.solver, heartbeat=heartbeat, timeline=timeline, claim=claim)
            else:
                outcome = self._died()
            return outcome
        finally:
            if outcome.abandoned:
                self.solver.kill()  # a fresh one is started before the next claim
            else:
                self.solver.finished_job()

    def _died(self) -> Outcome:
        how = self.solver.death()
        return Outcome(error=f"the solver process {how} before it sent a result (out of memory?)", retry=True)

    def _follow(self, *, receiver: SolverProcess, heartbeat: _Heartbeat, timeline: dict, claim: Claim) -> Outcome:
        """Relay the solver's progress to the job row until it sends its result or dies."""
        stage, last_write = None, 0.0
        while True:
            if self._stop.is_set() or heartbeat.lost.is_set():
                return Outcome(abandoned=True)
            try:
                message = receiver.receive(0.2)
            except EOFError:
                return self._died()
            if message is None:
                continue
            step = "solver ready" if "accepted" in message else message.get("progress", ["result"])[0]
            timeline["solver cpu"].setdefault(step, message.get("cpu"))
            if "accepted" in message:
                timeline["solver ready"] = time.time()
            elif "progress" in message:
                new_stage, fraction = message["progress"]
                if new_stage != stage:
                    timeline.setdefault(new_stage, time.time())
                if new_stage != stage or time.monotonic() - last_write >= PROGRESS_INTERVAL:
                    self._progress(claim, new_stage, fraction)
                    stage, last_write = new_stage, time.monotonic()
            elif "document" in message:
                timeline["result"] = time.time()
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
                queue.succeed(db, claim, outcome.document, notifier=self.notifier)
            elif outcome.retry and claim.attempt < self.settings.max_attempts:
                queue.requeue(db, claim, error=outcome.error)
            else:
                queue.fail(db, claim, outcome.error or "failed", notifier=self.notifier)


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
