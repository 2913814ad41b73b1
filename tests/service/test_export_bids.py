"""`megcal export-bids` (issue 15): MNE-BIDS writes the fine-calibration file and finds it again; the sidecar fits its schema.

Run as the command line, against the session server's device with three
activations (``three_activations`` in conftest.py), into empty BIDS roots.
"""

from __future__ import annotations

import hashlib
import json
from datetime import datetime, timedelta
from pathlib import Path

import jsonschema
import mne
import pytest
from mne_bids import BIDSPath

SCHEMA = json.loads((Path(__file__).parents[2] / "docs/schemas/megcal-calibration-sidecar.schema.json").read_text())


def _export(server, token: str, root: Path, device: str, *extra: str, check: bool = True):
    done = server.megcal("export-bids", "--server", server.url, "--token", token, "--device", device,
                         "--bids-root", str(root), "--subject", "01", *extra, check=False)
    assert done.returncode == 0 or not check, done.stderr
    return done


@pytest.fixture(scope="module")
def between(three_activations, server, tokens, tmp_path_factory):
    """(BIDS root, the command's output) of an export at an instant between the second and third activations."""
    device, _, activations = three_activations
    t2, t3 = activations[1][1], activations[2][1]
    root = tmp_path_factory.mktemp("between") / "bids"
    out = _export(server, tokens["pipeline"], root, device, "--session", "cal", "--at", (t2 + (t3 - t2) / 2).isoformat())
    return root, out


def test_export_between_two_activations_into_an_empty_bids_root(between, three_activations, server, pipeline):
    device, _, activations = three_activations
    t2, t3 = activations[1][1], activations[2][1]
    root, out = between
    assert "acq-calibration_meg.dat" in out.stdout

    fpath = BIDSPath(subject="01", session="cal", root=root).meg_calibration_fpath
    assert fpath == root / "sub-01/ses-cal/meg/sub-01_ses-cal_acq-calibration_meg.dat"
    served = pipeline.get(f"/v1/devices/{device}/calibrations/2/fine-calibration.dat").content
    assert fpath.read_bytes() == served  # version 2's file, byte for byte
    assert len(mne.preprocessing.read_fine_calibration(fpath)["ch_names"]) == len(json.loads(
        pipeline.get(f"/v1/devices/{device}/calibrations/2").content)["channels"])

    sidecar = json.loads((fpath.parent / "sub-01_ses-cal_acq-calibration_megcal.json").read_text())
    jsonschema.Draft202012Validator(SCHEMA).validate(sidecar)
    version = pipeline.get(f"/v1/devices/{device}/calibrations/2")
    assert (sidecar["Device"], sidecar["Version"], sidecar["Server"]) == (device, 2, server.url)
    assert sidecar["DocumentSha256"] == version.headers["megcal-document-sha256"]
    assert sidecar["FineCalibrationSha256"] == hashlib.sha256(served).hexdigest()
    assert (_instant(sidecar["ValidFrom"]), _instant(sidecar["ValidUntil"])) == (t2, t3)
    channels = version.json()["channels"]
    assert sidecar["FlaggedChannels"] == [{"Name": c["name"], "Flags": c["flags"]} for c in channels if c["flags"]]
    assert sidecar["SdSummary"]["Position"]["Max"] == max(c["position_sd"] for c in channels if c["position_sd"] is not None)
    assert (root / ".bidsignore").read_text().splitlines() == ["*_megcal.json"]
    assert json.loads((root / "dataset_description.json").read_text())["BIDSVersion"]


def test_export_of_the_active_one_is_open_ended_and_a_time_before_the_first_is_refused(three_activations, server, tokens, tmp_path):
    device, _, activations = three_activations
    root = tmp_path / "bids"
    _export(server, tokens["pipeline"], root, device)  # no --session, no --at: the active one now
    fpath = BIDSPath(subject="01", root=root).meg_calibration_fpath
    sidecar = json.loads(fpath.with_name("sub-01_acq-calibration_megcal.json").read_text())
    jsonschema.Draft202012Validator(SCHEMA).validate(sidecar)
    assert (sidecar["Version"], sidecar["RequestedAt"], sidecar["ValidUntil"]) == (3, None, None)
    assert _instant(sidecar["ValidFrom"]) == activations[-1][1]

    early = tmp_path / "early"
    refused = _export(server, tokens["pipeline"], early, device, "--at", (activations[0][1] - timedelta(seconds=1)).isoformat(),
                      check=False)
    assert refused.returncode == 1 and "before its first activation" in refused.stderr and "Traceback" not in refused.stderr
    assert not early.exists()  # nothing written
    naive = _export(server, tokens["pipeline"], early, device, "--at", "2026-03-01T10:00:00", check=False)
    assert naive.returncode == 2 and "has no time zone" in naive.stderr


def test_the_schema_refuses_what_the_sidecar_must_not_be(between):
    """The schema can fail: a missing version, a short hash, a time without its zone, an unknown key are each refused."""
    good = json.loads((between[0] / "sub-01/ses-cal/meg/sub-01_ses-cal_acq-calibration_megcal.json").read_text())
    validator = jsonschema.Draft202012Validator(SCHEMA)
    validator.validate(good)
    for bad in ({k: v for k, v in good.items() if k != "Version"}, good | {"DocumentSha256": "abc"},
                good | {"ValidFrom": "2026-03-01T10:00:00"}, good | {"Extra": 1}):
        with pytest.raises(jsonschema.ValidationError):
            validator.validate(bad)


def test_a_server_that_cannot_be_reached_is_named(server, tmp_path):
    r = server.megcal("export-bids", "--server", "http://127.0.0.1:9", "--token", "mgc_x", "--device", "d",
                      "--bids-root", str(tmp_path / "bids"), "--subject", "01", check=False)
    assert r.returncode == 1 and "cannot reach the server at http://127.0.0.1:9" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "bids").exists()


def _instant(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text)
