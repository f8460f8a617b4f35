"""Start nodes as separate processes (ros2 launch is not available from wheels).

:class:`Launch` starts each node with ``python -m cert_mppi_ros.nodes.<node>`` (the same code as the
``ros2 run cert_mppi_ros <node>`` executable) on a given ``ROS_DOMAIN_ID``, with its parameters in a
generated ``--params-file``, stdout/stderr in a log file; leaving the ``with`` block stops every process
(SIGINT, then SIGTERM, then SIGKILL) in reverse start order. The demo, ``cert-mppi replay`` and the ROS
tests use it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

from cert_mppi_ros.core.errors import ConfigError

NODE_MODULES = {
    "plant": "cert_mppi_ros.nodes.plant",
    "estimator": "cert_mppi_ros.nodes.estimator",
    "controller": "cert_mppi_ros.nodes.controller",
    "certificate_monitor": "cert_mppi_ros.nodes.certificate_monitor",
    "recorder": "cert_mppi_ros.nodes.recorder",
    "exciter": "cert_mppi_ros.nodes.exciter",
}


def domain_id_for(pid: int | None = None, offset: int = 0) -> int:
    """A ROS_DOMAIN_ID in [1, 100] derived from a process id, so parallel runs do not cross-talk."""
    return 1 + ((os.getpid() if pid is None else pid) + offset) % 100


def load_params(files: Sequence[str | Path], node: str) -> dict[str, Any]:
    """Merge the ``ros__parameters`` of ``node`` (or ``/**``) from YAML params files, later files winning."""
    merged: dict[str, Any] = {}
    for file in files:
        file = Path(file)
        if not file.is_file():
            raise ConfigError(f"parameter file {str(file)!r} does not exist")
        try:
            data = yaml.safe_load(file.read_text("utf8")) or {}
        except UnicodeDecodeError as exc:
            raise ConfigError(f"parameter file {str(file)!r}: not UTF-8 text (offset {exc.start})") from None
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
            where = f", line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
            problem = getattr(exc, "problem", None) or type(exc).__name__
            raise ConfigError(f"parameter file {str(file)!r}{where}: not valid YAML ({problem})") from None
        except OSError as exc:
            raise ConfigError(f"parameter file {str(file)!r}: {exc.strerror or exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(
                f"parameter file {str(file)!r}: expected a mapping of node names, got {type(data).__name__}"
            )
        for key in ("/**", node, f"/{node}"):
            section = data.get(key) or {}
            params = section.get("ros__parameters") if isinstance(section, dict) else section
            if not isinstance(params or {}, dict):
                raise ConfigError(
                    f"parameter file {str(file)!r}: {key}.ros__parameters must be a mapping, "
                    f"got {type(params).__name__}"
                )
            merged.update(params or {})
    return merged


@dataclass
class NodeProcess:
    """A running node: its name, process and log file."""

    name: str
    process: subprocess.Popen
    log_path: Path
    _log: IO[bytes]

    def alive(self) -> bool:
        return self.process.poll() is None

    def signal(self, signum: int) -> None:
        if self.alive():
            self.process.send_signal(signum)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code."""
        for signum, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            if not self.alive():
                break
            self.process.send_signal(signum)
            try:
                self.process.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        code = self.process.wait()
        self._log.close()
        return code

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text("utf8", errors="replace")


class Launch:
    """Start and stop a group of node processes on one ROS domain."""

    def __init__(self, domain_id: int, log_dir: str | Path, env: dict[str, str] | None = None) -> None:
        self.domain_id = int(domain_id)
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ)
        self.env.update(env or {})
        self.env["ROS_DOMAIN_ID"] = str(self.domain_id)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.env.setdefault("OMP_NUM_THREADS", "1")
        self.env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
        self.nodes: dict[str, NodeProcess] = {}

    def start(
        self,
        node: str,
        params: dict[str, Any] | None = None,
        params_files: list[str | Path] | None = None,
        name: str | None = None,
        args: list[str] | None = None,
        wiring: bool = True,
        remaps: dict[str, str] | None = None,
    ) -> NodeProcess:
        """Start ``node`` (a key of :data:`NODE_MODULES`) with ``params`` overriding ``params_files``;
        ``wiring`` remaps its relative topic names to this project's system (:data:`topics.WIRING`);
        ``remaps`` ({name: topic}) take precedence over it (``-r name:=topic``)."""
        if node not in NODE_MODULES:
            raise ConfigError(f"node {node!r} is unknown; expected one of {tuple(NODE_MODULES)}")
        name = name or node
        if name in self.nodes and self.nodes[name].alive():
            raise ConfigError(f"a node named {name!r} is already running in this launch")
        command = [sys.executable, "-m", NODE_MODULES[node], *(args or []), "--ros-args"]
        for file in params_files or []:
            command += ["--params-file", str(file)]
        if params:
            file = self.log_dir / f"{name}.params.yaml"
            file.write_text(yaml.safe_dump({name: {"ros__parameters": params}}), "utf8")
            command += ["--params-file", str(file)]
        if name != node:
            command += ["-r", f"__node:={name}"]
        for source, target in (remaps or {}).items():  # first: rcl applies the first matching rule
            command += ["-r", f"{source}:={target}"]
        if wiring:
            from cert_mppi_ros.ros.topics import remap_args

            command += remap_args(node)
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "wb")  # closed by NodeProcess.stop
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=self.env)
        self.nodes[name] = NodeProcess(name, process, log_path, log)
        return self.nodes[name]

    def stop(self, name: str, timeout: float = 10.0) -> int:
        return self.nodes[name].stop(timeout)

    def stop_all(self, timeout: float = 10.0) -> dict[str, int]:
        codes = {}
        for name in reversed(list(self.nodes)):
            codes[name] = self.nodes[name].stop(timeout)
        return codes

    def check_alive(self) -> None:
        """Raise :class:`ConfigError` with the tail of its log if a started node has exited."""
        for proc in self.nodes.values():
            if not proc.alive():
                tail = "\n".join(proc.log().splitlines()[-15:])
                raise ConfigError(f"node {proc.name} exited with code {proc.process.returncode}:\n{tail}")

    def __enter__(self) -> Launch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
