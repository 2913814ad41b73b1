"""The client MEG pipelines use: fetch a device's active geometry, apply it to MNE data.

It needs only ``httpx`` and ``numpy`` (and ``mne`` for the objects it is
given); it imports neither ``megcal_core`` nor the service, so a pipeline can
vendor this one file. The geometry is the served JSON document (``version``,
``status``, then the geometry document of the file contract), kept as parsed
JSON: float64 throughout, whatever ``info`` later stores.

Examples
--------
>>> client = Client("https://megcal.example.org", token)  # doctest: +SKIP
>>> geometry = client.active_geometry("vectorview-1")  # doctest: +SKIP
>>> report = apply_to_raw(raw, geometry)  # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import httpx
import numpy as np

ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
# The response header carrying the full sha256 of a served geometry's stored document.
DOCUMENT_SHA256 = "Megcal-Document-Sha256"


class ApiError(Exception):
    """The server refused a request; the message carries its problem detail."""


def default_cache_dir() -> Path:
    """``$MEGCAL_CACHE_DIR``, else ``$XDG_CACHE_HOME/megcal``, else ``~/.cache/megcal``."""
    if os.environ.get("MEGCAL_CACHE_DIR"):
        return Path(os.environ["MEGCAL_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "megcal"


class Client:
    """Read-only access to a megcal server, with an on-disk cache of active geometries.

    Parameters
    ----------
    url : str
        The server, e.g. ``"https://megcal.example.org"``.
    token : str
        An API key's token; the ``pipeline`` role suffices.
    cache_dir : path-like | None
        Where cached geometries live; see :func:`default_cache_dir`.
    timeout : float
        Seconds per request.

    Attributes
    ----------
    url : str
        The server, without a trailing slash.
    last_status : int | None
        The HTTP status of the last geometry request (``active_geometry``,
        ``active_geometry_at`` or ``geometry``): 200 (fetched), 304 (the cached
        copy was still current) or the error's.
    """

    def __init__(self, url: str, token: str, *, cache_dir=None, timeout: float = 30.0) -> None:
        self.url = url.rstrip("/")
        self._http = httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=timeout
        )
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.last_status: int | None = None

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def active_geometry(self, device: str, *, cache: bool = True) -> dict:
        """The device's active geometry, revalidated against the server.

        A cached copy is sent as ``If-None-Match``; on 304 the cached copy is
        returned, on 200 the new one replaces it (written atomically).

        Parameters
        ----------
        device : str
            The device id.
        cache : bool
            False: fetch it, neither reading nor writing the cache.

        Returns
        -------
        geometry : dict
            The served document: ``version``, ``status``, ``device``,
            ``channels`` (``name``, ``position``, ``ex``, ``ey``, ``normal``,
            ``gain``, their uncertainties and flags), ..., and
            ``document_sha256``, the hash of the stored document (from the
            ``Megcal-Document-Sha256`` header).
        """
        _check_id(device)
        if not cache:
            return _geometry_of(self._get(f"/v1/devices/{device}/calibrations/active"))
        path = self.cache_dir / f"{device}.active.json"
        cached = _read_cache(path)
        headers = {"If-None-Match": cached["etag"]} if cached else {}
        response = self._get(f"/v1/devices/{device}/calibrations/active", headers=headers)
        if response.status_code == 304 and cached:
            return cached["geometry"]
        geometry = _geometry_of(response)
        _write_cache(path, {"etag": response.headers.get("etag"), "geometry": geometry})
        return geometry

    def geometry_at(self, device: str, at: datetime) -> dict:
        """The geometry that was active on the device at time ``at`` (timezone-aware), as :meth:`active_geometry`.

        Its ``status`` is the version's status now. Raises :class:`ApiError`
        (a 404) for a time before the device's first activation.
        """
        _check_id(device)
        if not isinstance(at, datetime) or at.tzinfo is None:
            raise ValueError(f"at must be a timezone-aware datetime, e.g. datetime.now(timezone.utc); got {at!r}")
        return _geometry_of(self._get(f"/v1/devices/{device}/calibrations/active", params={"at": at.isoformat()}))

    def geometry(self, device: str, version: int) -> dict:
        """One version's geometry, as :meth:`active_geometry`."""
        _check_id(device)
        return _geometry_of(self._get(f"/v1/devices/{device}/calibrations/{int(version)}"))

    def _get(self, path: str, **options) -> httpx.Response:
        """A geometry request; its status becomes :attr:`last_status`."""
        response = self._http.get(path, **options)
        self.last_status = response.status_code
        return response

    def activations(self, device: str) -> list[dict]:
        """Every activation of the device, oldest first: ``version``, ``activated_at`` (ISO 8601, UTC),
        ``activated_by``, ``reason``, ``replaced``. Each lasts until the next one."""
        _check_id(device)
        response = self._http.get(f"/v1/devices/{device}/calibrations/activations")
        _raise_for(response)
        return response.json()["items"]

    def fine_calibration(self, device: str, version: int, fname, *, gains_applied: bool = False) -> Path:
        """Download a version's MNE fine-calibration file to ``fname`` (``.dat``).

        ``gains_applied=True`` for data :func:`apply_to_raw` has corrected:
        the file's magnetometer coefficients are then 1, so that
        ``maxwell_filter`` does not correct the gains a second time, while
        the gradiometers keep their imbalance. The version's bad channels
        come as the response's ``Megcal-Bads`` header; :func:`apply_to_info`
        takes them from the geometry.
        """
        _check_id(device)
        response = self._http.get(
            f"/v1/devices/{device}/calibrations/{int(version)}/fine-calibration.dat",
            params={"gains_applied": "true"} if gains_applied else None,
        )
        _raise_for(response)
        fname = Path(fname)
        fname.write_bytes(response.content)
        return fname


