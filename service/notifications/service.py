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
the worker process, so an event is announced once per transition. They only
queue the event on this process's :class:`~.sender.Webhook` of each URL (made
on first use from this process's MEGCAL_NOTIFY_* settings); nothing here raises into
a job or waits on a webhook.
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from functools import cache

from megcal_core.contract import GeometryDocument

from ..calibrations.diff import diff_documents
from ..calibrations.service import diff_criteria
from ..db import utcnow
from ..settings import Settings
from .sender import Webhook

log = logging.getLogger("megcal.notifications")

_webhooks: dict[int, tuple[Webhook, ...]] = {}  # by process id: a forked process starts threads of its own
_webhooks_lock = threading.Lock()


@cache
def _settings() -> Settings:
    return Settings()


def enabled() -> bool:
    """Whether MEGCAL_NOTIFY_URLS names any webhook (False, logged, if the settings do not read)."""
    try:
        return bool(_settings().notify_targets)
    except Exception:
        log.exception("notifications are off: the MEGCAL_NOTIFY_* settings do not read")
        return False


def _this_process_webhooks() -> tuple[Webhook, ...]:
    settings = _settings()
    with _webhooks_lock:
        webhooks = _webhooks.get(os.getpid())
        if webhooks is None:
            webhooks = _webhooks[os.getpid()] = tuple(
                Webhook(url, attempts=settings.notify_attempts, backoff=settings.notify_backoff_seconds,
                        timeout=settings.notify_timeout_seconds)
                for url in settings.notify_targets
            )
        return webhooks


def _publish(kind: str, device: str, **fields) -> None:
    """Queue one event for every webhook; never raises."""
    if not enabled():
        return
    try:
        event = {"event": kind, "id": uuid.uuid4().hex, "at": utcnow().isoformat(), "device": device, **fields}
        for webhook in _this_process_webhooks():
            webhook.submit(event)
    except Exception:
        log.exception("notification %s of device %s not queued", kind, device)


def job_failed(*, device: str, job: str, session: str, error: str) -> None:
    _publish("job.failed", device, job=job, session=session, error=error)


def version_made(
    *, device: str, version: int, job: str, session: str, document: GeometryDocument,
    active: tuple[int, GeometryDocument] | None,
) -> None:
    """Announce what a new version needs: review (a gate failed), a look at sensors that moved against ``active``."""
    if not document.passed:
        reasons = [g.message for g in document.gates if not g.passed]
        _publish("calibration.needs_review", device, version=version, job=job, session=session, reasons=reasons)
    if active is None or not enabled():
        return
    try:
        z_threshold, floors = diff_criteria(_settings())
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
        _publish("calibration.moved_sensors", device, version=version, against=against, summary=summary, moved=moved)
