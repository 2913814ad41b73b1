"""deploy/ is well formed: nginx -t accepts the site, systemd-analyze verify the units, the sizes agree."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.settings import Settings

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
UNITS = ("megcal-serve.service", "megcal-worker@.service")
NGINX_UNITS = {"k": 2**10, "m": 2**20, "g": 2**30}


def _env_example() -> dict[str, str]:
    lines = (DEPLOY / "megcal.env.example").read_text().splitlines()
    return dict(line.split("=", 1) for line in lines if line and not line.startswith("#"))


def test_the_example_environment_is_valid_settings(monkeypatch):
    env = _env_example()
    assert env["MEGCAL_DATABASE_URL"].startswith("postgresql+psycopg://")
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    settings = Settings()  # validates every value, the heartbeat inside the lease included
    assert settings.sqlalchemy_url == env["MEGCAL_DATABASE_URL"]


def test_nginx_streams_uploads_up_to_the_service_limit():
    site = (DEPLOY / "nginx" / "megcal.conf").read_text()
    assert re.search(r"^\s*proxy_request_buffering off;", site, re.M)
    size = re.search(r"^\s*client_max_body_size (\d+)([kmg]?);", site, re.M)
    assert size, "client_max_body_size is missing"
    limit = int(size[1]) * NGINX_UNITS.get(size[2], 1)
    assert limit == int(_env_example()["MEGCAL_MAX_UPLOAD_BYTES"])


@pytest.mark.skipif(NGINX is None, reason="NOT RUN: nginx is not installed (make test and .ci/run install Debian's nginx when run as root)")
def test_nginx_accepts_the_site(tmp_path):
    """nginx -t on a minimal main config that includes the site, with a throwaway certificate."""
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=megcal.test",
         "-keyout", str(tmp_path / "privkey.pem"), "-out", str(tmp_path / "fullchain.pem")],
        check=True, capture_output=True,
    )
    site = (DEPLOY / "nginx" / "megcal.conf").read_text().replace("/etc/ssl/megcal", str(tmp_path))
    (tmp_path / "site.conf").write_text(site)
    (tmp_path / "nginx.conf").write_text(
        f"pid {tmp_path}/nginx.pid;\nerror_log {tmp_path}/error.log;\nevents {{}}\n"
        f"http {{\n  access_log off;\n  client_body_temp_path {tmp_path}/body;\n  include {tmp_path}/site.conf;\n}}\n"
    )
    result = subprocess.run([NGINX, "-t", "-p", str(tmp_path), "-c", str(tmp_path / "nginx.conf")],
                            capture_output=True, text=True)
    assert result.returncode == 0 and "test is successful" in result.stderr, result.stderr


def test_systemd_units_verify(tmp_path):
    """systemd-analyze verify, with the units pointed at this checkout's megcal."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    megcal = Path(sys.executable).parent / "megcal"
    assert megcal.exists()
    env = tmp_path / "megcal.env"
    shutil.copy(DEPLOY / "megcal.env.example", env)
    for unit in UNITS:
        text = (DEPLOY / unit).read_text()
        assert "EnvironmentFile=/etc/megcal/megcal.env" in text and "ExecStart=/opt/megcal/.venv/bin/megcal " in text
        text = text.replace("/opt/megcal/.venv/bin/megcal", str(megcal)).replace("/etc/megcal/megcal.env", str(env))
        (tmp_path / unit).write_text(text)
    worker = tmp_path / "megcal-worker@1.service"
    worker.symlink_to(tmp_path / "megcal-worker@.service")
    result = subprocess.run(
        [analyze, "verify", "--man=no", str(tmp_path / "megcal-serve.service"), str(worker)],
        capture_output=True, text=True, env={"SYSTEMD_LOG_LEVEL": "warning", "PATH": "/usr/bin:/bin"},
    )
    # Complaints about our units name them; the container's own (missing) units are not ours to judge.
    ours = [line for line in (result.stdout + result.stderr).splitlines() if "megcal" in line]
    assert ours == [], "\n".join(ours)
    assert "ExecStart=" in (DEPLOY / "megcal-serve.service").read_text()
