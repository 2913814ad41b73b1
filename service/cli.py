"""The ``megcal`` command line.

Each subcommand is one ``_add_<name>`` function that registers its parser
and points it at its handler; :func:`build_parser` lists them. Everything
heavy (the service, mne, matplotlib, pydantic-settings) is imported inside
the handler that uses it, so that ``megcal --help`` and an offline
``megcal calibrate`` start fast (``bench/cli.py`` measures it).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

from megcal_core.errors import SessionError


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except Exception as exc:
        if not _is_user_error(exc):
            raise
        print(f"megcal: {exc}", file=sys.stderr)
        return 1


def _is_user_error(exc: Exception) -> bool:
    """A refusal to print plainly: a session error, a problem, or the server's answer."""
    if isinstance(exc, SessionError):
        return True
    # Only a module that was imported can have raised its exception; importing
    # them here would cost the start-up time the lazy imports save.
    refusals = [("errors", "Problem"), ("client", "ApiError"), ("pipeline_client", "ApiError"), ("bids_export", "ExportError")]
    return any(
        (module := sys.modules.get(f"{__package__}.{name}")) is not None and isinstance(exc, getattr(module, kind))
        for name, kind in refusals
    )


def _settings():
    from .settings import Settings

    return Settings()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="megcal", description="Calibrate MEG helmets: the service and its tools.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # Service commands.
    _add_serve(commands)
    _add_worker(commands)
    _add_keys(commands)
    _add_upload(commands)
    _add_calibrate_session(commands)
    _add_jobs(commands)
    _add_versions(commands)
    _add_activate(commands)
    _add_export_bids(commands)
    _add_device(commands)
    # Engine commands: no server, no database.
    _add_plan_drive(commands)
    _add_simulate(commands)
    _add_calibrate(commands)
    return parser


# ---------------------------------------------------------------- serve


def _add_serve(commands) -> None:
    p = commands.add_parser("serve", help="migrate, start MEGCAL_WORKERS workers, serve the API")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--print-admin-token", action="store_true", help="create a new admin key and print its token")
    p.set_defaults(func=_serve)


def _serve(args) -> int:
    import uvicorn

    from .app import create_app
    from .db import run_migrations

    settings = _settings()
    _log_to_stderr()
    # Bind first: a busy port ends here, before any worker starts or any token is minted.
    try:
        sock = socket.create_server((args.host, args.port))
    except OSError as exc:
        print(f"megcal: cannot listen on {args.host}:{args.port}: {exc.strerror or exc}; "
              f"is another server running there? (make run PORT=... picks another port)", file=sys.stderr)
        return 1
    run_migrations(settings.sqlalchemy_url)
    server = uvicorn.Server(uvicorn.Config(
        create_app(settings), host=args.host, port=args.port, access_log=settings.access_log, log_level="info",
        # X-Forwarded-* only from the proxies named in MEGCAL_FORWARDED_ALLOW_IPS (none by default)
        proxy_headers=bool(settings.forwarded_allow_ips), forwarded_allow_ips=settings.forwarded_allow_ips or None,
    ))
    if args.print_admin_token:
        threading.Thread(target=_admin_token_once_up, args=(server, settings, args), daemon=True).start()
    workers = [
        subprocess.Popen([sys.executable, "-m", "service.cli", "worker", "--exit-with-parent"])
        for _ in range(settings.workers)
    ]
    # uvicorn re-raises the SIGTERM it shut down on once it is done; make that
    # an exception, so that the workers are stopped below rather than orphaned.
    signal.signal(signal.SIGTERM, _raise_system_exit)
    try:
        server.run(sockets=[sock])
    finally:
        for worker in workers:
            worker.terminate()
        for worker in workers:
            try:
                worker.wait(timeout=30)
            except subprocess.TimeoutExpired:
                worker.kill()
    return 0