class GeometryMismatch(ValueError):
    """:func:`apply_to_info` refused: the geometry does not look like the Info's device.

    The message names what was found; ``force=True`` applies it anyway, with a warning.
    """


@dataclass
class ApplyReport:
    """What :func:`apply_to_info` and :func:`apply_to_raw` did.

    Attributes
    ----------
    matched : list of str
        ``info`` channels given the calibrated geometry.
    missing_in_geometry : list of str
        MEG channels of ``info`` the geometry does not have (left as they were).
    missing_in_info : list of str
        Geometry channels ``info`` does not have.
    problems : list of str
        Why the geometry did not look like the Info's device (empty unless
        ``force=True`` overrode them).
    gains : dict
        With :func:`apply_to_raw`: the gain each channel's data was divided by.
    bads : list of str
        The geometry's flagged channels added to ``info["bads"]`` (Info names).
    """

    matched: list[str] = field(default_factory=list)
    missing_in_geometry: list[str] = field(default_factory=list)
    missing_in_info: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    gains: dict[str, float] = field(default_factory=dict)
    bads: list[str] = field(default_factory=list)


# MNE's FIFFV_COIL_POINT_MAGNETOMETER: what a geometry channel without coil_type is.
POINT_MAGNETOMETER = 1
# MNE's magnetometer coil types (mne.io.constants.FIFF.FIFFV_COIL_*), which a point
# magnetometer stands for: point, Vectorview T1-T3, Magnes, QuSpin, FieldLine, Kernel.
MAGNETOMETER_COILS = frozenset({1, 3022, 3023, 3024, 4001, 8001, 8002, 8101, 8201})


