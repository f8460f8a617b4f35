"""Post-training evaluation: prediction errors (overall and per extrinsic condition) and certificates.

:func:`evaluate_model` returns a JSON-ready record that the trainer stores in the artifact's metadata:

* ``prediction``: per-state RMSE after one step, after ``eval_horizon`` steps and averaged over the horizon,
  on the evaluation windows, for the model and (residual only) for the nominal plant at ``xi_nom``;
* ``conditions`` (residual only): the same split by the extrinsic input over the window, as the
  benchmark record's ``evaluation_conditions`` name them. Bicycle:
  ``low_friction`` (mu < 0.5 throughout), ``strong_wind`` (|wind| > 3 m/s throughout), ``benign``
  (mu > 0.8 and |wind| < 1 throughout). Duffing: ``strong_forcing`` (a_w > 0.6), ``weak_forcing`` (a_w < 0.2);
* ``certificate``: CSODE -- the sector check (Assumption 1), Omega of eq. (4) (``omega``; its
  ``overshoot_sqrt_cond_p`` is the paper's ``gamma_NN = sqrt(cond P)``, an overshoot constant) and the L2 gains of
  the S-procedure LMI (:func:`~cert_mppi_ros.certify.neural_lmi.l2_gain_lmi`, sector of Assumption 1, output the latent
  state ``z``): ``gamma_l2`` (= ``omega.gamma_nn``) for Theorem 1's additive disturbance ``w`` (``B = I``) and
  ``gamma_l2_control`` for the control features ``u~`` through ``B_theta``, with the full results under
  ``l2_gain``; ICODE -- the contraction LMIs; latent models also report the bundle loss (Theorem 1's
  ``delta_b^2``) and its square root.
"""

from __future__ import annotations

from typing import Any

import torch

from ..certify.neural_lmi import l2_gain_lmi, solve_omega
from ..plants.benchmark import get_benchmark
from .csode import CSODE, sector_check
from .icode import ICODE, interaction_spectrum
from .latent import LatentODE
from .residual import ResidualDynamics
from .rollout import Windows, prediction_errors, rollout_continuous


def condition_masks(benchmark: str, windows: Windows) -> dict[str, torch.Tensor]:
    """Boolean masks (W,) of the benchmark record's ``evaluation_conditions`` (see the module docstring):
    a window is in a condition when every :class:`~cert_mppi_ros.plants.benchmark.Bound` holds at each step."""
    xi = windows.extrinsic
    masks = {}
    for name, bounds in get_benchmark(benchmark).evaluation_conditions:
        mask = torch.ones(xi.shape[0], dtype=torch.bool)
        for bound in bounds:
            value = (
                xi[..., bound.extrinsic_index].abs() if bound.magnitude else xi[..., bound.extrinsic_index]
            )
            if bound.low is not None:
                mask &= (value > bound.low).all(1)
            if bound.high is not None:
                mask &= (value < bound.high).all(1)
        masks[name] = mask
    return masks


def _nominal_rollout(model: ResidualDynamics):
    class _Nominal:
        state_dim, control_dim, extrinsic_dim = model.state_dim, model.control_dim, model.extrinsic_dim

        @staticmethod
        def derivative(time, state, control, extrinsic):
            del extrinsic
            return model.nominal_derivative(time, state, control)

    nominal = _Nominal()
    return lambda t0, x0, u, xi, dt: rollout_continuous(nominal, t0, x0, u, xi, dt)


def _improvement(model: dict[str, list[float]], nominal: dict[str, list[float]]) -> dict[str, list[float]]:
    """Ratio model / nominal RMSE per metric and state (< 1 means the residual helps)."""
    return {
        key: [m / n if n > 0 else float("nan") for m, n in zip(model[key], nominal[key], strict=True)]
        for key in model
    }


def evaluate_model(model: Any, benchmark: str, windows: Windows, dt: float, seed: int = 0) -> dict[str, Any]:
    """Evaluate a trained model on ``windows`` (long-horizon evaluation windows); see the module doc."""
    out: dict[str, Any] = {"windows": len(windows), "horizon_steps": windows.horizon}
    out["prediction"] = prediction_errors(model.rollout, windows, dt)
    if isinstance(model, ResidualDynamics):
        nominal = _nominal_rollout(model)
        out["nominal_prediction"] = prediction_errors(nominal, windows, dt)
        out["ratio_to_nominal"] = _improvement(out["prediction"], out["nominal_prediction"])
        conditions: dict[str, Any] = {}
        for name, mask in condition_masks(benchmark, windows).items():
            count = int(mask.sum())
            entry: dict[str, Any] = {"windows": count}
            if count > 0:
                sub = windows.select(mask.nonzero().reshape(-1))
                entry["residual"] = prediction_errors(model.rollout, sub, dt)
                entry["nominal"] = prediction_errors(nominal, sub, dt)
                entry["ratio_to_nominal"] = _improvement(entry["residual"], entry["nominal"])
            conditions[name] = entry
        out["conditions"] = conditions
    if isinstance(model, LatentODE):
        bundle = model.bundle_loss(windows, dt)
        out["bundle_loss"] = bundle
        out["delta_b"] = bundle**0.5
    if isinstance(model, CSODE):
        sector = sector_check(model, windows, dt, seed=seed)
        with torch.no_grad():
            A, B = model.A.double().numpy(), model.B.double().numpy()
        omega = solve_omega(A, model.kappa)
        control = l2_gain_lmi(
            A,
            B,
            model.kappa,
            system="the CSODE latent dynamics dz = A_theta z + Phi_theta(z, xi) + B_theta u~ "
            "(u~: the control features), output z",
            names=("Phi_theta", "u~", "z"),
        )
        out["certificate"] = {
            "type": "csode_omega_eq4",
            "sector": sector,
            "omega": omega.to_dict(),
            "gamma_l2": omega.gamma_nn,
            "gamma_l2_control": control.gamma,
            "l2_gain": {"disturbance": omega.l2_gain, "control": control.to_dict()},
        }
    if isinstance(model, ICODE):
        cert = model.certificate()
        out["certificate"] = {"type": "icode_contraction", **cert.to_dict(), **interaction_spectrum(model)}
    return out