def _admin_token_once_up(server, settings, args) -> None:
    """Mint an admin key once the server answers, and print its token last and plainly."""
    from .auth.permissions import Role
    from .auth.service import create_key
    from .db import Database

    while not server.started:
        if server.should_exit:
            return
        time.sleep(0.05)
    db = Database(settings.sqlalchemy_url)
    name = f"admin-{datetime.now(UTC):%Y%m%dT%H%M%S}"
    with db.write() as session:
        token = create_key(session, name=name, role=Role.admin)
    db.dispose()
    print(f"\nmegcal is up at http://{args.host}:{args.port}/ (database {_safe_url(settings.sqlalchemy_url)})\n"
          f"admin key {name!r}; its token (shown once) is the next line:\n{token}", flush=True)


def _safe_url(url: str) -> str:
    """A database URL without its password, for messages."""
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def _raise_system_exit(signum, _frame) -> None:
    raise SystemExit(128 + signum)


# --------------------------------------------------------------- worker


def _add_worker(commands) -> None:
    p = commands.add_parser("worker", help="run one worker: claim and run calibration jobs")
    p.add_argument("--exit-with-parent", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=_worker)


def _worker(args) -> int:
    from .worker import Worker

    _log_to_stderr()
    # The schema is `megcal serve`'s to migrate; a worker only uses it.
    parent = os.getppid() if args.exit_with_parent else None
    Worker(_settings(), parent_pid=parent).run_forever()
    return 0


# ----------------------------------------------------------------- keys


def _add_keys(commands) -> None:
    p = commands.add_parser("keys", help="create, list and revoke API keys")
    keys = p.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    create = keys.add_parser("create", help="create a key; its token is printed once, on the last line")
    create.add_argument("--role", required=True, choices=["pipeline", "technician", "admin"])
    create.add_argument("--name", required=True)
    create.set_defaults(func=_keys_create)
    keys.add_parser("list", help="list keys (never their tokens)").set_defaults(func=_keys_list)
    revoke = keys.add_parser("revoke", help="revoke a key; every server refuses it within 0.5 s")
    revoke.add_argument("name")
    revoke.set_defaults(func=_keys_revoke)


def _key_db(announce: bool = False):
    """The database keys live in; with ``announce``, say which one, and warn when it is new."""
    from sqlalchemy.engine import make_url

    from .db import Database, run_migrations

    settings = _settings()
    url = make_url(settings.sqlalchemy_url)
    new = url.get_backend_name() == "sqlite" and not Path(url.database or "").exists()
    run_migrations(settings.sqlalchemy_url)
    if announce:
        print(f"database: {_safe_url(settings.sqlalchemy_url)}")
    if new:
        print(f"megcal: warning: there was no database at {url.database}, so a new, empty one was made; "
              "a server started with another MEGCAL_DATA_DIR (or from another directory) will not know this key "
              "and will answer 401. Run this where the server runs, with its MEGCAL_DATA_DIR.", file=sys.stderr)
    return Database(settings.sqlalchemy_url)


def _keys_create(args) -> int:
    from .auth.permissions import Role
    from .auth.service import create_key

    db = _key_db(announce=True)
    with db.write() as session:
        token = create_key(session, name=args.name, role=Role(args.role))
    db.dispose()
    print(f"created key {args.name!r} with role {args.role}; its token is shown once, below")
    print(token)
    return 0


def _keys_list(args) -> int:
    from .auth.service import list_keys

    db = _key_db()
    with db.read() as session:
        keys = list_keys(session)
    db.dispose()
    print(f"{'NAME':<32} {'ROLE':<11} {'CREATED':<20} REVOKED")
    for key in keys:
        revoked = f"{key.revoked_at:%Y-%m-%d %H:%M:%S}" if key.revoked_at else "-"
        print(f"{key.name:<32} {key.role:<11} {key.created_at:%Y-%m-%d %H:%M:%S}  {revoked}")
    return 0


def _keys_revoke(args) -> int:
    from .auth.service import revoke_key

    db = _key_db()
    with db.write() as session:
        revoke_key(session, args.name)
    db.dispose()
    print(f"revoked key {args.name!r}")
    return 0


# --------------------------------------------------------------- upload


def _add_upload(commands) -> None:
    p = commands.add_parser("upload", help="send a session directory to a server")
    p.add_argument("directory", type=Path)
    _add_server_arguments(p)
    p.add_argument("--no-activate", action="store_true", help="keep the result a candidate even if it passes")
    p.add_argument("--calibrate", action="store_true", help="start the calibration once every recording is up")
    p.add_argument("--wait", action="store_true", help="with --calibrate: follow the job to its end")
    p.set_defaults(func=_upload)


