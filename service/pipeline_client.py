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
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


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
    last_status : int | None
        The HTTP status of the last geometry request: 200 (fetched) or 304
        (the cached copy was still current).
    """

    def __init__(self, url: str, token: str, *, cache_dir=None, timeout: float = 30.0) -> None:
        self._http = httpx.Client(
            base_url=url.rstrip("/"), headers={"Authorization": f"Bearer {token}"}, timeout=timeout
        )
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.last_status: int | None = None

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def active_geometry(self, device: str) -> dict:
        """The device's active geometry, revalidated against the server.

        A cached copy is sent as ``If-None-Match``; on 304 the cached copy is
        returned, on 200 the new one replaces it (written atomically).

        Parameters
        ----------
        device : str
            The device id.

        Returns
        -------
        geometry : dict
            The served document: ``version``, ``status``, ``device``,
            ``channels`` (``name``, ``position``, ``ex``, ``ey``, ``normal``,
            ``gain``, their uncertainties and flags), ...
        """
        _check_id(device)
        path = self.cache_dir / f"{device}.active.json"
        cached = _read_cache(path)
        headers = {"If-None-Match": cached["etag"]} if cached else {}
        response = self._http.get(f"/v1/devices/{device}/calibrations/active", headers=headers)
        self.last_status = response.status_code
        if response.status_code == 304 and cached:
            return cached["geometry"]
        _raise_for(response)
        geometry = response.json()
        _write_cache(path, {"etag": response.headers.get("etag"), "geometry": geometry})
        return geometry

    def fine_calibration(self, device: str, version: int, fname) -> Path:
        """Download a version's MNE fine-calibration file to ``fname`` (``.dat``)."""
        _check_id(device)
        response = self._http.get(f"/v1/devices/{device}/calibrations/{int(version)}/fine-calibration.dat")
        _raise_for(response)
        fname = Path(fname)
        fname.write_bytes(response.content)
        return fname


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
    gains : dict
        With :func:`apply_to_raw`: the gain each channel's data was divided by.
    """

    matched: list[str] = field(default_factory=list)
    missing_in_geometry: list[str] = field(default_factory=list)
    missing_in_info: list[str] = field(default_factory=list)
    gains: dict[str, float] = field(default_factory=dict)


def apply_to_info(info, geometry: dict) -> ApplyReport:
    """Write the calibrated positions and frames into ``info["chs"][i]["loc"]``, in place.

    Parameters
    ----------
    info : mne.Info
        Its channels are in MNE's device frame, as the geometry is.
    geometry : dict
        As :meth:`Client.active_geometry` returns it.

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

    by_name = {ch["name"].replace(" ", ""): ch for ch in geometry["channels"]}
    meg = set(mne.pick_types(info, meg=True, ref_meg=False, exclude=()).tolist())
    report = ApplyReport()
    seen = set()
    for i, ch in enumerate(info["chs"]):
        key = ch["ch_name"].replace(" ", "")
        cal = by_name.get(key)
        if cal is None:
            if i in meg:
                report.missing_in_geometry.append(ch["ch_name"])
            continue
        seen.add(key)
        loc = np.array(ch["loc"], dtype=np.float64)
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
        ch["loc"] = loc
        report.matched.append(ch["ch_name"])
    report.missing_in_info = [c["name"] for c in geometry["channels"] if c["name"].replace(" ", "") not in seen]
    return report


def apply_to_raw(raw, geometry: dict) -> ApplyReport:
    """Apply the geometry to ``raw.info`` and correct every matched channel's gain, in place.

    Parameters
    ----------
    raw : mne.io.Raw
        Loaded (``preload=True``); apply once: the gain correction is not
        idempotent.
    geometry : dict
        As :meth:`Client.active_geometry` returns it.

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
    Do not also give ``maxwell_filter`` megcal's fine-calibration file: its
    magnetometer coefficients would correct the gains a second time.
    """
    if not raw.preload:
        raise ValueError("apply_to_raw needs loaded data: raw.load_data() first")
    report = apply_to_info(raw.info, geometry)
    gains = {c["name"].replace(" ", ""): float(c["gain"]) for c in geometry["channels"]}
    picks = [raw.ch_names.index(n) for n in report.matched]
    g = np.array([gains[raw.ch_names[p].replace(" ", "")] for p in picks])
    if np.any(~np.isfinite(g)) or np.any(g <= 0):
        raise ValueError("the geometry holds a gain that is not a positive number")
    if picks:
        raw.apply_function(lambda x: x / g[:, None], picks=picks, channel_wise=False)
    report.gains = {raw.ch_names[p]: float(gi) for p, gi in zip(picks, g)}
    return report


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
