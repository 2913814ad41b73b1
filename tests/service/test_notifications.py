"""Notifications (issue 15): webhooks hear of a failed job, a version that needs review and sensors that moved, once each.

A server of its own, one worker, MEGCAL_NOTIFY_URLS naming four real HTTP
receivers on loopback (http.server in this process): one that answers 200,
one that answers 503 twice before it takes an event, one that holds every
request past the client's timeout, and a port where nothing listens.

The device's first cooldown (seed 1) is active; then a session whose stored
recordings were corrupted on disk fails, and a cooldown of seed 0 with 16
flat channels (which fails a quality gate, and whose simulated sensors sit
elsewhere: the simulation draws each seed's true geometry within a 2 cm cube)
needs review and has moved sensors against version 1.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from datetime import datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from databases import fresh_database
from http_helpers import (
    admin_token, cooldown, device_of, register, simulated_session, start_server, stop_server, upload_all, wait_for_job,
)

from megcal_core.simulate import Faults, simulate_session

BACKOFF = 0.2  # s, MEGCAL_NOTIFY_BACKOFF_SECONDS: retries at +0.2, +0.4 s
TIMEOUT = 2.0  # s, MEGCAL_NOTIFY_TIMEOUT_SECONDS; the holding receiver keeps each request longer
HOLD = 3.0


class Receiver:
    """A webhook on a free loopback port: keeps (arrival time, JSON body) of every POST.

    It answers each try of an event (by its id) with the next of ``answers``
    (then 200), after holding it ``hold`` s.
    """

    def __init__(self, *, answers: tuple[int, ...] = (), hold: float = 0.0) -> None:
        self.requests: list[tuple[float, dict]] = []
        self._answers, self._tries, self._lock = answers, {}, threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with receiver._lock:
                    receiver.requests.append((time.monotonic(), body))
                    tried = receiver._tries[body.get("id")] = receiver._tries.get(body.get("id"), 0) + 1
                    status = receiver._answers[tried - 1] if tried <= len(receiver._answers) else 200
                time.sleep(hold)
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args) -> None:
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        threading.Thread(target=self._server.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}/hook"

    def events(self) -> list[dict]:
        with self._lock:
            return [body for _, body in self.requests]

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()


def _unused_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _until(predicate, what: str, timeout: float = 60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(receivers by name, the server's log, the jobs) after the three cooldowns."""
    good, flaky, holding = Receiver(), Receiver(answers=(503, 503)), Receiver(hold=HOLD)
    down = f"http://127.0.0.1:{_unused_port()}/hook"
    urls = ",".join([good.url, flaky.url, holding.url, down])
    with fresh_database("notify") as url:
        server, process = start_server(
            tmp_path_factory.mktemp("notify"), "--print-admin-token", workers="1", notify_urls=urls,
            notify_attempts="3", notify_backoff_seconds=str(BACKOFF), notify_timeout_seconds=str(TIMEOUT),
            **({"database_url": url} if url else {}),
        )
        try:
            with server.client(admin_token(server)) as client:
                jobs = _three_cooldowns(client, server, tmp_path_factory)
            yield {"good": good, "flaky": flaky, "holding": holding}, server.log, jobs
        finally:
            stop_server(process)
            for r in (good, flaky, holding):
                r.close()


def _three_cooldowns(client, server, tmp_path_factory) -> dict:
    active = simulated_session(tmp_path_factory, seed=1)
    device = device_of(active)
    cooldown(client, active)  # version 1, active: the first version announces nothing
    broken = simulated_session(tmp_path_factory, device_id=device, seed=1)
    review = simulated_session(tmp_path_factory, device_id=device, seed=0, faults=Faults(flat_channels=tuple(range(16))))
    before = set((server.data_dir / "blobs").iterdir())
    broken_id = register(client, broken)
    upload_all(client, broken_id, broken)
    for blob in set((server.data_dir / "blobs").iterdir()) - before:
        blob.write_bytes(b"the disk lost this recording")
    review_id = register(client, review)
    upload_all(client, review_id, review)
    # Queued back to back for the one worker: the second starts as the first ends, whatever the webhooks do.
    failing = client.post(f"/v1/sessions/{broken_id}/calibrate").json()["job"]
    reviewed = client.post(f"/v1/sessions/{review_id}/calibrate").json()["job"]
    jobs = {"device": device, "failed": wait_for_job(client, failing), "review": wait_for_job(client, reviewed)}
    [item] = [i for i in client.get(f"/v1/devices/{device}/calibrations").json()["items"] if i["version"] == 2]
    return jobs | {"review_reasons": item["reasons"]}


def _when(job: dict, key: str) -> datetime:
    return datetime.fromisoformat(job[key])


def test_a_failing_job_and_a_version_needing_review_each_arrive_once(world):
    receivers, _, jobs = world
    failed, review = jobs["failed"], jobs["review"]
    assert failed["status"] == "failed" and review["status"] == "succeeded"
    assert review["calibration"]["version"] == 2
    good = receivers["good"]
    events = _until(lambda: e if len(e := good.events()) >= 3 else None, "three events at the receiver")
    # The flaky receiver takes its last event after two retries: by then every event has been sent everywhere.
    _until(lambda: len(receivers["flaky"].events()) >= 5, "the flaky receiver's retried deliveries")
    assert [e["event"] for e in good.events()] == ["job.failed", "calibration.needs_review", "calibration.moved_sensors"]
    job_failed, needs_review, moved = events
    assert (job_failed["device"], job_failed["job"]) == (jobs["device"], failed["id"])
    assert job_failed["error"] == failed["error"] and job_failed["error"]
    assert (needs_review["version"], needs_review["job"]) == (2, review["id"])
    assert needs_review["reasons"] == jobs["review_reasons"] and needs_review["reasons"]  # the failed gates
    assert len({e["id"] for e in events}) == 3


