"""The pipeline client's apply_to_info refuses a geometry that is not the Info's device (issue 16).

The Info is MNE's own canonical Neuromag Vectorview Info (306 channels named
``MEG 0113``..., planar gradiometers and magnetometers), not one megcal built.
"""

import copy
import warnings

import mne
import numpy as np
import pytest

from service.pipeline_client import GeometryMismatch, apply_to_info


@pytest.fixture
def neuromag():
    return mne.channels.read_meg_canonical_info("neuromag", verbose=False)


def _geometry_of(info, device="vectorview-1", shift=0.0):
    """A geometry document with the Info's own channels, names, coil types and frames, moved by ``shift`` m in x."""
    channels = []
    for ch in info["chs"]:
        loc = ch["loc"].astype(float)
        channels.append({"name": ch["ch_name"], "position": list(loc[:3] + [shift, 0, 0]), "ex": list(loc[3:6]),
                         "ey": list(loc[6:9]), "normal": list(loc[9:12]), "coil_type": int(ch["coil_type"]), "gain": 1.0})
    return {"device": device, "version": 1, "status": "active", "channels": channels}


def _point_magnetometers(n=306):
    """The issue's geometry: a 306-channel device of point magnetometers named MEG0001..MEG0306."""
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(n, 3)) * 0.1
    return {"device": "sim-306", "version": 1, "status": "active", "channels": [
        {"name": f"MEG{i + 1:04d}", "position": list(p), "normal": [0.0, 0.0, 1.0], "ex": None, "ey": None, "gain": 1.0}
        for i, p in enumerate(positions)]}


def test_a_point_magnetometer_device_is_refused_on_a_neuromag_info_naming_what_it_found(neuromag):
    before = np.array([ch["loc"] for ch in neuromag["chs"]])
    with pytest.raises(GeometryMismatch) as refused:
        apply_to_info(neuromag, _point_magnetometers())
    message = str(refused.value)
    # 24 names (MEG0111, MEG0113, ...) match once spaces are ignored: most are gradiometers
    assert "disagree on coil type" in message and "MEG 0113 is coil type 3012 in the Info but 1 (a point magnetometer)" in message
    assert "only 24 of the Info's 306 MEG channels are in the geometry" in message and "force=True" in message
    np.testing.assert_array_equal([ch["loc"] for ch in neuromag["chs"]], before)  # nothing written


def test_force_applies_with_a_warning_naming_the_problems(neuromag):
    with pytest.warns(UserWarning, match="disagree on coil type"):
        report = apply_to_info(neuromag, _point_magnetometers(), force=True)
    assert len(report.matched) == 24 and len(report.problems) == 2
    moved = neuromag["chs"][neuromag["ch_names"].index("MEG 0113")]["loc"][:3]
    assert np.linalg.norm(moved) > 0  # it was written, as asked


def test_the_info_s_own_device_applies_silently(neuromag):
    geometry = _geometry_of(neuromag, shift=1e-3)
    with warnings.catch_warnings(action="error"):  # no warning at all
        report = apply_to_info(neuromag, geometry)
    assert len(report.matched) == 306 and report.problems == [] and report.missing_in_info == []
    # the 1 mm shift lands exactly (float64 kept)
    np.testing.assert_array_equal(neuromag["chs"][0]["loc"][:3], geometry["channels"][0]["position"])


def test_a_geometry_of_another_device_than_the_info_names_is_refused(neuromag):
    info = copy.deepcopy(neuromag)
    with info._unlock():
        info["device_info"] = {"serial": "vectorview-2"}
    with pytest.raises(GeometryMismatch, match="recorded on device 'vectorview-2', the geometry is of 'vectorview-1'"):
        apply_to_info(info, _geometry_of(info, device="vectorview-1"))
    assert apply_to_info(info, _geometry_of(info, device="vectorview-2")).problems == []


def test_the_share_that_must_match_is_settable(neuromag):
    half = _geometry_of(neuromag)
    half["channels"] = half["channels"][:153]
    with pytest.raises(GeometryMismatch, match=r"only 153 of the Info's 306 MEG channels .*at least 90% needed"):
        apply_to_info(copy.deepcopy(neuromag), half)
    report = apply_to_info(neuromag, half, min_match=0.5)
    assert len(report.matched) == 153 and len(report.missing_in_geometry) == 153
    with pytest.raises(ValueError, match="between 0 and 1"):
        apply_to_info(neuromag, half, min_match=50)