def _upload(args) -> int:
    with _client(args) as client:
        session_id = client.upload_session(args.directory, activate=not args.no_activate)
        print(f"session {session_id}: every recording uploaded")
        if not args.calibrate:
            return 0
        return _queue_and_follow(client, session_id, args.wait)


def _queue_and_follow(client, session_id: str, wait: bool) -> int:
    """Queue a session's calibration; with ``wait``, follow the job and print the version it made."""
    job_id = client.calibrate(session_id)
    print(f"job {job_id} queued")
    if not wait:
        return 0
    job = client.wait(job_id)
    if job["status"] != "succeeded":
        print(f"megcal: job {job_id} {job['status']}: {job['error']}", file=sys.stderr)
        return 1
    ref = job["calibration"]
    version = client.request("GET", f"/v1/devices/{ref['device']}/calibrations/{ref['version']}").json()
    print(f"device {ref['device']} version {ref['version']}: {version['status']}")
    for reason in version.get("reasons") or []:
        print(f"  {reason}")
    return 0


def _add_server_arguments(p) -> None:
    """``--server`` and ``--token``, defaulting to ``$MEGCAL_SERVER`` and ``$MEGCAL_TOKEN``."""
    server, token = os.environ.get("MEGCAL_SERVER"), os.environ.get("MEGCAL_TOKEN")
    p.add_argument("--server", default=server, required=server is None,
                   help="e.g. http://127.0.0.1:8000 (default $MEGCAL_SERVER)")
    p.add_argument("--token", default=token, required=token is None,
                   help="an API key's token (default $MEGCAL_TOKEN, which keeps it out of ps and shell history)")


def _client(args, progress: bool = True):
    from .client import Client

    return Client(args.server, args.token, progress=progress)


# ------------------------------------------- calibrate-session, jobs, versions, activate


def _add_calibrate_session(commands) -> None:
    p = commands.add_parser("calibrate-session", help="queue the calibration of a session already uploaded")
    p.add_argument("session", help="the session id")
    p.add_argument("--wait", action="store_true", help="follow the job to its end")
    _add_server_arguments(p)
    p.set_defaults(func=_online(lambda client, args: _queue_and_follow(client, args.session, args.wait), progress=True))


def _add_jobs(commands) -> None:
    p = commands.add_parser("jobs", help="look at calibration jobs")
    jobs = p.add_subparsers(dest="jobs_command", required=True, metavar="ACTION")
    show = jobs.add_parser("show", help="a job's status, stage, progress and error")
    show.add_argument("job", help="the job id")
    _add_server_arguments(show)
    show.set_defaults(func=_online(_jobs_show))


def _jobs_show(client, args) -> int:
    job = client.request("GET", f"/v1/jobs/{args.job}").json()
    ref = job["calibration"]
    rows = [("job", job["id"]), ("session", job["session"]), ("status", job["status"]),
            ("stage", job["stage"] or "-"), ("progress", f"{job['progress']:.0%}"), ("attempts", job["attempts"]),
            ("created", job["created_at"]), ("started", job["started_at"] or "-"), ("finished", job["finished_at"] or "-"),
            ("version", f"{ref['device']} version {ref['version']}" if ref else "-"), ("error", job["error"] or "-")]
    for label, value in rows:
        print(f"{label:<9} {value}")
    return 0


def _add_versions(commands) -> None:
    p = commands.add_parser("versions", help="a device's calibration versions, newest first")
    p.add_argument("device", help="the device id")
    _add_server_arguments(p)
    p.set_defaults(func=_online(_versions))


def _versions(client, args) -> int:
    cursor = None
    while True:
        page = client.request("GET", f"/v1/devices/{args.device}/calibrations", params={"cursor": cursor} if cursor else None).json()
        if cursor is None:
            print(f"{'VERSION':<8} {'STATUS':<13} {'ACTIVE':<7} {'CREATED':<33} SESSION")
        for item in page["items"]:
            active = "yes" if item["active"] else ""
            print(f"{item['version']:<8} {item['status']:<13} {active:<7} {item['created_at']:<33} {item['session']}")
        if not (cursor := page["next"]):
            return 0