def test_sensors_that_moved_against_the_active_version_are_announced(world):
    receivers, _, jobs = world
    moved = _until(lambda: next((e for e in receivers["good"].events() if e["event"] == "calibration.moved_sensors"), None),
                   "the moved-sensors event")
    assert (moved["version"], moved["against"]) == (2, 1)
    # Independent of the engine: the simulation's true positions for seeds 0 and 1 (same nominal helmet).
    truth = {seed: simulate_session(40, seed=seed, duration=0.1).truth.sensors for seed in (0, 1)}
    true_shift = np.linalg.norm(truth[0].positions - truth[1].positions, axis=1)
    names = list(truth[0].names)
    assert true_shift.min() > 1e-3  # every sensor truly moved by over 1 mm, some 30 sd of the fit
    summary = moved["summary"]
    assert summary["n_compared"] + summary["n_excluded"] == len(names)
    assert summary["n_moved"] == summary["n_compared"] == len(moved["moved"]) > 0  # each compared one is reported
    # The default criteria (MEGCAL_DIFF_*): z above 5 and a change above its floor (0.1 mm for a position).
    assert all(m["name"] in names and m["displacement_z"] > 5 and m["displacement"] > 1e-4 for m in moved["moved"])
    assert summary["z_threshold"] == 5.0


def test_webhooks_that_fail_are_retried_with_backoff_and_never_hold_up_the_worker(world):
    receivers, log, jobs = world
    # The one worker claimed the second job at once, though a webhook held each request for TIMEOUT s.
    gap = (_when(jobs["review"], "started_at") - _when(jobs["failed"], "finished_at")).total_seconds()
    assert gap < TIMEOUT, gap
    def delivered():  # each event's three tries, in whatever order the two events interleave
        r = list(receivers["flaky"].requests)
        events = [body["event"] for _, body in r]
        return r if events.count("job.failed") >= 3 and events.count("calibration.needs_review") >= 3 else None

    flaky = _until(delivered, "flaky deliveries")
    for name in ("job.failed", "calibration.needs_review"):
        tries = [t for t, body in flaky if body["event"] == name]
        assert len(tries) == 3  # 503, 503, then taken, and never sent again
        assert tries[1] - tries[0] >= BACKOFF and tries[2] - tries[1] >= 2 * BACKOFF  # the pause doubles
    # the same event again after its timeout (another event may have been sent between the two tries)
    def retried():
        ids = [body["id"] for body in receivers["holding"].events()]
        return next((i for i in ids if ids.count(i) >= 2), None)

    assert _until(retried, "a retry at the holding webhook", timeout=3 * (TIMEOUT + HOLD))
    assert "failed (ConnectError" in log.read_text()  # the webhook where nothing listens, retried


def test_a_full_queue_drops_the_event_at_once_and_says_so(caplog):
    """submit never waits: with the thread held by a slow webhook and ``capacity`` events waiting, the next is refused."""
    from service.notifications.sender import Webhook

    slow = Receiver(hold=1.0)
    try:
        webhook = Webhook(slow.url, attempts=1, backoff=BACKOFF, timeout=TIMEOUT, capacity=2)
        assert webhook.submit({"event": "e", "id": "1"})
        _until(lambda: slow.events(), "the first event to be in flight", timeout=10)
        started = time.monotonic()
        accepted = [webhook.submit({"event": "e", "id": str(k)}) for k in (2, 3, 4)]
        assert accepted == [True, True, False] and time.monotonic() - started < 0.1
        assert "notification e 4 to 127.0.0.1" in caplog.text and "dropped" in caplog.text
        assert webhook.host == slow.url.removeprefix("http://").removesuffix("/hook")  # logs never show the path
    finally:
        slow.close()


def test_a_webhook_that_is_not_an_http_url_is_refused_at_start():
    from pydantic import ValidationError

    from service.settings import Settings

    assert Settings(notify_urls=" http://a.example/x ,https://b.example ").notify_targets == ("http://a.example/x", "https://b.example")
    with pytest.raises(ValidationError, match="MEGCAL_NOTIFY_URLS holds 'ftp://c.example'.*http:// or https://"):
        Settings(notify_urls="http://a.example,ftp://c.example")


def test_a_notifier_sends_to_the_webhooks_of_the_settings_it_is_given(monkeypatch):
    """The worker's own settings, not this process's environment, say where events go."""
    from service.notifications.service import Notifier
    from service.settings import Settings

    monkeypatch.delenv("MEGCAL_NOTIFY_URLS", raising=False)
    receiver = Receiver()
    try:
        assert not Notifier(Settings(notify_urls="")).enabled
        notifier = Notifier(Settings(notify_urls=receiver.url, notify_attempts=1))
        assert notifier.enabled
        notifier.job_failed(device="dev-1", job="job_1", session="ses_1", error="why")
        (event,) = _until(receiver.events, "the event at the webhook", timeout=10)
        assert (event["event"], event["device"], event["job"], event["error"]) == ("job.failed", "dev-1", "job_1", "why")
    finally:
        receiver.close()
