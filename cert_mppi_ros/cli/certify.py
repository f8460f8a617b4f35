"""``cert-mppi certify MODEL.npz``: compute, write or re-check an ISS certificate of a Koopman model.

Exit status: 0 feasible (or, with ``--check``, the stored certificate verifies), 1 infeasible (or the
check fails), 2 bad input (unreadable model, a certificate whose model sha256 does not match, ...).
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "certify",
        help="ISS certificate of a Koopman model (SDP + exact gamma* + numpy check); exit 0 feasible, 1 not",
        description="Certify SUBJECT of MODEL: 'model' = the predictor z+ = A z + B u + E w (eq. 7 on (A, E)), "
        "'estimator' = the error dynamics of the steady-state lifted Kalman filter. Computes gamma* exactly "
        "(symplectic pencil), solves the SDP (cvxpy), re-verifies the SDP's P in numpy. With --check, loads the "
        "certificate beside the model instead (refusing one whose model sha256 differs) and re-verifies it.",
    )
    parser.add_argument("model", help="Koopman model .npz")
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
    model = KoopmanModel.load(model_path)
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