def _add_activate(commands) -> None:
    p = commands.add_parser("activate", help="make a version the active one (an admin's token)")
    p.add_argument("device", help="the device id")
    p.add_argument("version", type=int)
    p.add_argument("--reason", required=True, help="why; kept in the audit trail")
    _add_server_arguments(p)
    p.set_defaults(func=_online(_activate))


def _activate(client, args) -> int:
    path = f"/v1/devices/{args.device}/calibrations/{args.version}/activate"
    r = client.request("POST", path, json={"reason": args.reason}).json()
    previous = f"version {r['previous']}" if r["previous"] is not None else "no version"
    print(f"device {r['device']}: version {r['version']} is active ({previous} was)")
    return 0


# ----------------------------------------------------------- export-bids


def _add_export_bids(commands) -> None:
    p = commands.add_parser(
        "export-bids", help="write a device's fine-calibration file into a BIDS dataset, with megcal's sidecar beside it"
    )
    p.add_argument("--device", required=True, help="the device id")
    p.add_argument("--bids-root", required=True, type=Path, help="the BIDS dataset's root (made if missing)")
    p.add_argument("--subject", required=True, help="the BIDS subject label, without 'sub-'")
    p.add_argument("--session", help="the BIDS session label, without 'ses-'")
    p.add_argument("--at", type=_aware_datetime, help="the calibration active at this ISO 8601 time with its zone "
                   "(e.g. 2026-03-01T10:00:00Z); default: the active one now")
    _add_server_arguments(p)
    p.set_defaults(func=_export_bids)


def _aware_datetime(text: str) -> datetime:
    try:
        value = datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an ISO 8601 time: {text!r} (e.g. 2026-03-01T10:00:00Z)") from None
    if value.tzinfo is None:
        raise argparse.ArgumentTypeError(f"{text!r} has no time zone; add one, e.g. Z or +01:00")
    return value


def _export_bids(args) -> int:
    import httpx

    from .bids_export import ExportError, export_bids
    from .pipeline_client import Client

    with Client(args.server, args.token) as client:
        try:
            dat, sidecar = export_bids(
                client, args.device, args.bids_root, subject=args.subject, session=args.session, at=args.at
            )
        except httpx.TransportError as exc:
            raise ExportError(f"cannot reach the server at {client.url} ({exc or type(exc).__name__})") from exc
    print(f"wrote {dat}")
    print(f"wrote {sidecar}")
    return 0


def _online(handler, progress: bool = False):
    """A subcommand handler of ``(client, args)``, given a client of ``--server`` with ``--token``."""

    def run(args) -> int:
        with _client(args, progress=progress) as client:
            return handler(client, args)

    return run


# --------------------------------------------------------------- device


def _add_device(commands) -> None:
    p = commands.add_parser("device", help="build devices from FIF files or MNE's canonical layouts")
    device = p.add_subparsers(dest="device_command", required=True, metavar="ACTION")
    imp = device.add_parser(
        "import",
        help="a device from a FIF file's info['chs'] (or --canonical); prints its JSON, or registers it with --server",
    )
    source = imp.add_mutually_exclusive_group(required=True)
    source.add_argument("file", nargs="?", type=Path, help="a FIF file (raw or any file with measurement info)")
    source.add_argument("--canonical", choices=("neuromag", "ctf151", "ctf275"), help="MNE's canonical sensor layout")
    imp.add_argument("--id", required=True, help="the device id")
    imp.add_argument("--name", default="", help="the device's name")
    imp.add_argument("--server", default=os.environ.get("MEGCAL_SERVER"),
                     help="register the device on this server instead of printing it (default $MEGCAL_SERVER)")
    imp.add_argument("--token", default=os.environ.get("MEGCAL_TOKEN"), help="with --server: a technician's token (default $MEGCAL_TOKEN)")
    imp.set_defaults(func=_device_import)


