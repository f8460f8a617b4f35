"""``cert-mppi certify MODEL.npz``: compute, write or re-check an ISS certificate of a Koopman model.

Exit status: 0 feasible (or, with ``--check``, the stored certificate verifies), 1 infeasible (or the
check fails), 2 bad input (unreadable model, a certificate whose model sha256 does not match, ...).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pathlib import Path

    from ..koopman.model import KoopmanModel


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "certify",
        help="ISS certificate of a Koopman model (SDP + exact gamma* + numpy check); exit 0 feasible, 1 not",
        description="Certify SUBJECT of MODEL: 'model' = the predictor z+ = A z + B u + E w (eq. 7 on (A, E)), "
        "'estimator' = the error dynamics of the steady-state lifted Kalman filter. Computes gamma* exactly "
        "(symplectic pencil), solves the SDP (cvxpy), re-verifies the SDP's P in numpy. With --check, loads the "
        "certificate beside the model instead (refusing one whose model sha256 differs) and re-verifies it. "
        "A pose-frame (bilinear) model has other certificates: the ISS of its invariant block (re-derived in "
        "numpy) and its state filter's acceptance on held-out data (checked for its binding to the model).",
    )
    parser.add_argument(
        "model", help="Koopman model .npz, or an MPPI residual .json (its rollout-model certificate)"
    )
    parser.add_argument(
        "--subject", choices=("model", "estimator"), help="default: the model's primary subject"
    )
    parser.add_argument("--json", action="store_true", help="print the certificate as JSON")
    parser.add_argument(
        "--write", action="store_true", help="write MODEL.<subject>.cert.json beside the model"
    )
    parser.add_argument("--out", help="write the certificate to this path instead")
    parser.add_argument(
        "--check",
        nargs="?",
        const="",
        metavar="CERT",
        help="re-verify a stored certificate (default beside model)",
    )
    parser.add_argument("--margin", type=float, default=1e-7, help="LMI strictness margin (relative, 1e-7)")
    parser.add_argument("--solver", help="cvxpy solver (default CVXOPT if installed, else CLARABEL)")
    parser.add_argument("--formulation", choices=("auto", "primal", "reduced-dual"), default="auto")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from ..certify.certificate import (
        certificate_path,
        certify_model,
        load_certificate,
        verify_certificate,
        write_certificate,
    )
    from ..koopman.model import KoopmanModel

    model_path = Path(args.model)
    if model_path.suffix in (".json", ".safetensors"):
        return run_rollout(args, model_path)
    model = KoopmanModel.load(model_path)
    if model.frame.is_pose or model.is_bilinear:
        return run_pose(args, model, model_path)
    subject = args.subject or model.metadata.get("primary_subject", "model")
    if args.check is not None:
        cert_file = Path(args.check) if args.check else certificate_path(model_path, subject)
        cert = load_certificate(cert_file, model_path)
        check = verify_certificate(cert, model)
        record = {
            "certificate": str(cert_file),
            "subject": cert.subject,
            "feasible": cert.feasible,
            "gamma": cert.gamma,
            **check.to_dict(),
        }
        if args.json:
            print(json.dumps(record, indent=1))
        else:
            print(
                f"{cert_file}: subject={cert.subject} feasible={cert.feasible} gamma={cert.gamma} "
                f"re-verified ok={check.ok} max eig Psi={check.max_eig_psi:.3e} min eig P={check.min_eig_p:.3e}"
            )
        return 0 if check.ok else 1
    cert = certify_model(
        model,
        subject,
        margin=args.margin,
        solver=args.solver,
        formulation=args.formulation,
        created_by=" ".join(["cert-mppi", *sys.argv[1:]]),
    )
    if args.write or args.out:
        path = write_certificate(cert, model_path, args.out)
        cert = load_certificate(path, model_path)
        print(f"wrote {path}", file=sys.stderr)
    if args.json:
        print(cert.to_json(), end="")
    else:
        rel = cert.relative_difference
        ex = cert.exact
        sd = cert.sdp
        print(f"{model_path}: subject={cert.subject} ({cert.system.get('w')})")
        print(f"  feasible={cert.feasible} gamma={cert.gamma} spectral radius={cert.spectral_radius:.8g}")
        print(
            f"  exact gamma*={cert.gamma_exact} bracket=[{ex.get('lower')}, {ex.get('upper')}] "
            f"({ex.get('pencil_tests')} pencil tests, {1e3 * (ex.get('time_s') or 0):.1f} ms)"
        )
        print(
            f"  SDP {sd.get('formulation')}/{sd.get('solver')}: status={sd.get('status')} gamma={sd.get('gamma')} "
            f"({sd.get('variables')} variables, setup {sd.get('setup_time_s', 0):.2f} s, solve {sd.get('solve_time_s', 0):.2f} s)"
            f"; relative difference to exact: {rel if rel is None else f'{rel:.2e}'}"
        )
        print(
            f"  numpy check: ok={cert.check.get('ok')} max eig Psi={cert.check.get('max_eig_psi')} "
            f"min eig P={cert.check.get('min_eig_p')}; margin={cert.margin:g}"
        )
        print(f"  {cert.message}")
    return 0 if cert.feasible else 1


def run_pose(args: argparse.Namespace, model: KoopmanModel, model_path: str | Path) -> int:
    """The certificates of a pose-frame model: invariant block (computed or re-derived) and state filter."""
    import sys
    from pathlib import Path

    from ..certify.invariant_block import (
        certificate_path,
        certify_invariant_block,
        load_invariant_certificate,
        verify_invariant_block,
        write_invariant_certificate,
    )
    from ..certify.state_filter import certificate_path as filter_path
    from ..certify.state_filter import load_state_filter_certificate
    from ..core.errors import ConfigError

    if args.subject is not None:
        raise ConfigError(
            f"--subject {args.subject}: {model_path} is a pose-frame model; its certificates are the "
            "invariant block's ISS and the state filter's acceptance (no --subject)"
        )
    model_path = Path(model_path)
    if args.check is not None:
        cert_file = Path(args.check) if args.check else certificate_path(model_path)
        cert = load_invariant_certificate(cert_file, model_path)
        ok, reason = verify_invariant_block(cert, model)
        print(f"{cert_file}: subject=invariant-block feasible={cert.feasible} re-derived ok={ok}: {reason}")
        filter_file = filter_path(model_path)
        if filter_file.is_file():
            filter_cert = load_state_filter_certificate(filter_file, model_path)
            ok = ok and filter_cert.feasible
            print(
                f"{filter_file}: subject=state-filter feasible={filter_cert.feasible}: {filter_cert.message}"
            )
        return 0 if ok else 1
    cert = certify_invariant_block(model)
    if args.write or args.out:
        print(f"wrote {write_invariant_certificate(cert, model_path, args.out)}", file=sys.stderr)
    print(
        cert.to_json() if args.json else f"{model_path}: subject=invariant-block {cert.message}",
        end="\n" if not args.json else "",
    )
    return 0 if cert.feasible else 1


def run_rollout(args: argparse.Namespace, model_path: str | Path) -> int:
    """The rollout-model certificate of an MPPI residual (nominal bicycle + ICODE residual): computed
    (``--write`` writes ``MODEL.rollout.cert.json``) or, with ``--check``, re-derived from the weights."""
    import sys

    from ..certify.rollout_model import (
        certificate_path,
        certify_rollout_model,
        load_rollout_certificate,
        verify_rollout_certificate,
        write_rollout_certificate,
    )
    from ..neural.residual import load_residual

    model = load_residual(model_path, None)
    if args.check is not None:
        cert_file = args.check or certificate_path(model_path)
        verdict = verify_rollout_certificate(load_rollout_certificate(cert_file), model)
        print(f"{cert_file}: subject=rollout-model re-derived ok={verdict.ok}: {verdict.message}")
        return 0 if verdict.ok else 1
    cert = certify_rollout_model(model)
    if args.write:
        print(f"wrote {write_rollout_certificate(cert, model_path)}", file=sys.stderr)
    if args.json:
        print(cert.to_json(), end="")
    else:
        tube = cert.tube_euler.get(f"{cert.horizon:g}")
        print(
            f"{model_path}: subject=rollout-model L_residual={cert.L_residual:.6g} L_nominal={cert.L_nominal:.6g} "
            f"L_total={cert.L_total:.6g} 1/s; Euler tube at {cert.horizon:g} s for delta {cert.delta:g}: {tube:.4g}"
        )
    return 0
