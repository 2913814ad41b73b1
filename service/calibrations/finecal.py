"""A calibration version as MNE's fine-calibration file (``.dat``).

Room of the house: the calibrations domain's file writer (the format itself is :mod:`megcal_core.fif`'s).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from sqlalchemy import Connection
from sqlalchemy.orm import Session

from megcal_core.contract import GeometryDocument

from . import service


def fine_calibration(
    db: Session | Connection, device_id: str, version: int, *, gains_applied: bool = False
) -> tuple[bytes, str, list[str]]:
    """The fine-calibration file of one calibration version, its ETag and its bad channels.

    Written by :func:`mne.preprocessing.write_fine_calibration` (through
    :func:`megcal_core.fif.write_fine_calibration`), one line per channel:
    its name (bare numbers for Neuromag ``MEG0113``-style names, as MaxFilter
    expects), 12 values of ``loc`` (position in m, then ``ex``, ``ey``,
    ``ez``), then for a magnetometer its calibration coefficient ``1 /
    gain`` (1 with ``gains_applied``, for data the pipeline client's
    ``apply_to_raw`` already corrected) and for a planar gradiometer its
    imbalance, MaxFilter's 3 terms (16-field lines) or 1 (14 fields).

    What the file cannot carry, and what :func:`mne.preprocessing.maxwell_filter`
    does with what it does carry:

    - positions are in the file, but ``maxwell_filter`` ignores them: it
      keeps the positions of ``info`` and takes only the orientation frame;
    - gradiometer gains have no place (the value after ``loc`` is an
      imbalance for a gradiometer); correct them in the data, e.g. with
      ``megcal`` pipeline client's ``apply_to_raw``;
    - uncertainties (``position_sd``, ``normal_sd``, ``gain_sd``,
      ``imbalance_sd``) and the gates;
    - which channels are bad: a flagged channel is written at its nominal
      geometry, so the document's ``bads`` are returned beside the file
      (the route sends them as the ``Megcal-Bads`` header; MNE's reader
      would skip a ``#`` comment line, but MaxFilter's format has none);
    - six decimals only: 1 um, 1e-6 of a unit vector, 1e-6 of a coefficient.

    The ETag is the version's own with ``.dat`` (or ``.gains-applied.dat``)
    appended: the file is a pure function of the stored document.
    """
    from megcal_core.fif import write_fine_calibration

    rep = service.one_version(db, device_id, version)
    payload = json.loads(rep.body)
    payload.pop("version"), payload.pop("status")
    document = GeometryDocument.model_validate(payload)
    with tempfile.TemporaryDirectory(prefix="megcal-finecal-") as tmp:
        path = write_fine_calibration(Path(tmp) / "sss_cal.dat", document, gains_applied=gains_applied)
        content = path.read_bytes()
    suffix = ".gains-applied.dat" if gains_applied else ".dat"
    return content, rep.etag[:-1].rsplit(".", 1)[0] + suffix + '"', list(document.bads)