def _device_import(args) -> int:
    from pydantic import ValidationError

    from megcal_core import fif

    if args.server and not args.token:
        print("megcal: --server needs --token", file=sys.stderr)
        return 2
    try:
        if args.canonical:
            device = fif.canonical_device(args.canonical, args.id)
            if args.name:
                device = device.model_copy(update={"name": args.name})
        else:
            import mne

            if not args.file.is_file():
                print(f"megcal: {args.file}: file not found", file=sys.stderr)
                return 1
            device = fif.device_from_info(mne.io.read_info(args.file, verbose="error"), args.id, name=args.name)
    except (ValidationError, ValueError, OSError) as exc:
        print(f"megcal: cannot build device {args.id!r}: {exc}", file=sys.stderr)
        return 1
    if not args.server:
        print(device.model_dump_json(indent=2))
        return 0
    with _client(args, progress=False) as client:
        r = client.request("POST", "/v1/devices", content=device.model_dump_json(), headers={"Content-Type": "application/json"})
    print(f"device {device.id}: {len(device.channels)} channels, {'registered' if r.status_code == 201 else 'registered already'}")
    return 0


# ----------------------------------------------------------- plan-drive


def _add_plan_drive(commands) -> None:
    p = commands.add_parser("plan-drive", help="propose the frequencies that drive the coils at once, and the accuracy they buy")
    p.add_argument("--coils", type=int, default=31, help="coils of the calibrator (default 31)")
    p.add_argument("--sfreq", type=float, required=True, help="sampling frequency, Hz")
    p.add_argument("--duration", type=float, required=True, help="seconds of each block's recording")
    p.add_argument("--blocks", type=int, default=1, help="recordings to split the coils over (default 1: all at once)")
    p.add_argument("--line-frequency", type=float, help="the lab's mains, Hz (default: keep clear of 50 and 60 Hz and their harmonics)")
    p.add_argument("--corner", type=float, default=3.0, help="1/f corner of the sensors' noise, Hz (default 3)")
    p.add_argument("--noise", type=float, default=1.1e-13, help="white noise per sample for the expected sd, T (default 1.1e-13)")
    p.set_defaults(func=_plan_drive)


def _plan_drive(args) -> int:
    """The design as JSON on stdout (``{"blocks": [...]}``, for session.json or ``simulate --design``);
    its session time and expected accuracy on stderr, beside coil by coil's."""
    import json

    from megcal_core.plan import expected_position_sd, plan_drive

    try:
        blocks = plan_drive(args.coils, args.sfreq, args.duration, n_blocks=args.blocks,
                            line_frequency=args.line_frequency, corner=args.corner)
        sd = expected_position_sd(blocks, args.sfreq, noise=args.noise)
    except ValueError as exc:
        raise SessionError(f"plan-drive: {exc}") from None
    print(json.dumps({"blocks": [b.model_dump(exclude_none=True) for b in blocks]}, indent=2))
    session = sum(b.duration for b in blocks)
    print(f"plan-drive: {len(blocks)} block(s) of {args.duration:g} s, {session:g} s of recording in all "
          f"(coil by coil at {args.duration:g} s per coil: {args.coils * args.duration:g} s); "
          f"expected position sd of a typical sensor {sd * 1e6:.2f} um "
          f"(nominal 306-magnetometer helmet, {args.noise:g} T noise per sample)", file=sys.stderr)
    return 0


# ------------------------------------------------------------- simulate


