"""The notifications room's service: the events the job transitions announce, and where they go.

Three events, each a JSON object with ``event``, ``id`` (the same on every
retry, for a receiver to drop a repeat), ``at`` (UTC, ISO 8601) and
``device``:

- ``job.failed``: ``job``, ``session``, ``error``;
- ``calibration.needs_review``: a new version failed a quality gate:
  ``version``, ``job``, ``session``, ``reasons`` (the failed gates' messages);
- ``calibration.moved_sensors``: a new version has sensors that moved
  against the version active before it (``calibrations.diff``, with the
  MEGCAL_DIFF_* criteria): ``version``, ``against``, ``summary``, ``moved``
  (per sensor: displacement m, rotation rad, relative gain change, and z).

``service/jobs/queue.py`` calls these after the transition has committed, in
the worker process, so an event is announced once per transition, through
the worker's :class:`Notifier` (made from the worker's settings). It only
queues the event on its :class:`~.sender.Webhook` of each MEGCAL_NOTIFY_URLS
URL (made on first use); nothing here raises into a job or waits on a webhook.
"""

from __future__ import annotations

import logging
import threading
import uuid

from megcal_core.contract import GeometryDocument

from ..calibrations.diff import diff_documents
from ..calibrations.service import diff_criteria
from ..db import utcnow
from ..settings import Settings
from .sender import Webhook

log = logging.getLogger("megcal.notifications")


class Notifier:
    """One worker's announcements, to the webhooks its settings' MEGCAL_NOTIFY_* name."""

    def __init__(self, settings: Settings) -> None:
        self._settings = settings
        self._webhooks: tuple[Webhook, ...] | None = None  # made at the first event: each starts a thread
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """Whether MEGCAL_NOTIFY_URLS names any webhook."""
        return bool(self._settings.notify_targets)

    def _each_webhook(self) -> tuple[Webhook, ...]:
        settings = self._settings
        with self._lock:
            if self._webhooks is None:
                self._webhooks = tuple(
                    Webhook(url, attempts=settings.notify_attempts, backoff=settings.notify_backoff_seconds,
                            timeout=settings.notify_timeout_seconds)
                    for url in settings.notify_targets
                )
            return self._webhooks

    def _publish(self, kind: str, device: str, **fields) -> None:
        """Queue one event for every webhook; never raises."""
        if not self.enabled:
            return
        try:
            event = {"event": kind, "id": uuid.uuid4().hex, "at": utcnow().isoformat(), "device": device, **fields}
            for webhook in self._each_webhook():
                webhook.submit(event)
        except Exception:
            log.exception("notification %s of device %s not queued", kind, device)

    def job_failed(self, *, device: str, job: str, session: str, error: str) -> None:
        self._publish("job.failed", device, job=job, session=session, error=error)

    def version_made(
        self, *, device: str, version: int, job: str, session: str, document: GeometryDocument,
        active: tuple[int, GeometryDocument] | None,
    ) -> None:
        """Announce what a new version needs: review (a gate failed), a look at sensors that moved against ``active``."""
        if not document.passed:
            reasons = [g.message for g in document.gates if not g.passed]
            self._publish("calibration.needs_review", device, version=version, job=job, session=session, reasons=reasons)
        if active is None or not self.enabled:
            return
        try:
            z_threshold, floors = diff_criteria(self._settings)
            against, older = active
            diff = diff_documents(document, older, z_threshold=z_threshold, floors=floors, labels=(f"v{version}", f"v{against}"))
        except Exception:
            log.exception("version %d of device %s not compared with version %s for notification", version, device, active[0])
            return
        if diff.summary.n_moved:
            moved = [{"name": c.name, "displacement": c.displacement, "displacement_z": c.displacement_z,
                      "rotation": c.rotation, "rotation_z": c.rotation_z, "gain_change": c.gain_change, "gain_z": c.gain_z}
                     for c in diff.moved]
            summary = {"n_compared": diff.summary.n_compared, "n_moved": diff.summary.n_moved,
                       "n_excluded": diff.summary.n_excluded, "z_threshold": z_threshold}
            self._publish("calibration.moved_sensors", device, version=version, against=against, summary=summary, moved=moved)
