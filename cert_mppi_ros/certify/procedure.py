r"""The Koopman+ISS procedure: re-identify with increasing regularization until the LMI is feasible.

Starting from the fitter's regularization ``lambda_0``, each attempt fits ``(A, B, E)`` with
``lambda_i = lambda_0 * factor^i``, computes the spectral radius and the exact gamma* of the certificate's
subject, and (when gamma* is finite) the full certificate (SDP + numpy check); the first attempt whose
certificate is feasible ends the procedure. Every attempt is recorded with its one-step and multi-step test
RMSEs, so a certificate that only holds because the regularization wrecked the predictions shows that loss
next to its gamma (``loss_vs_first``: the RMSE ratios of the certified model to the first attempt).

Tikhonov shrinkage pulls A towards 0 and therefore, eventually, inside the unit circle; for the bicycle's
'model' subject (integrating positions) that takes a lambda at which the predictions are poor, which is why
the bicycle's shipped certificate is about the estimator instead (docs/koopman.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from tqdm import tqdm

from ..core.errors import ConfigError
from ..koopman.model import KoopmanModel
from .certificate import Certificate, certify_model, check_subject
from .sdp import DEFAULT_MARGIN


@dataclass(frozen=True)
class ProcedureResult:
    """The model and certificate of the last attempt (the certified one if any), and all attempts."""

    model: KoopmanModel
    certificate: Certificate
    attempts: list[dict[str, Any]]

    @property
    def feasible(self) -> bool:
        return self.certificate.feasible


def _headline(metrics: dict[str, Any]) -> dict[str, Any]:
    """Compact RMSEs of an evaluation: one-step per state, and relifted / lifted at the longest horizon."""
    out: dict[str, Any] = {"one_step": metrics["one_step"]["rmse"]}
    for kind in ("relifted", "lifted"):
        ms = metrics.get("multi_step", {}).get(kind)
        if ms:
            last = max(ms["rmse_at_step"], key=int)
            out[f"{kind}_{last}_steps"] = ms["rmse_at_step"][last]
    return out


def koopman_iss(
    fit: Callable[[float], KoopmanModel],
    evaluate: Callable[[KoopmanModel], dict[str, Any]],
    subject: str,
    start: float,
    factor: float = 10.0,
    max_attempts: int = 10,
    margin: float = DEFAULT_MARGIN,
    solver: str | None = None,
    progress: bool = False,
) -> ProcedureResult:
    """Run the procedure (module docstring).

    Parameters
    ----------
    fit : ``lambda -> KoopmanModel`` (e.g. :meth:`KoopmanFitter.fit`).
    evaluate : ``model -> metrics`` (e.g. :meth:`KoopmanFitter.evaluate`).
    subject : 'model' or 'estimator'.
    start : first (relative) regularization, >= 0; a start of 0 is followed by ``1e-10 * factor^i``.
    factor : growth factor > 1; max_attempts : >= 1.
    """
    check_subject(subject)
    if not (np.isfinite(start) and start >= 0):
        raise ConfigError(f"start regularization={start!r} must be finite and >= 0")
    if not (np.isfinite(factor) and factor > 1):
        raise ConfigError(f"factor={factor!r} must be > 1")
    if int(max_attempts) < 1:
        raise ConfigError(f"max_attempts={max_attempts!r} must be >= 1")
    attempts: list[dict[str, Any]] = []
    first: dict[str, Any] | None = None
    model = cert = metrics = None
    lam = float(start)
    bar = tqdm(range(int(max_attempts)), desc=f"Koopman+ISS ({subject})", unit="fit", disable=not progress)
    for i in bar:
        if i > 0:
            lam = lam * factor if lam > 0 else 1e-10
        model = fit(lam)
        metrics = evaluate(model)
        first = first or metrics
        model.metadata["prediction"] = metrics
        model.metadata["residual_norm_rms"] = metrics["one_step"]["lifted_residual_rms"]
        cert = certify_model(model, subject, margin=margin, solver=solver)
        attempts.append(
            {
                "attempt": i,
                "regularization": lam,
                "spectral_radius_A": model.spectral_radius(),
                "spectral_radius_subject": cert.spectral_radius,
                "gamma_exact": cert.gamma_exact,
                "gamma": cert.gamma,
                "feasible": cert.feasible,
                "sdp_status": cert.sdp.get("status"),
                "prediction": _headline(metrics),
            }
        )
        bar.set_postfix(lam=f"{lam:.1e}", rho=f"{cert.spectral_radius:.5f}", feasible=cert.feasible)
        if cert.feasible:
            break
    bar.close()
    assert model is not None and cert is not None and metrics is not None and first is not None
    summary = {
        "certified_model": _headline(metrics),
        "first_attempt": _headline(first),
        "loss_vs_first": _loss(first, metrics) if len(attempts) > 1 else None,
        "attempts": len(attempts),
    }
    model.metadata["procedure"] = attempts
    model.metadata["prediction_summary"] = summary
    cert = replace(cert, procedure=attempts, prediction=summary)
    return ProcedureResult(model, cert, attempts)


def _loss(first: dict[str, Any], last: dict[str, Any]) -> dict[str, Any]:
    """RMSE ratios certified / first attempt (> 1 means the certified model predicts worse)."""
    out: dict[str, Any] = {}
    a, b = _headline(first), _headline(last)
    for key in a:
        if key in b:
            out[key] = {
                name: (b[key][name] / a[key][name] if a[key][name] not in (0, None) else None)
                for name in a[key]
            }
    return out