def apply_to_info(info, geometry: dict, *, min_match: float = 0.9, force: bool = False, bads: bool = True) -> ApplyReport:
    """Write the calibrated positions and frames into ``info["chs"][i]["loc"]``, in place.

    Before writing anything it checks that the geometry is this Info's
    device, and refuses (:class:`GeometryMismatch`, naming what it found) when

    - a matched channel's coil type differs (a geometry channel without
      ``coil_type`` is a point magnetometer, which agrees only with an Info
      magnetometer);
    - ``info["device_info"]["serial"]`` is set and is not the geometry's
      ``device`` id;
    - fewer than ``min_match`` of the Info's MEG channels are in the geometry.

    Parameters
    ----------
    info : mne.Info
        Its channels are in MNE's device frame, as the geometry is.
    geometry : dict
        As :meth:`Client.active_geometry` returns it.
    min_match : float
        The least share (0..1) of the Info's MEG channels the geometry must have.
    force : bool
        Apply despite the problems above, with a :class:`UserWarning` naming
        them; they are also kept in ``report.problems``.
    bads : bool
        Add the geometry's ``bads`` (channels megcal flagged and left at their
        nominal geometry) to ``info["bads"]``, so that ``maxwell_filter`` and
        the rest of a pipeline leave them out; ``False`` to opt out.

    Returns
    -------
    report : ApplyReport

    Notes
    -----
    Channels match by name, spaces ignored (``"MEG 0113"`` is ``"MEG0113"``).
    ``loc[0:3]`` gets the position, ``loc[3:6]``, ``loc[6:9]``,
    ``loc[9:12]`` the frame ``ex``, ``ey``, ``ez`` (``ez`` is ``normal``). A
    channel without ``ex``/``ey`` (a point magnetometer) keeps its own
    ``ex``/``ey``, turned by the smallest rotation that takes its old normal
    to the new one (or, when ``info`` holds no frame, any frame about the
    normal). Values are float64 in memory; saving to FIF rounds them
    to float32 (about 1e-8 m), so keep the geometry document, not a saved
    file, as the reference.
    """
    import mne

    if not 0 <= min_match <= 1:
        raise ValueError(f"min_match is a share of channels, between 0 and 1; got {min_match!r}")
    by_name = {ch["name"].replace(" ", ""): ch for ch in geometry["channels"]}
    meg = set(mne.pick_types(info, meg=True, ref_meg=False, exclude=()).tolist())  # the Info's MEG channels
    report, pairs = _match(info, by_name, meg)
    report.problems = _mismatches(info, geometry, pairs, report, min_match, n_meg=len(meg))
    if report.problems and not force:
        raise GeometryMismatch(
            "this geometry does not look like the Info's device, so nothing was written: "
            + "; ".join(report.problems) + ". Pass force=True to apply it anyway."
        )
    if report.problems:
        warnings.warn("applying a geometry that does not look like the Info's device (force=True): "
                      + "; ".join(report.problems), UserWarning, stacklevel=2)
    for ch, cal in pairs:
        ch["loc"] = _calibrated_loc(np.array(ch["loc"], dtype=np.float64), cal)
    if bads:
        flagged = {name.replace(" ", "") for name in geometry.get("bads", ())}
        report.bads = [ch["ch_name"] for ch, _ in pairs if ch["ch_name"].replace(" ", "") in flagged]
        info["bads"] = list(dict.fromkeys([*info["bads"], *report.bads]))
    return report


def _match(info, by_name: dict, meg: set[int]) -> tuple[ApplyReport, list]:
    """Pair the Info's channels with the geometry's by name, spaces ignored; ``meg`` indexes its MEG channels."""
    report, pairs, seen = ApplyReport(), [], set()
    for i, ch in enumerate(info["chs"]):
        key = ch["ch_name"].replace(" ", "")
        cal = by_name.get(key)
        if cal is None:
            if i in meg:
                report.missing_in_geometry.append(ch["ch_name"])
            continue
        seen.add(key)
        pairs.append((ch, cal))
        report.matched.append(ch["ch_name"])
    report.missing_in_info = [c["name"] for key, c in by_name.items() if key not in seen]
    return report, pairs


def _mismatches(info, geometry: dict, pairs: list, report: ApplyReport, min_match: float, *, n_meg: int) -> list[str]:
    """Why ``geometry`` is not this Info's device (of ``n_meg`` MEG channels), one plain sentence each."""
    problems = []
    wrong = [f"{ch['ch_name']} is coil type {int(ch['coil_type'])} in the Info but "
             f"{cal.get('coil_type') or f'{POINT_MAGNETOMETER} (a point magnetometer)'} in the geometry"
             for ch, cal in pairs if not _same_coil(ch, cal)]
    if wrong:
        problems.append(f"{len(wrong)} of {len(pairs)} matched channels disagree on coil type ("
                        + ", ".join(wrong[:3]) + (", ..." if len(wrong) > 3 else "") + ")")
    serial = str((info.get("device_info") or {}).get("serial") or "")
    if serial and serial != geometry.get("device"):
        problems.append(f"the Info says it was recorded on device {serial!r}, the geometry is of {geometry.get('device')!r}")
    n_matched = n_meg - len(report.missing_in_geometry)
    if n_meg and n_matched < min_match * n_meg:
        problems.append(f"only {n_matched} of the Info's {n_meg} MEG channels are in the geometry "
                        f"(at least {min_match:.0%} needed); the Info has e.g. {report.missing_in_geometry[0]!r}"
                        + (f", the geometry {report.missing_in_info[0]!r}" if report.missing_in_info else ""))
    return problems


def _same_coil(ch: dict, cal: dict) -> bool:
    """Whether an Info channel and a geometry channel are the same kind of sensor."""
    if cal.get("coil_type") is not None:
        return int(ch["coil_type"]) == int(cal["coil_type"])
    return int(ch["coil_type"]) in MAGNETOMETER_COILS  # no coil_type: a point magnetometer


