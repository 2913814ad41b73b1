"""The solvers: the joint least squares (lm) and the seed paper's algorithm (simplex), both behind solvers.fit.Solver.

Room of the house: the engine's workshop; see :mod:`.fit` for what every solver is given and returns.
"""
