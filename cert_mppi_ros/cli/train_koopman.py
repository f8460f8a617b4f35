"""``cert-mppi train koopman``: EDMD with inputs, then the Koopman+ISS procedure and the certificate.

Writes ``MODEL.npz`` and ``MODEL.<subject>.cert.json`` beside it. Exit status 0 when the certificate is
feasible, 1 when it is not after all attempts (the model is written anyway: it is the uncertified
Koopman predictor), 2 on bad input.

``--frame pose --bilinear`` (bicycle): the translation- and rotation-invariant bilinear model
(:mod:`cert_mppi_ros.koopman.frame`); it is certified by the ISS certificate of its invariant block
(:mod:`cert_mppi_ros.certify.invariant_block`, ``MODEL.invariant-block.cert.json``), identified once (the
graded fit needs no regularization sweep).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pathlib import Path

    from ..certify.procedure import ProcedureResult
    from ..koopman.training import KoopmanFitter


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "koopman",
        help="fit a Koopman model (EDMD with inputs) and certify it (ISS LMI, eq. 7)",
        description="Stream the dataset shards once (bounded memory), fit z+ = A z + B u + E w with Tikhonov "
        "regularization, evaluate one- and multi-step test RMSEs, then certify: subject 'model' (the predictor, "
        "eq. 7 on (A, E)) or 'estimator' (the lifted Kalman filter's error dynamics). Unless --no-reidentify, "
        "an infeasible LMI triggers re-identification with regularization x --factor, each attempt recorded.",
    )
    parser.add_argument("--data", required=True, help="training dataset directory (cert-mppi dataset)")
    parser.add_argument("--test", help="test dataset directory (default: hold out --test-fraction)")
    parser.add_argument("--out", required=True, help="model file to write, e.g. models/koopman_duffing.npz")
    parser.add_argument("--dictionary", choices=("polynomial", "sindy-rbf"), default="polynomial")
    parser.add_argument("--degree", type=int, default=3, help="polynomial degree (default 3)")
    parser.add_argument("--sindy-degree", type=int, default=3, help="SINDy candidate degree (default 3)")
    parser.add_argument("--sindy-threshold", type=float, default=0.05, help="STLSQ threshold (default 0.05)")
    parser.add_argument("--rbf-count", type=int, default=20, help="RBFs in sindy-rbf (default 20)")
    parser.add_argument("--rbf-width", type=float, help="RBF width (default: median heuristic)")
    parser.add_argument("--regularization", type=float, default=1e-8, help="relative Tikhonov lambda (1e-8)")
    parser.add_argument(
        "--subject",
        choices=("auto", "model", "estimator"),
        default="auto",
        help="what to certify (auto: duffing -> model, bicycle -> estimator)",
    )
    parser.add_argument("--no-reidentify", action="store_true", help="certify once, no regularization sweep")
    parser.add_argument("--factor", type=float, default=10.0, help="regularization growth per attempt (10)")
    parser.add_argument("--max-attempts", type=int, default=10, help="attempts of the procedure (10)")
    parser.add_argument("--margin", type=float, default=1e-7, help="LMI strictness margin (relative, 1e-7)")
    parser.add_argument("--solver", help="cvxpy solver (default CVXOPT if installed, else CLARABEL)")
    parser.add_argument(
        "--measurement-std", type=float, nargs="+", help="state measurement noise std for the estimator"
    )
    parser.add_argument("--test-fraction", type=float, default=0.1)
    parser.add_argument("--max-trajectories", type=int, help="use only the first N training trajectories")
    parser.add_argument("--eval-trajectories", type=int, default=64, help="test trajectories for rollouts")
    parser.add_argument("--seed", type=int, default=0, help="seed of the RBF centre choice (default 0)")
    parser.add_argument(
        "--frame",
        choices=("world", "pose"),
        default="world",
        help="lift in world coordinates, or in the frame of the prediction's initial pose (bicycle)",
    )
    parser.add_argument(
        "--bilinear", action="store_true", help="input-state coupling sum_k q_k K_k z, q = [u, w, u (x) w]"
    )
    parser.add_argument(
        "--anchor-steps", type=int, default=100, help="pose frame: samples per anchor pose (100 = 2 s)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing model file")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..certify.certificate import write_certificate
    from ..certify.procedure import koopman_iss
    from ..core.errors import ConfigError
    from ..koopman.training import KoopmanConfig, KoopmanFitter, primary_subject

    out = Path(args.out)
    if out.suffix != ".npz":
        raise ConfigError(f"--out {str(out)!r} must end in .npz")
    if out.exists() and not args.force:
        raise ConfigError(f"--out {str(out)!r} exists (pass --force to overwrite)")
    config = KoopmanConfig(
        dictionary=args.dictionary,
        degree=args.degree,
        sindy_degree=args.sindy_degree,
        sindy_threshold=args.sindy_threshold,
        rbf_count=args.rbf_count,
        rbf_width=args.rbf_width,
        regularization=args.regularization,
        test_fraction=args.test_fraction,
        max_trajectories=args.max_trajectories,
        eval_trajectories=args.eval_trajectories,
        measurement_std=tuple(args.measurement_std) if args.measurement_std else None,
        seed=args.seed,
        frame=args.frame,
        bilinear=args.bilinear,
        anchor_steps=args.anchor_steps,
    )
    fitter = KoopmanFitter(args.data, config, test=args.test, progress=not args.quiet)
    if config.frame == "pose":
        return run_pose(fitter, out)
    subject = primary_subject(fitter.benchmark) if args.subject == "auto" else args.subject
    result = koopman_iss(
        fitter.fit,
        fitter.evaluate,
        subject,
        start=config.regularization,
        factor=args.factor,
        max_attempts=1 if args.no_reidentify else args.max_attempts,
        margin=args.margin,
        solver=args.solver,
        progress=not args.quiet,
    )
    model = result.model
    model.metadata["timings"] = fitter.timings_
    model.save(out)
    cert_path = write_certificate(result.certificate, out)
    print_summary(fitter.dictionary_.size, result, out, cert_path)
    return 0 if result.feasible else 1


def run_pose(fitter: KoopmanFitter, out: Path) -> int:
    """Fit, evaluate and save a pose-frame model, then certify its invariant block (ISS) and its state
    filter (acceptance on the held-out data, measurement noise = the model's R)."""
    import numpy as np

    from ..certify.invariant_block import certify_invariant_block, write_invariant_certificate
    from ..certify.state_filter import (
        calibrate_process_noise,
        certify_state_filter,
        write_state_filter_certificate,
    )
    from ..koopman.state_filter import PROCESS_SCALE_KEY

    model = fitter.fit()
    prediction = fitter.evaluate(model)
    model.metadata["prediction"] = prediction
    model.metadata["timings"] = fitter.timings_
    if fitter.test_dataset is not None:
        held_out, first = fitter.test_dataset.path, 0
    else:
        held_out, first = fitter.dataset.path, fitter.train_count_
    std = np.sqrt(np.diag(model.R))
    factor, table = calibrate_process_noise(model, held_out, std, first=first)
    model.metadata[PROCESS_SCALE_KEY] = factor
    model.metadata["state_filter_calibration"] = {"mean_nis_by_scale": table, "target": model.state_dim}
    model.save(out)
    cert = certify_invariant_block(model)
    cert_path = write_invariant_certificate(cert, out)
    filter_cert = certify_state_filter(model, held_out, std, first=first)
    filter_path = write_state_filter_certificate(filter_cert, out)
    one = ", ".join(f"{k}={v:.3g}" for k, v in prediction["one_step"]["rmse"].items())
    print(
        f"model {out}: {model.benchmark}, {model.frame.describe()}, "
        f"{'bilinear' if model.is_bilinear else 'linear'}, lifted dimension N={model.lifted_dim}"
    )
    print(f"  one-step RMSE (anchor frame): {one}")
    print(
        f"  state filter: Q x {factor:g} (mean NIS closest to n = {model.state_dim} on held-out data: {table})"
    )
    for kind, row in prediction["multi_step"].items():
        at = row["rmse_at_step"][str(row["horizon_steps"])]
        print(f"  {kind} {row['horizon_steps']} steps: " + ", ".join(f"{k}={v:.3g}" for k, v in at.items()))
    print(f"certificate {cert_path}: subject=invariant-block feasible={cert.feasible}")
    print(f"  {cert.message}")
    print(f"certificate {filter_path}: subject=state-filter feasible={filter_cert.feasible}")
    print(f"  {filter_cert.message}")
    return 0 if cert.feasible and filter_cert.feasible else 1


def print_summary(size: int, result: ProcedureResult, model_path: Path, cert_path: Path) -> None:
    """Attempt table and the certificate's headline numbers."""
    cert = result.certificate
    model = result.model
    print(
        f"model {model_path}: {model.benchmark}, lifted dimension N={size}, dictionary {model.dictionary.kind}"
    )
    print(f"{'lambda':>10} {'rho(A)':>10} {'rho(subj)':>10} {'gamma*':>12} {'feasible':>9}  one-step RMSE")
    for a in result.attempts:
        g = a["gamma_exact"]
        one = ", ".join(f"{k}={v:.3g}" for k, v in a["prediction"]["one_step"].items())
        print(
            f"{a['regularization']:>10.1e} {a['spectral_radius_A']:>10.6f} {a['spectral_radius_subject']:>10.6f} "
            f"{(g if g is not None else float('inf')):>12.5g} {a['feasible']!s:>9}  {one}"
        )
    last = result.attempts[-1]["prediction"]
    for key, row in last.items():
        if key != "one_step":
            print(f"  {key}: " + ", ".join(f"{k}={v:.3g}" for k, v in row.items()))
    rel = cert.relative_difference
    print(
        f"certificate {cert_path}: subject={cert.subject} feasible={cert.feasible} gamma={cert.gamma} "
        f"gamma*_exact={cert.gamma_exact} rel.diff={rel if rel is None else f'{rel:.2e}'}"
    )
    print(f"  {cert.message}")
