"""What every solver is given and what it hands back: the ``Problem``, the ``Fit`` and the ``Solver`` protocol.

Room of the house: the solvers' shared vocabulary. :mod:`.lm` and
:mod:`.simplex` each implement :class:`Solver`; :mod:`megcal_core.stages.fit`
picks one by name. This is the split of ``scipy.optimize.least_squares``
(one result type) from its methods (``trf``, ``dogbox``): the calibration
stages after the fit read a :class:`Fit` and never a solver's own result.

Status vocabulary. A :class:`FitStatus` is a word, not scipy's numbers: scipy's
``status == 1`` means "gtol satisfied", which none of these solvers tests.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..model import CalibratorModel, Geometry
from ..quality import QualityLimits
from ..sensors import SensorArray


class FitStatus(str, enum.Enum):
    """Why a solver stopped."""

    STEP = "step_below_tolerance"  # lm: no sensor moved more than xtol in a step
    COST = "cost_decrease_below_tolerance"  # lm: the cost decrease fell below ftol (relative) or ctol (chi2)
    STALLED = "no_step_decreases_cost"  # lm: a minimum to rounding; even tiny steps do not help
    SETTLED = "sensors_settled"  # simplex: no sensor moved more than tol_displacement in a sweep
    ITERATION_LIMIT = "iteration_limit"  # either: stopped by its iteration budget, not converged

    @property
    def success(self) -> bool:
        return self is not FitStatus.ITERATION_LIMIT


def sensor_parameters(twist, imbalance=None) -> np.ndarray:
    """Free parameters of each sensor: position (3), two tilts of the normal, gain, its twist and imbalance terms if fitted."""
    n = 6 + np.asarray(twist, int)
    return n if imbalance is None else n + np.sum(imbalance, axis=-1, dtype=int)


@dataclass(frozen=True)
class Problem:
    """What a solver fits: the data, the model and where to start.

    Attributes
    ----------
    amplitudes, sigma : ndarray, shape (n_channels, n_coils)
        Lock-in amplitudes and standard errors (T), signs resolved;
        ``sigma`` is ``inf`` on channels flagged before the fit.
    calibrator : CalibratorModel
    start : Geometry
        Nominal sensors, the calibrator pose of the initialisation, unit intensities.
    scan : SensorArray
        The nominal sensors as point sensors, for cheap starting scans.
    channel_mask, coil_mask : ndarray of bool
        Channels and coils usable after the data checks and initialisation.
    loss : str
    limits : QualityLimits
    imbalance_terms : {0, 1, 3}
        Imbalance terms to fit for each planar gradiometer where the data
        determine them: none, MaxFilter's 1-term (``ex``) or 3-term model.
    noise_dof : ndarray, shape (n_coils,) | None
        Degrees of freedom of the noise behind each coil's ``sigma``
        (:attr:`~megcal_core.lockin.LockIn.noise_dof`); None when ``sigma`` is known.
    """

    amplitudes: np.ndarray
    sigma: np.ndarray
    calibrator: CalibratorModel
    start: Geometry
    scan: SensorArray
    channel_mask: np.ndarray
    coil_mask: np.ndarray
    loss: str
    limits: QualityLimits
    imbalance_terms: int = 3
    noise_dof: np.ndarray | None = None


@dataclass(frozen=True)
class Fit:
    """A solver's outcome, the same for every solver.

    Attributes
    ----------
    geometry : Geometry
        In the solver's own gauge.
    coil_centers, coil_normals : ndarray, shape (n_coils, 3)
        Fitted coil centres (m) and unit normals in the same gauge.
    position_sd, normal_sd, gain_sd, twist_sd : ndarray, shape (n_channels,)
        Standard deviations (m, rad, dimensionless, rad); NaN where the
        solver gives none (the simplex, channels out of the fit, twists held)
        or the data do not determine the parameter.
    gives_sd : bool
        Whether the solver estimates uncertainties at all (lm does, the
        paper's simplex does not); where it does, a NaN sd means undetermined.
    in_fit : ndarray of bool, shape (n_channels,)
        Channels whose data the final fit used.
    twist : ndarray of bool, shape (n_channels,)
        Channels whose twist about the normal was fitted.
    coil_mask : ndarray of bool, shape (n_coils,)
        Coils the final fit used.
    misfit_channels, misfit_coils : dict of int to str
        What the fit left out because the model could not explain it, and why.
    iterations : int
    status : FitStatus
    message : str
    imbalance_fitted : ndarray of bool, shape (n_channels, 3) | None
        Imbalance terms the fit estimated (the others held at 0); None for a
        solver that fits none.
    imbalance_sd : ndarray, shape (n_channels, 3) | None
        Their standard deviations (MaxFilter's units); NaN where held.
    """

    geometry: Geometry
    coil_centers: np.ndarray
    coil_normals: np.ndarray
    position_sd: np.ndarray
    normal_sd: np.ndarray
    gain_sd: np.ndarray
    twist_sd: np.ndarray
    gives_sd: bool
    in_fit: np.ndarray
    twist: np.ndarray
    coil_mask: np.ndarray
    misfit_channels: dict
    misfit_coils: dict
    iterations: int
    status: FitStatus
    message: str
    imbalance_fitted: np.ndarray | None = None
    imbalance_sd: np.ndarray | None = None

    @property
    def success(self) -> bool:
        """Whether the solver stopped because it converged."""
        return self.status.success

    @property
    def n_parameters(self) -> int:
        """Free parameters of the final fit, with the intensities' one fixed gauge."""
        imbalance = None if self.imbalance_fitted is None else self.imbalance_fitted[self.in_fit]
        return int(np.sum(sensor_parameters(self.twist[self.in_fit], imbalance))) + int(self.coil_mask.sum()) - 1


class Solver(Protocol):
    """A calibration solver: ``fit = solver(problem)``."""

    def __call__(self, problem: Problem) -> Fit: ...
