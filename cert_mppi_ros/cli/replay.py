"""``cert-mppi replay BAG``: replay a recorded episode through fresh estimator and controller processes in
lockstep and compare their outputs with the recorded ones.

Exit status: 0 every step of a complete bag agrees; 1 a mismatch (a readable diff; also in a truncated
bag); 2 bad input or another error (not a bag, no recorded parameters); 3 the bag is truncated or
incomplete (cut off, damaged chunks, or fewer plant steps than the recorded episode had) and the steps it
holds agree: said in the report; ``--allow-truncated`` makes that 0, still printing the truncation."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="feed a bag's inputs to the estimator and controller and diff their outputs against the bag",
        description="Start the estimator and controller with the node parameters stored in BAG (recorded by "
        "`cert-mppi demo`), feed them the recorded measurements, applied controls, xi, reference path and "
        "certificate status step by step in lockstep, and compare the estimate, the estimator residual and "
        "the command of every step with the recorded ones. Exit 0 when all agree within the tolerances, 1 "
        "with a diff naming the first diverging step (a changed model or controller), 2 on bad input, 3 when "
        "the bag is truncated or incomplete (fewer plant steps than the recorded episode) and the steps it "
        "holds agree (0 with --allow-truncated; the truncation is reported either way).",
    )
    parser.add_argument("bag", help="bag directory")
    parser.add_argument("--steps", type=int, default=0, help="replay only the first N plant steps (0: all)")
    parser.add_argument(
        "--tol-state", type=float, default=1e-6, help="estimate state tolerance (default 1e-6)"
    )
    parser.add_argument(
        "--tol-cov", type=float, default=1e-8, help="estimate covariance tolerance (default 1e-8)"
    )
    parser.add_argument("--tol-residual", type=float, default=1e-6, help="residual tolerance (default 1e-6)")
    parser.add_argument("--tol-command", type=float, default=1e-5, help="command tolerance (default 1e-5)")
    parser.add_argument("--logs", default="", help="directory for the node logs (default: beside the bag)")
    parser.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID (default: from the pid)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--allow-truncated",
        action="store_true",
        help="exit 0 (not 3) for a truncated bag whose readable steps agree (the truncation is still reported)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from cert_mppi_ros.rostools.replay import Tolerances, replay_bag

    report = replay_bag(
        args.bag,
        Tolerances(args.tol_state, args.tol_cov, args.tol_residual, args.tol_command),
        log_dir=args.logs or None,
        domain_id=args.domain_id or None,
        max_steps=args.steps or None,
    )
    if args.json:
        out = dataclasses.asdict(report)
        out.update(ok=report.ok, matches=report.matches, truncated=report.truncated)
        print(json.dumps(out, indent=2))
    else:
        print(report.text())
    if not report.matches:
        return 1
    if report.truncated and not args.allow_truncated:
        return 3
    return 0