def _calibrated_loc(loc: np.ndarray, cal: dict) -> np.ndarray:
    """``loc`` with the calibrated position and frame of one channel."""
    ez = _unit(cal["normal"])
    if cal.get("ex") is not None and cal.get("ey") is not None:
        ex, ey = _unit(cal["ex"]), _unit(cal["ey"])
    elif _is_frame(loc[3:12]):
        R = _rotation_between(_unit(loc[9:12]), ez)
        ex, ey = R @ loc[3:6], R @ loc[6:9]
    else:  # no frame in info (e.g. NaN from mne.create_info): any frame about the normal
        ex = _unit(np.cross(np.eye(3)[np.argmin(np.abs(ez))], ez))
        ey = np.cross(ez, ex)
    loc[:3], loc[3:6], loc[6:9], loc[9:12] = cal["position"], ex, ey, ez
    return loc


def apply_to_raw(
    raw, calibration, *, device: str | None = None, version: int | None = None, at: datetime | None = None,
    min_match: float = 0.9, force: bool = False, bads: bool = True,
) -> ApplyReport:
    """Apply a geometry to ``raw.info`` and correct every matched channel's gain, in place.

    Given a :class:`Client`, it fetches the calibration that was valid when
    the data were recorded (``raw.info["meas_date"]``), so that reprocessing
    old data gets the calibration of its day.

    Parameters
    ----------
    raw : mne.io.Raw
        Loaded (``preload=True``); apply once: the gain correction is not
        idempotent, and a Raw that records an earlier application is refused.
    calibration : Client | dict
        A :class:`Client`: the geometry is fetched from it, version ``version``
        if given, else the one active at ``at`` if given, else the one active
        at ``raw.info["meas_date"]``; a Raw without a ``meas_date`` gets the
        one active now, with a :class:`UserWarning`. A dict: that geometry, as
        :meth:`Client.active_geometry` returns it.
    device : str | None
        With a Client, the device id; by default ``raw.info["device_info"]["serial"]``.
    version : int | None
        With a Client, this version, whatever was active when.
    at : datetime | None
        With a Client, the version active at this timezone-aware time.
    min_match, force, bads
        As for :func:`apply_to_info`, which refuses a geometry of another
        device and by default adds the flagged channels to ``info["bads"]``.

    Returns
    -------
    report : ApplyReport
        ``gains`` holds each matched channel's gain.

    Notes
    -----
    megcal's gain multiplies the field to give the reading, so each matched
    channel's samples are divided by its gain (through
    :meth:`mne.io.Raw.apply_function`), after which they are the field in
    T (or T/m). ``info["chs"][i]["cal"]`` is left alone: it is the file's
    own integer-to-unit factor and changing it would not change loaded data.
    Give ``maxwell_filter`` the fine-calibration file for corrected gains
    (:meth:`Client.fine_calibration` with ``gains_applied=True``), whose
    magnetometer coefficients are 1 and whose gradiometer imbalances then
    hold exactly; the plain file's coefficients would correct the
    magnetometer gains a second time.

    What was applied (device, version, the stored document's sha256, how it
    was chosen and the time it was chosen for, the server) is recorded as a
    line of ``raw.info["description"]``, which FIF keeps across
    ``raw.save`` and :func:`mne.io.read_raw_fif`; read it back with
    :func:`applied_calibration`. (``info["proc_history"]`` is MaxFilter's
    record, which ``maxwell_filter`` reads; ``info["experimenter"]`` names a
    person.)
    """
    if not raw.preload:
        raise ValueError("apply_to_raw needs loaded data: raw.load_data() first")
    earlier = applied_calibration(raw.info)
    if earlier is not None:
        raise ValueError(
            f"this Raw already had megcal calibration {earlier.get('device')!r} version {earlier.get('version')} "
            "applied (see info['description']); applying another would divide the gains twice"
        )
    geometry, record = _chosen_geometry(raw, calibration, device=device, version=version, at=at)
    report = apply_to_info(raw.info, geometry, min_match=min_match, force=force, bads=bads)
    gains = {c["name"].replace(" ", ""): float(c["gain"]) for c in geometry["channels"]}
    picks = [raw.ch_names.index(n) for n in report.matched]
    g = np.array([gains[raw.ch_names[p].replace(" ", "")] for p in picks])
    if np.any(~np.isfinite(g)) or np.any(g <= 0):
        raise ValueError("the geometry holds a gain that is not a positive number")
    if picks:
        raw.apply_function(lambda x: x / g[:, None], picks=picks, channel_wise=False)
    report.gains = {raw.ch_names[p]: float(gi) for p, gi in zip(picks, g)}
    _record(raw.info, record)
    return report


