"""The README's walk-through, run as written in a fresh clone: from ``make run`` to the pipeline's Python.

Its fenced blocks are taken from the README itself, so a README that drifts
from the code fails here. Two substitutions keep it safe on a shared machine,
and nothing else is changed: a free port for 8000, and a temporary directory
for ``/tmp/``. The clone is of the committed ``HEAD``: uncommitted edits are
not in it. ``make run`` makes the clone's own ``.venv`` (``make install``),
so this is also the "fresh machine" check of the Makefile.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SECTION = re.compile(r"^## A walk-through\n(.*?)^## ", re.S | re.M)
BLOCK = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def _blocks() -> list[tuple[str, str]]:
    section = SECTION.search((ROOT / "README.md").read_text()).group(1)
    return [(lang, body) for lang, body in BLOCK.findall(section)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def clone(tmp_path):
    path = tmp_path / "megcal"
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(path)], check=True, timeout=60)
    return path


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_readme_walk_through_runs_as_written(clone, tmp_path):
    port = _free_port()
    blocks = [(lang, body.replace("8000", str(port)).replace("/tmp/", f"{tmp_path}/")) for lang, body in _blocks()]
    assert [b for _, b in blocks if b.strip() == "make run"], "the walk-through starts the server with `make run`"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MEGCAL_")} | {"MEGCAL_CACHE_DIR": str(tmp_path / "cache")}
    log = tmp_path / "make-run.log"
    with log.open("w") as out:
        server = subprocess.Popen(["make", "run", f"PORT={port}"], cwd=clone, env=env, stdout=out,
                                  stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_for_admin_token(server, log)
        script = ["set -euo pipefail"]
        for i, (lang, body) in enumerate(blocks):
            if body.strip() == "make run":
                continue
            if lang == "python":
                (tmp_path / f"snippet_{i}.py").write_text(body)
                body = f".venv/bin/python {tmp_path}/snippet_{i}.py"
            script.append(body)
        done = subprocess.run(["bash", "-c", "\n".join(script)], cwd=clone, env=env, capture_output=True, text=True, timeout=240)
        assert done.returncode == 0, f"a walk-through step failed:\n{done.stdout}\n{done.stderr}"
        out = done.stdout
        assert "wrote" in out and "device sim-306 version 1: active" in out
        assert re.search(r"^304$", out, re.M), out  # the pipeline's revalidation
        assert "306 channels calibrated to version 1" in out
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


def _wait_for_admin_token(server: subprocess.Popen, log: Path) -> None:
    """Until ``make run`` (install, migrations, start-up) prints its admin token last."""
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        lines = log.read_text().splitlines()
        at = [i for i, line in enumerate(lines) if line.startswith("admin key")]
        if at and len(lines) > at[0] + 1 and lines[at[0] + 1].startswith("mgc_"):
            return
        assert server.poll() is None, f"make run ended:\n{log.read_text()}"
        time.sleep(0.5)
    raise AssertionError(f"make run printed no admin token in 240 s:\n{log.read_text()}")
