"""Koopman EDMD models: ``from cert_mppi_ros.koopman import KoopmanModel``.

``KoopmanModel.load(path).predict(x0, controls, xi)``: x0 (B, n) in the plant's state coordinates, controls
(B, T, m), xi (B, T, k) -> states (B, T+1, n). See :mod:`cert_mppi_ros.koopman.model` (the artifact),
:mod:`~cert_mppi_ros.koopman.frame` (world or pose frame) and :mod:`~cert_mppi_ros.koopman.training`
(streamed EDMD).
"""

from .frame import PoseFrame
from .model import KoopmanModel

__all__ = ["KoopmanModel", "PoseFrame"]
