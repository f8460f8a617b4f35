"""Certified neural ODE models: vanilla NODE, CSODE (eq. 3), ICODE (eq. 5), the MPPI residual, bundle
confinement, their shared training loop, LMI certificates and safe weight I/O.

Heavy submodules (cvxpy) are imported by the caller, not here.
"""

from __future__ import annotations

from .io import default_model_path
from .residual import NOMINAL_EXTRINSIC, ResidualDynamics, ResidualNet, load_residual, save_residual

__all__ = [
    "NOMINAL_EXTRINSIC",
    "ResidualDynamics",
    "ResidualNet",
    "default_model_path",
    "load_residual",
    "save_residual",
]
