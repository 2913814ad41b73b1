"""The calibration as explicit stages, each a pure function handing a frozen dataclass to the next.

Room of the house: the engine's pipeline.

::

    amplitudes, sigma, flags
        -> prepare          Prepared      checked data, masks, nominal sensors
        -> initialise       Initialised   dipoles, dead coils, calibrator pose, signs
        -> fit              Fit           a Solver (lm or simplex) from solvers/
        -> to_helmet_frame  InHelmetFrame gauge fixing, result flags, Kabsch frame
        -> judge            Judgement     chi2, dipole gap, pose physics, gates
        -> document         GeometryDocument

:func:`megcal_core.calibrate.calibrate` runs the lock-in first and then
these, in this order.
"""
