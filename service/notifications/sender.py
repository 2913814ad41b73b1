"""The notifications room's sender: per webhook, a bounded queue of events drained by a thread of its own.

Each event is POSTed as JSON; a transport error, a timeout, a 408, a 429 or a
5xx is retried after a pause that doubles each time (``backoff``,
``2 * backoff``, ...) until ``attempts`` tries are used, then the event is
dropped with a logged error; any other answer ends it. A webhook's events
wait in a heap by due time, and each webhook has its own thread, so one that
is down or hangs delays only its own events. ``submit`` never blocks and
never raises: when ``capacity`` events already wait for a webhook, the new
one is dropped there and logged. The threads are daemons: events still
waiting when the process ends are lost (the audit trail stays the record of
what happened).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from urllib.parse import urlsplit

import httpx

log = logging.getLogger("megcal.notifications")

# Answers worth trying again: the webhook is busy or failing, not refusing the event.
RETRIED = frozenset({408, 429}) | frozenset(range(500, 600))


class Webhook:
    """Delivers events to one URL from a thread of its own; see the module's docstring."""

    def __init__(self, url: str, *, attempts: int, backoff: float, timeout: float, capacity: int = 1000) -> None:
        self.url, self.attempts, self.backoff, self.capacity = url, attempts, backoff, capacity
        # Logs name the host only: a webhook's path or query often holds its secret.
        self.host = urlsplit(url).netloc.rpartition("@")[2]
        self._http = httpx.Client(timeout=timeout, headers={"User-Agent": "megcal-notifications"})
        self._due: list[tuple[float, int, dict, int]] = []  # (due, order, event, attempt)
        self._order = itertools.count()
        self._wake = threading.Condition()
        threading.Thread(target=self._run, name=f"megcal-notify {self.host}", daemon=True).start()

    def submit(self, event: dict) -> bool:
        """Queue ``event``; False (and a logged warning) if ``capacity`` events wait already."""
        with self._wake:
            if len(self._due) >= self.capacity:
                log.warning("notification %s %s to %s dropped: %d are waiting already",
                            event.get("event"), event.get("id"), self.host, len(self._due))
                return False
            heapq.heappush(self._due, (time.monotonic(), next(self._order), event, 1))
            self._wake.notify()
        return True

    def _run(self) -> None:
        while True:
            _, _, event, attempt = self._next()
            failure = self._post(event)
            if failure is None:
                continue
            if attempt >= self.attempts:
                log.error("notification %s %s to %s dropped after %d tries: %s",
                          event["event"], event["id"], self.host, attempt, failure)
                continue
            pause = self.backoff * 2 ** (attempt - 1)
            log.warning("notification %s to %s failed (%s); try %d in %.1f s", event["event"], self.host, failure, attempt + 1, pause)
            with self._wake:
                heapq.heappush(self._due, (time.monotonic() + pause, next(self._order), event, attempt + 1))

    def _next(self) -> tuple[float, int, dict, int]:
        """The next delivery, once it is due."""
        with self._wake:
            while not self._due or self._due[0][0] > time.monotonic():
                self._wake.wait(self._due[0][0] - time.monotonic() if self._due else None)
            return heapq.heappop(self._due)

    def _post(self, event: dict) -> str | None:
        """None once the webhook has the event (or refused it for good); else why to try again."""
        try:
            response = self._http.post(self.url, json=event)
        except httpx.HTTPError as exc:
            return f"{type(exc).__name__}: {exc}"
        except Exception:  # not the webhook's doing: trying again would fail the same way
            log.exception("notification %s %s to %s not sent", event.get("event"), event.get("id"), self.host)
            return None
        if response.status_code in RETRIED:
            return f"HTTP {response.status_code}"
        if response.is_error:
            log.error("notification %s %s refused by %s: HTTP %d, not retried",
                      event["event"], event["id"], self.host, response.status_code)
        return None
