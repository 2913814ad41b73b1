"""Stage 6, document: write what the stages found as the contract's GeometryDocument.

Room of the house: the engine's scribe; nothing is computed here that a later reader would need to recompute.
"""

from __future__ import annotations

import time
from datetime import datetime, timezone

import numpy as np

from ..contract import CalibratorPose, ChannelGeometry, CoilGeometry, FitSummary, GeometryDocument
from ..solvers.fit import Fit
from .helmet_frame import InHelmetFrame
from .initialise import Initialised
from .judge import Judgement
from .prepare import Prepared

FRAME = (
    "Helmet frame of the device, in metres: the rigid motion that best maps the calibrated "
    "positions of the unflagged sensors of the helmet (reference channels left out) onto their "
    "nominal positions is the identity. Gains are "
    "relative to the calibrator's nominal coil moments: the geometric mean of the fitted coil "
    "intensities, but those flagged intensity, is 1. Normals point out of the helmet and gains are positive."
)


def document(prepared: Prepared, initialised: Initialised, fit: Fit, framed: InHelmetFrame, judgement: Judgement) -> GeometryDocument:
    """The geometry document of one calibration (without the lock-in section, which :func:`calibrate` adds)."""
    out, nominal = framed.geometry, prepared.nominal
    coil_flags = [list(f) for f in initialised.coil_flags]
    for k, reason in (fit.misfit_coils | framed.coil_flags).items():
        coil_flags[k].append(reason)
    return GeometryDocument(
        device=prepared.device.id,
        session=prepared.options.session_id,
        method=prepared.options.method,
        created_at=datetime.now(timezone.utc),
        frame=FRAME,
        channels=[_channel(i, name, prepared, fit, framed) for i, name in enumerate(nominal.names)],
        coils=[
            CoilGeometry(
                index=k,
                position=tuple(framed.coil_centers[k]),
                normal=tuple(framed.coil_normals[k]),
                intensity=float(out.intensities[k]),
                flags=coil_flags[k],
            )
            for k in range(len(coil_flags))
        ],
        calibrator_pose=CalibratorPose(
            rotation=tuple(tuple(row) for row in out.pose.rotation),
            translation=tuple(out.pose.translation),
        ),
        fit=FitSummary(
            residual_rms=judgement.residual_rms,
            chi2_per_dof=judgement.chi2_per_dof,
            seconds=time.perf_counter() - prepared.started,
            iterations=fit.iterations,
            status=fit.status.value,
            message=fit.message,
            success=fit.success,
        ),
        gates=list(judgement.gates),
        bads=[name for name, flags in zip(nominal.names, framed.channel_flags) if flags],
    )


def _channel(i: int, name: str, prepared: Prepared, fit: Fit, framed: InHelmetFrame) -> ChannelGeometry:
    sensors, calibrated = framed.geometry.sensors, bool(framed.calibrated[i])
    twisted = calibrated and bool(fit.twist[i])
    imbalance, imbalance_sd = _imbalance(i, prepared, fit, framed)
    fitted = (["position", "normal", "twist", "gain"] if twisted else ["position", "normal", "gain"]) if calibrated else []
    if imbalance_sd is not None and any(sd is not None for sd in imbalance_sd):
        fitted.append("imbalance")
    return ChannelGeometry(
        name=name,
        position=tuple(sensors.positions[i]),
        normal=tuple(sensors.normals[i]),
        ex=tuple(sensors.rotations[i, :, 0]),
        ey=tuple(sensors.rotations[i, :, 1]),
        coil_type=prepared.nominal.coil_types[i],
        reference=bool(prepared.reference[i]),
        gain=float(sensors.gains[i]),
        position_sd=_finite_or_none(fit.position_sd[i]) if calibrated else None,
        normal_sd=_finite_or_none(fit.normal_sd[i]) if calibrated else None,
        gain_sd=_finite_or_none(framed.gain_sd[i]) if calibrated else None,
        twist_sd=_finite_or_none(fit.twist_sd[i]) if twisted else None,
        imbalance=imbalance,
        imbalance_sd=imbalance_sd,
        fitted=fitted,
        flags=list(framed.channel_flags[i]),
    )


def _imbalance(i: int, prepared: Prepared, fit: Fit, framed: InHelmetFrame):
    """A planar gradiometer's imbalance terms and their sd (None where held at 0), or None for other channels."""
    terms = prepared.options.imbalance_terms
    if not terms or not framed.geometry.sensors.imbalanced[i]:
        return None, None
    values = [float(b) for b in framed.geometry.sensors.imbalance[i, :terms]]
    if not framed.calibrated[i] or fit.imbalance_sd is None:
        return values, [None] * terms
    return values, [_finite_or_none(sd) for sd in fit.imbalance_sd[i, :terms]]


def _finite_or_none(x) -> float | None:
    return float(x) if np.isfinite(x) else None
