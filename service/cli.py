"""The ``megcal`` command line.

Each subcommand is one ``_add_<name>`` function that registers its parser
and points it at its handler; :func:`build_parser` lists them.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

from megcal_core.errors import SessionError

from .errors import Problem
from .settings import Settings


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except (Problem, SessionError) as exc:
        print(f"megcal: {exc}", file=sys.stderr)
        return 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="megcal", description="Calibrate MEG helmets: the service and its tools.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # Service commands.
    _add_serve(commands)
    _add_worker(commands)
    _add_keys(commands)
    _add_upload(commands)
    _add_device(commands)
    # Engine commands: no server, no database.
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
    from .auth.permissions import Role
    from .auth.service import create_key
    from .db import Database, run_migrations

    settings = Settings()
    _log_to_stderr()
    run_migrations(settings.sqlalchemy_url)
    if args.print_admin_token:
        db = Database(settings.sqlalchemy_url)
        name = f"admin-{datetime.now(UTC):%Y%m%dT%H%M%S}"
        with db.write() as session:
            token = create_key(session, name=name, role=Role.admin)
        db.dispose()
        print(f"admin key {name!r}; its token (shown once):\n{token}", flush=True)
    workers = [
        subprocess.Popen([sys.executable, "-m", "service.cli", "worker", "--exit-with-parent"])
        for _ in range(settings.workers)
    ]
    # uvicorn re-raises the SIGTERM it shut down on once it is done; make that
    # an exception, so that the workers are stopped below rather than orphaned.
    signal.signal(signal.SIGTERM, _raise_system_exit)
    try:
        uvicorn.run(
            create_app(settings), host=args.host, port=args.port, access_log=settings.access_log, log_level="info",
            # X-Forwarded-* only from the proxies named in MEGCAL_FORWARDED_ALLOW_IPS (none by default)
            proxy_headers=bool(settings.forwarded_allow_ips), forwarded_allow_ips=settings.forwarded_allow_ips or None,
        )
    finally:
        for worker in workers:
            worker.terminate()
        for worker in workers:
            try:
                worker.wait(timeout=30)
            except subprocess.TimeoutExpired:
                worker.kill()
    return 0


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
    Worker(Settings(), parent_pid=parent).run_forever()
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
    revoke = keys.add_parser("revoke", help="revoke a key; it is refused from the next request on")
    revoke.add_argument("name")
    revoke.set_defaults(func=_keys_revoke)


def _key_db():
    from .db import Database, run_migrations

    settings = Settings()
    run_migrations(settings.sqlalchemy_url)
    return Database(settings.sqlalchemy_url)


def _keys_create(args) -> int:
    from .auth.permissions import Role
    from .auth.service import create_key

    db = _key_db()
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
    p.add_argument("--server", required=True, help="e.g. http://127.0.0.1:8000")
    p.add_argument("--token", required=True)
    p.add_argument("--no-activate", action="store_true", help="keep the result a candidate even if it passes")
    p.add_argument("--calibrate", action="store_true", help="start the calibration once every coil is up")
    p.add_argument("--wait", action="store_true", help="with --calibrate: follow the job to its end")
    p.set_defaults(func=_upload)


def _upload(args) -> int:
    import httpx

    from .client import ApiError, Client

    try:
        with Client(args.server, args.token) as client:
            session_id = client.upload_session(args.directory, activate=not args.no_activate)
            print(f"session {session_id}: every coil uploaded")
            if not args.calibrate:
                return 0
            job_id = client.calibrate(session_id)
            print(f"job {job_id} queued")
            if not args.wait:
                return 0
            job = client.wait(job_id)
            if job["status"] != "succeeded":
                print(f"megcal: job {job_id} {job['status']}: {job['error']}", file=sys.stderr)
                return 1
            ref = job["calibration"]
            version = client.request("GET", f"/v1/devices/{ref['device']}/calibrations/{ref['version']}").json()
            print(f"device {ref['device']} version {ref['version']}: {version['status']}")
    except (ApiError, httpx.HTTPError) as exc:
        print(f"megcal: {exc}", file=sys.stderr)
        return 1
    return 0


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
    imp.add_argument("--server", help="register the device on this server instead of printing it")
    imp.add_argument("--token", help="with --server: a technician's token")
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
    import httpx

    from .client import ApiError, Client

    try:
        with Client(args.server, args.token, progress=False) as client:
            r = client.request("POST", "/v1/devices", content=device.model_dump_json(), headers={"Content-Type": "application/json"})
    except (ApiError, httpx.HTTPError) as exc:
        print(f"megcal: {exc}", file=sys.stderr)
        return 1
    print(f"device {device.id}: {len(device.channels)} channels, {'registered' if r.status_code == 201 else 'registered already'}")
    return 0


# ------------------------------------------------------------- simulate


def _add_simulate(commands) -> None:
    p = commands.add_parser("simulate", help="write a synthetic session directory and its truth.json")
    p.add_argument("directory", type=Path)
    p.add_argument("--sensors", type=int, default=306, help="point magnetometers on the helmet (default 306)")
    p.add_argument("--noise", type=float, default=1.1e-13, help="white noise per sample, T (default 1.1e-13)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=10.0, help="seconds of drive per coil (default 10)")
    p.add_argument("--sfreq", type=float, default=1000.0, help="sampling frequency, Hz")
    p.add_argument("--drive-frequency", type=float, default=12.5, help="Hz")
    p.add_argument("--unknown-phase", action="store_true", help="leave drive_phase out of session.json")
    p.add_argument("--float32", action="store_true", help="write float32 recordings")
    p.set_defaults(func=_simulate)


def _simulate(args) -> int:
    import numpy as np

    from megcal_core.simulate import simulate_session, write_simulated

    sim = simulate_session(
        args.sensors, noise=args.noise, seed=args.seed, duration=args.duration, sfreq=args.sfreq,
        drive_frequency=args.drive_frequency, phase_known=not args.unknown_phase,
    )
    write_simulated(args.directory, sim, np.float32 if args.float32 else np.float64)
    print(f"wrote {args.directory}: {args.sensors} channels x {len(sim.calibrator.coils)} coils, truth in truth.json")
    return 0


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
    with tqdm(total=4, unit="stage", bar_format="{desc:<10} {bar} {n_fmt}/{total_fmt}") as bar:
        stages = []

        def progress(stage: str, fraction: float) -> None:
            if fraction >= 1.0 and stage not in stages:
                stages.append(stage)
                bar.set_description(stage)
                bar.update(1)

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
