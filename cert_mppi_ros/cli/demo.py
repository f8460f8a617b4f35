"""``cert-mppi demo``: every node as its own process over DDS, the double lane change, a bag, a summary.

Starts recorder, certificate_monitor, estimator, controller and plant (``python -m
cert_mppi_ros.nodes.<node>``, the code of ``ros2 run cert_mppi_ros <node>``) on a private ROS domain with
the parameters of ``config/<node>.yaml`` (plus the command-line overrides), runs the episode in lockstep
(deterministic) or real time, records it to ``bags/<name>/``, stops every node with SIGINT, and prints the
tracking RMSE, the compute time per control step and the certificate monitor's final status, read back
from the bag. A summary JSON and a PNG are written next to the bag.
"""

from __future__ import annotations

import argparse

from ..plants.benchmark import BENCHMARKS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run all nodes as processes on the double lane change, record a bag, print the results",
        description="Bring up recorder, certificate_monitor, estimator, controller and plant as separate "
        "processes on a private ROS_DOMAIN_ID, run the double lane change (friction 0.9 -> 0.3 at t = 5 s, "
        "3 m/s wind), record to BAGS/NAME, shut down cleanly and print lateral RMSE, compute time per "
        "control step and the monitor's final status. Exit 0: the run was clean (or, with --fault, every "
        "fault reached its documented safe state in time); 3: it finished but degraded (stale inputs, skipped "
        "steps, safe/stop mode, deadline misses or late ticks in real time, a monitor not OK; listed in the "
        "printout); 1: the episode did not finish, a node died or a fault check failed; 2: bad input.",
    )
    parser.add_argument("--benchmark", choices=BENCHMARKS, default="bicycle")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--duration", type=float, default=12.0, help="episode length [s] (default 12)")
    parser.add_argument("--algorithm", choices=("mppi", "pure_pursuit"), default="mppi")
    parser.add_argument("--config", default="", help="directory of the node YAML files (default: ./config)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NODE.PARAM=VALUE",
        help="override a node parameter, e.g. --set controller.samples=500 (YAML value)",
    )
    parser.add_argument("--bags", default="bags", help="directory for the bag (default bags/)")
    parser.add_argument("--name", default="", help="bag name (default demo_<benchmark>_<UTC time>)")
    parser.add_argument("--timeout", type=float, default=170.0, help="give up after this many seconds")
    parser.add_argument(
        "--domain-id", type=int, default=0, help="ROS_DOMAIN_ID (default: one reserved by domain_coordinator)"
    )
    parser.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NODE:SIGNAL@T",
        help="inject a fault at simulated time T [s]: NODE:KILL|TERM|INT|STOP@T (STOP stalls the process) or "
        "mute:TOPIC@T (the plant stops publishing TOPIC); checked against its documented safe state "
        "(docs/ros.md, 'Faults and what each node does'). Repeatable.",
    )
    parser.add_argument(
        "--cpu-hog",
        action="store_true",
        help="real time under load: a busy loop pinned to the last CPU from the plant's start to the end "
        "of the episode (bounded by --timeout); its CPU time is in the printout",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        metavar="P",
        help="real-time scheduling of the loop (docs/ros.md, 'Real-time scheduling'): SCHED_FIFO priority "
        "P for the controller, P+1 for the estimator and P+2 for the plant (rate monotonic: the faster "
        "loop higher), from their activation; needs CAP_SYS_NICE or ulimit -r, else the run is degraded "
        "(default 0: the normal policy)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from cert_mppi_ros.rostools.episode import EXIT_CODES, DemoConfig, run_demo
    from cert_mppi_ros.rostools.faults import Fault

    from ..core.errors import ConfigError

    overrides: dict[str, dict[str, object]] = {}
    for item in args.set:
        import yaml

        key, sep, value = item.partition("=")
        node, dot, name = key.partition(".")
        if not sep or not dot or not node or not name:
            raise ConfigError(f"--set {item!r} must look like NODE.PARAM=VALUE")
        overrides.setdefault(node, {})[name] = yaml.safe_load(value)
    name = args.name or f"demo_{args.benchmark}_{time.strftime('%Y%m%d_%H%M%S', time.gmtime())}"
    config = DemoConfig(
        benchmark=args.benchmark,
        mode=args.mode,
        duration=args.duration,
        algorithm=args.algorithm,
        config_dir=Path(args.config) if args.config else None,
        overrides=overrides,
        bag=Path(args.bags) / name,
        timeout=args.timeout,
        domain_id=args.domain_id or None,
        plot=not args.no_plot,
        faults=tuple(Fault.parse(text) for text in args.fault),
        announce=True,
        cpu_hog=args.cpu_hog,
        realtime_priority=args.realtime_priority,
    )
    summary = run_demo(config)
    print(summary["text"])
    return EXIT_CODES[summary["verdict"]]
