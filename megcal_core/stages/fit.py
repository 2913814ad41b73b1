"""Stage 3, fit: hand the problem to the chosen :class:`~megcal_core.solvers.fit.Solver`.

Room of the house: the engine's switch between solvers; the solvers live in :mod:`megcal_core.solvers`.
"""

from __future__ import annotations

import numpy as np

from ..solvers.fit import Fit, Problem, Solver
from ..solvers.lm import fit_lm
from ..solvers.simplex import fit_simplex
from .initialise import Initialised
from .prepare import Prepared

SOLVERS: dict[str, Solver] = {"lm": fit_lm, "simplex": fit_simplex}


def fit(prepared: Prepared, initialised: Initialised) -> Fit:
    """Run the solver named by ``prepared.options.method``."""
    problem = Problem(
        amplitudes=initialised.amplitudes,
        sigma=prepared.sigma,
        calibrator=prepared.model,
        start=initialised.start,
        scan=prepared.scan,
        channel_mask=prepared.channel_mask,
        coil_mask=initialised.coil_mask,
        loss=prepared.options.loss,
        limits=prepared.options.limits,
        imbalance_terms=prepared.options.imbalance_terms,
        noise_dof=np.array([li.noise_dof for li in initialised.lockins]) if initialised.lockins else None,
    )
    return SOLVERS[prepared.options.method](problem)
