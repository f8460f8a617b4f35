"""``cert-mppi``: the umbrella command. ``cert-mppi <command> --help`` documents each command.

Exit status: 0 success; 1 a negative answer the command documents (e.g. an infeasible certificate);
2 bad input or another error (the message names the field and the value; a file that cannot be read or
written and a YAML value that does not parse are reported the same way, in one line).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

import yaml

from ..core.errors import CertMppiError

# name -> module with register(subparsers). Add a line here to add a command.
COMMANDS: dict[str, str] = {
    "simulate": "cert_mppi_ros.cli.simulate",
    "dataset": "cert_mppi_ros.cli.dataset",
    "train": "cert_mppi_ros.cli.train",
    "evaluate": "cert_mppi_ros.cli.evaluate",
    "bench": "cert_mppi_ros.cli.bench",
    "track": "cert_mppi_ros.cli.track",
    "echo": "cert_mppi_ros.cli.echo",
    "replay": "cert_mppi_ros.cli.replay",
    "demo": "cert_mppi_ros.cli.demo",
    "certify": "cert_mppi_ros.cli.certify",
    "calibrate": "cert_mppi_ros.cli.calibrate",
    "dictionary-sweep": "cert_mppi_ros.cli.dictionary_sweep",
    "experiment": "cert_mppi_ros.cli.experiment",
    "paper": "cert_mppi_ros.cli.paper",
}


def build_parser(commands: dict[str, str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cert-mppi",
        description="Certified data-driven models and ICODE-MPPI path tracking (cert_mppi_ros).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in (commands or COMMANDS).values():
        importlib.import_module(module).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv  # the command line as given, for reports that quote it
    try:
        status = args.func(args)
    except CertMppiError as exc:
        print(f"cert-mppi {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except yaml.YAMLError as exc:  # a YAML value that does not parse (e.g. a --set value)
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        print(f"cert-mppi {args.command}: error: not valid YAML{where} ({problem})", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be opened, read or written: one line naming it
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"cert-mppi {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cert-mppi {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
