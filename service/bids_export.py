"""The BIDS export (``megcal export-bids``): a version's fine-calibration file in a BIDS dataset, and what BIDS cannot say.

A client of the HTTP API, like the pipeline client it uses; it reads no
database. MNE-BIDS writes the fine-calibration file
(``sub-S[_ses-X]_acq-calibration_meg.dat``, where
``BIDSPath(...).meg_calibration_fpath`` finds it). BIDS has no place for
uncertainty, flags or validity dates, so beside it goes
``sub-S[_ses-X]_acq-calibration_megcal.json`` (its schema:
``docs/schemas/megcal-calibration-sidecar.schema.json``), which the root's
``.bidsignore`` names so that a BIDS validator does not take it for a
malformed sidecar of its own. Times are ISO 8601 in UTC; sds in SI (m, rad,
and a gain's dimensionless ratio).
"""

from __future__ import annotations

import hashlib
import json
import statistics
import tempfile
from datetime import datetime
from pathlib import Path

from .pipeline_client import Client


class ExportError(Exception):
    """The export was refused; the message says why and what to do."""

SIDECAR_SUFFIX = "_megcal.json"
BIDSIGNORE_LINE = f"*{SIDECAR_SUFFIX}"


def export_bids(
    client: Client, device: str, bids_root: Path, *, subject: str, session: str | None = None, at: datetime | None = None,
) -> tuple[Path, Path]:
    """Write the calibration active at ``at`` (now, if None) into ``bids_root``; returns (fine-calibration file, sidecar).

    The server is asked everything before anything is written, so a refusal
    (an unknown device, a time before the first activation) leaves the
    dataset as it was.
    """
    import mne_bids

    geometry = client.active_geometry(device, cache=False) if at is None else client.geometry_at(device, at)
    window = validity_window(client.activations(device), geometry["version"], at)
    bids_path = mne_bids.BIDSPath(subject=subject, session=session, root=bids_root)
    with tempfile.TemporaryDirectory(prefix="megcal-bids-") as scratch:
        dat = client.fine_calibration(device, geometry["version"], Path(scratch) / "sss_cal.dat")
        dat_sha256 = hashlib.sha256(dat.read_bytes()).hexdigest()
        Path(bids_root).mkdir(parents=True, exist_ok=True)
        if not (Path(bids_root) / "dataset_description.json").exists():
            mne_bids.make_dataset_description(path=bids_root, name=f"MEG calibration of device {device}", verbose=False)
        mne_bids.write_meg_calibration(dat, bids_path, verbose=False)
    fpath = bids_path.meg_calibration_fpath
    sidecar = fpath.with_name(fpath.name.removesuffix("_meg.dat") + SIDECAR_SUFFIX)
    content = sidecar_content(geometry, window, server=client.url, at=at,
                              fine_calibration=(fpath.name, dat_sha256))
    sidecar.write_text(json.dumps(content, indent=2) + "\n")
    _ignore_sidecars(Path(bids_root))
    return fpath, sidecar


def validity_window(activations: list[dict], version: int, at: datetime | None) -> tuple[str, str | None]:
    """(activated_at, the next activation's time or None) of the activation in force at ``at`` (or now)."""
    times = [datetime.fromisoformat(a["activated_at"]) for a in activations]
    in_force = [i for i, t in enumerate(times) if at is None or t <= at]
    if not in_force or activations[in_force[-1]]["version"] != version:
        raise ExportError(f"the activations listed do not have version {version} in force at {at or 'present'}; "
                           "the server's history changed while it was read: run the export again")
    i = in_force[-1]
    return activations[i]["activated_at"], activations[i + 1]["activated_at"] if i + 1 < len(activations) else None


def sidecar_content(
    geometry: dict, window: tuple[str, str | None], *, server: str, at: datetime | None, fine_calibration: tuple[str, str],
) -> dict:
    """The sidecar's JSON: which version, from where, valid when, how well known, which channels not to trust."""
    channels = geometry["channels"]
    return {
        "Device": geometry["device"],
        "Version": geometry["version"],
        "Status": geometry["status"],
        "DocumentSha256": geometry["document_sha256"],
        "Server": server,
        "Session": geometry["session"],
        "CalibratedAt": geometry["created_at"],
        "RequestedAt": at.isoformat() if at is not None else None,
        "ValidFrom": window[0],
        "ValidUntil": window[1],
        "SdSummary": {
            "NChannels": len(channels),
            "Position": _spread(channels, "position_sd", "m"),
            "Normal": _spread(channels, "normal_sd", "rad"),
            "Gain": _spread(channels, "gain_sd", "1"),
        },
        "FlaggedChannels": [{"Name": c["name"], "Flags": c["flags"]} for c in channels if c["flags"]],
        "FineCalibrationFile": fine_calibration[0],
        "FineCalibrationSha256": fine_calibration[1],
    }


def _spread(channels: list[dict], key: str, unit: str) -> dict:
    """Median and largest of one sd over the channels that have it (a flagged channel kept nominal has none)."""
    values = [c[key] for c in channels if c.get(key) is not None]
    return {
        "Unit": unit,
        "NChannels": len(values),
        "Median": statistics.median(values) if values else None,
        "Max": max(values) if values else None,
    }


def _ignore_sidecars(root: Path) -> None:
    """Name the sidecars in the root's ``.bidsignore`` (once)."""
    path = root / ".bidsignore"
    lines = path.read_text().splitlines() if path.exists() else []
    if BIDSIGNORE_LINE not in lines:
        path.write_text("\n".join([*lines, BIDSIGNORE_LINE]) + "\n")