# The line of info["description"] that records what apply_to_raw applied; JSON follows it.
RECORD_PREFIX = "megcal calibration applied: "


def applied_calibration(info) -> dict | None:
    """What :func:`apply_to_raw` applied to this Info's data, or None if it never did.

    Returns
    -------
    record : dict | None
        ``device``, ``version``, ``document_sha256`` (of the stored geometry
        document), ``chosen_by`` (``"meas_date"``, ``"at"``, ``"version"``,
        ``"active"`` or ``"given"``), ``valid_at`` (the ISO 8601 time the
        version was chosen for, or None), ``server`` and ``applied_at`` (UTC).
    """
    for line in (info["description"] or "").splitlines():
        if line.startswith(RECORD_PREFIX):
            return json.loads(line[len(RECORD_PREFIX):])
    return None


def _chosen_geometry(raw, calibration, *, device, version, at) -> tuple[dict, dict]:
    """The geometry to apply and the record of how it was chosen."""
    if isinstance(calibration, dict):
        if (device, version, at) != (None, None, None):
            raise ValueError("device, version and at choose what a Client fetches; with a geometry dict pass none of them")
        return calibration, _record_of(calibration, "given", None, None)
    if not isinstance(calibration, Client):
        raise TypeError(f"calibration must be a Client or a geometry dict; got {type(calibration).__name__}")
    if version is not None and at is not None:
        raise ValueError("pass version or at, not both")
    device = device or str((raw.info.get("device_info") or {}).get("serial") or "")
    if not device:
        raise ValueError("name the device (device='...'): raw.info['device_info']['serial'] does not")
    if version is not None:
        geometry, chosen_by, when = calibration.geometry(device, version), "version", None
    elif at is None and raw.info["meas_date"] is None:
        warnings.warn("raw.info['meas_date'] is not set, so the calibration valid when these data were recorded is "
                      f"unknown: applying device {device!r}'s active calibration of now", UserWarning, stacklevel=3)
        geometry, chosen_by, when = calibration.active_geometry(device), "active", None
    else:
        chosen_by, when = ("at", at) if at is not None else ("meas_date", raw.info["meas_date"])
        geometry = calibration.geometry_at(device, when)
    return geometry, _record_of(geometry, chosen_by, when, calibration.url)


def _record_of(geometry: dict, chosen_by: str, when: datetime | None, server: str | None) -> dict:
    return {
        "device": geometry.get("device"), "version": geometry.get("version"),
        "document_sha256": geometry.get("document_sha256"), "chosen_by": chosen_by,
        "valid_at": when.isoformat() if when is not None else None, "server": server,
        "applied_at": datetime.now(timezone.utc).isoformat(),
    }


def _record(info, record: dict) -> None:
    """Append the record to ``info["description"]``, which FIF keeps."""
    lines = [line for line in (info["description"] or "").splitlines() if line]
    info["description"] = "\n".join([*lines, RECORD_PREFIX + json.dumps(record, sort_keys=True)])


def _geometry_of(response: httpx.Response) -> dict:
    """A served geometry, with the full sha256 of its stored document."""
    _raise_for(response)
    geometry = response.json()
    geometry["document_sha256"] = response.headers.get(DOCUMENT_SHA256)
    return geometry


def _check_id(device: str) -> None:
    if not ID_PATTERN.match(device):
        raise ValueError(f"device must be an id like 'vectorview-1' ([A-Za-z0-9._-], up to 64); got {device!r}")


def _raise_for(response: httpx.Response) -> None:
    if response.is_error:
        try:
            detail = response.json().get("detail", response.text)
        except ValueError:
            detail = response.text
        raise ApiError(f"{response.request.method} {response.request.url.path}: {response.status_code} {detail}")


def _read_cache(path: Path) -> dict | None:
    try:
        cached = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(cached, dict) or not cached.get("etag") or "geometry" not in cached:
        return None
    return cached


def _write_cache(path: Path, content: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(content, f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _is_frame(frame) -> bool:
    F = np.asarray(frame, dtype=np.float64).reshape(3, 3)
    return bool(np.all(np.isfinite(F)) and np.max(np.abs(F @ F.T - np.eye(3))) < 1e-3)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-12:  # opposite: turn by pi about any axis perpendicular to a
        axis = np.cross(a, np.eye(3)[np.argmin(np.abs(a))])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)