def _add_simulate(commands) -> None:
    p = commands.add_parser("simulate", help="write a synthetic session directory and its truth.json")
    p.add_argument("directory", type=Path)
    p.add_argument("--sensors", type=int, default=306, help="point magnetometers on the helmet (default 306)")
    p.add_argument("--device", metavar="FILE|canonical:SYSTEM",
                   help="simulate this helmet instead: a device JSON, a FIF file's channels, or "
                        "canonical:neuromag (ctf151, ctf275), MNE's canonical layout")
    p.add_argument("--noise", type=float, default=1.1e-13, help="white noise per sample, T (default 1.1e-13)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=10.0, help="seconds of each recording (default 10)")
    p.add_argument("--sfreq", type=float, default=1000.0, help="sampling frequency, Hz")
    p.add_argument("--drive-frequency", type=float, default=12.5, help="Hz, coil by coil")
    design = p.add_mutually_exclusive_group()
    design.add_argument("--blocks", type=int, metavar="N", help="drive the coils in N blocks as plan-drive proposes (default: coil by coil)")
    design.add_argument("--design", type=Path, metavar="FILE", help="drive the blocks of this JSON (plan-drive's output, or a session's blocks)")
    p.add_argument("--unknown-phase", action="store_true", help="leave the drive phases out of session.json")
    p.add_argument("--float64", action="store_true", help="write float64 recordings (default float32, half the size)")
    faults = p.add_argument_group("lab faults", "what real recordings carry; all off by default")
    faults.add_argument("--offset", type=float, default=0.0, help="scale of per-channel DC offsets, T")
    faults.add_argument("--drift", type=float, default=0.0, help="scale of a linear drift over each recording, T")
    faults.add_argument("--mains", type=float, default=0.0, help="mains amplitude, T")
    faults.add_argument("--mains-frequency", type=float, default=50.0, help="Hz (default 50)")
    faults.add_argument("--mains-harmonics", type=float, nargs="+", default=[1.0], metavar="REL",
                        help="amplitude of harmonics 1, 2, ... relative to --mains (default 1)")
    faults.add_argument("--line", type=_frequency_amplitude, action="append", default=[], metavar="HZ:T",
                        help="a stationary narrowband line, e.g. 16.7:1e-11 (repeatable)")
    faults.add_argument("--noise-corner", type=float, default=0.0, help="1/f corner of the noise, Hz")
    faults.add_argument("--clock-offset", type=float, default=0.0, help="relative error of the drive clock, e.g. 5e-5")
    faults.add_argument("--dead-coil", type=int, action="append", default=[], metavar="K", help="a coil that produces no field (repeatable)")
    faults.add_argument("--flat-channel", type=int, action="append", default=[], metavar="I", help="a channel that reads zero (repeatable)")
    faults.add_argument("--noisy-channel", type=_index_factor, action="append", default=[], metavar="I:FACTOR",
                        help="a channel with FACTOR times the noise, e.g. 20:100 (repeatable)")
    faults.add_argument("--jump-channel", type=int, action="append", default=[], metavar="I", help="a channel with a 0.1 nT flux jump mid-record (repeatable)")
    p.add_argument("--imbalance", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="plant 3-term gradiometer imbalances, sized LOW..HIGH of a pickup loop's response "
                        "to a homogeneous field (e.g. 0.001 0.01)")
    p.set_defaults(func=_simulate)


def _pair(text: str, first, what: str):
    try:
        a, b = text.split(":")
        return first(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}; got {text!r}") from None


def _frequency_amplitude(text: str):
    return _pair(text, float, "HZ:T, e.g. 16.7:1e-11")


def _index_factor(text: str):
    return _pair(text, int, "I:FACTOR, e.g. 20:100")


def _simulate(args) -> int:
    import numpy as np

    from megcal_core.simulate import Faults, simulate_session, write_simulated

    device = _simulated_device(args.device) if args.device else None
    n_sensors = len(device.channels) if device else args.sensors
    faults = Faults(
        offset=args.offset, drift=args.drift, mains=args.mains, mains_frequency=args.mains_frequency,
        mains_harmonics=tuple(args.mains_harmonics), lines=tuple(args.line), noise_corner=args.noise_corner,
        clock_offset=args.clock_offset, dead_coils=tuple(args.dead_coil), flat_channels=tuple(args.flat_channel),
        noisy_channels=dict(args.noisy_channel), jump_channels=tuple(args.jump_channel),
    )
    try:
        sim = simulate_session(
            n_sensors, noise=args.noise, seed=args.seed, duration=args.duration, sfreq=args.sfreq,
            drive_frequency=args.drive_frequency, phase_known=not args.unknown_phase, device=device,
            faults=faults, blocks=_simulated_blocks(args), imbalance=tuple(args.imbalance) if args.imbalance else None,
        )
    except ValueError as exc:  # a design that does not cover the calibrator, or that the session refuses
        raise SessionError(f"simulate: {exc}") from None
    dtype = np.dtype(np.float64 if args.float64 else np.float32)
    n_coils, n_times = len(sim.calibrator.coils), sum(sim.block_times(k) for k in range(len(sim.design)))
    size = n_sensors * n_times * dtype.itemsize
    how = f"{len(sim.design)} blocks" if sim.session.multiplexed else f"{n_coils} coils"
    print(f"writing {args.directory}: {how} x {n_sensors} channels x {n_times // len(sim.design)} samples of {dtype.name}, "
          f"{size / 1e6:.0f} MB", flush=True)
    write_simulated(args.directory, sim, dtype.type)
    print(f"wrote {args.directory}: device {sim.device.id}, truth in truth.json")
    return 0


def _simulated_blocks(args):
    """The block design ``--blocks`` or ``--design`` asks for; None coil by coil."""
    from megcal_core.contract import Block
    from megcal_core.plan import plan_drive

    if args.blocks is not None:
        try:
            return plan_drive(31, args.sfreq, args.duration, n_blocks=args.blocks)
        except ValueError as exc:
            raise SessionError(f"--blocks {args.blocks}: {exc}") from None
    if args.design is None:
        return None
    import json

    try:
        spec = json.loads(args.design.read_text())
        return [Block.model_validate(b) for b in (spec["blocks"] if isinstance(spec, dict) else spec)]
    except (OSError, ValueError, KeyError, TypeError) as exc:  # a ValidationError is a ValueError
        raise SessionError(f"--design {args.design}: expected a JSON object with a list of blocks under \"blocks\" "
                           f"(plan-drive's output): {exc}") from None


def _simulated_device(spec: str):
    """The helmet ``--device`` names: ``canonical:SYSTEM``, a ``.fif`` file, or a device JSON file."""
    from megcal_core import fif
    from megcal_core.contract import Device
    from megcal_core.io import _read_model

    if spec.startswith("canonical:"):
        system = spec.split(":", 1)[1]
        try:
            return fif.canonical_device(system, f"sim-{system}")
        except ValueError as exc:
            raise SessionError(f"--device {spec}: {exc}") from None
    path = Path(spec)
    if not path.is_file():
        raise SessionError(f"--device {spec}: no such file (give a device JSON, a FIF file, or canonical:neuromag)")
    if path.suffix == ".fif":
        import mne

        return fif.device_from_info(mne.io.read_info(path, verbose="error"), f"sim-{path.stem}"[:64])
    return _read_model(path, Device)  # a plain message naming the bad field, as for a session directory


# ------------------------------------------------------------ calibrate


def _add_calibrate(commands) -> None:
    p = commands.add_parser("calibrate", help="calibrate a session directory offline")
    p.add_argument("directory", type=Path)
    p.add_argument("--out", type=Path, required=True, help="where to write the geometry document (JSON)")
    p.add_argument("--method", choices=("lm", "simplex"), default="lm")
    p.set_defaults(func=_calibrate)


def _calibrate(args) -> int:
    from tqdm import tqdm

    from megcal_core.calibrate import calibrate
    from megcal_core.io import load_session_dir, write_json

    loaded = load_session_dir(args.directory)
    fmt = "{desc:<16} {bar} {n_fmt}/{total_fmt} stages {elapsed}"
    start, terminal = time.monotonic(), sys.stderr.isatty()
    with tqdm(total=4, bar_format=fmt, desc="lock-in", disable=not terminal) as bar:
        stages = []

        def progress(stage: str, fraction: float) -> None:
            if fraction >= 1.0 and stage not in stages:
                stages.append(stage)
                bar.set_description(f"{stage} done")
                bar.update(1)
                if not terminal:  # a log or CI: one plain line per stage, no bar debris
                    print(f"calibrate: {stage} done ({time.monotonic() - start:.1f} s)", file=sys.stderr, flush=True)

        result = calibrate(
            loaded.device, loaded.calibrator, loaded.session, loaded.recordings(),
            method=args.method, session_id=args.directory.name, progress=progress,
        )
    doc = result.document
    write_json(args.out, doc)
    flagged = sum(bool(c.flags) for c in doc.channels)
    print(f"wrote {args.out}: {len(doc.channels)} channels ({flagged} flagged), chi2/dof {doc.fit.chi2_per_dof:.3f}")
    for gate in doc.gates:
        if not gate.passed:
            print(f"gate failed: {gate.message}")
    return 0 if doc.passed else 2


def _log_to_stderr() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)


if __name__ == "__main__":
    sys.exit(main())
