"""Run a whole closed-loop episode as separate node processes, and summarize a bag of one.

:func:`run_demo` is ``cert-mppi demo``; :func:`summarize_bag` reads a recorded episode back (tracking
RMSE, estimator error, compute time per control step, the monitor's final status) and is what the demo
prints. The node parameters of the run are stored in the bag (``custom_data``), so a bag is
self-describing and ``cert-mppi replay`` can restart the estimator and controller exactly as they ran.

Faults (``DemoConfig.faults``, ``cert-mppi demo --fault``, see :mod:`cert_mppi_ros.rostools.faults`) are
injected at a simulated time: a signal to a node process (KILL, TERM, STOP = stall) or a plant output
muted; after the run each fault is checked against its documented safe state and reaction time, from
the bag. The verdict (:func:`verdict`): ``ok`` (exit 0), ``degraded`` (exit 3: the run finished but
something degraded the control: stale inputs, skipped steps, safe/stop mode, deadline misses or late
plant ticks in real time, the plant braking on its own, callback errors, a monitor not OK, an
incomplete bag), ``failed`` (exit 1: the episode did not finish, a node died, or a fault check failed).
"""

from __future__ import annotations

import contextlib
import json
import time as wallclock
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cert_mppi_ros.core.errors import ConfigError
from cert_mppi_ros.core.files import config_dirs
from cert_mppi_ros.data.bag import PARAMS_KEY, bag_info, deserialize, read_bag
from cert_mppi_ros.plants.benchmark import BENCHMARKS, get_benchmark
from cert_mppi_ros.ros import topics
from cert_mppi_ros.ros.diagnostics import is_node_status
from cert_mppi_ros.ros.lifecycle import LifecycleError, bring_up
from cert_mppi_ros.rostools.faults import Fault, check_faults, plant_mutes
from cert_mppi_ros.rostools.launch import NODE_MODULES, Launch, domain_id_for, load_params

START_ORDER = ("recorder", "certificate_monitor", "estimator", "controller", "plant")
# managed nodes: started with autostart false and brought up (configure all, then activate all) by the
# demo through their lifecycle services, as Nav2's lifecycle_manager does; the plant starts after
MANAGED = ("certificate_monitor", "estimator", "controller")
# the real-time priorities of the loop, rate monotonic (the 50 Hz plant and estimator above the 20 Hz
# controller): offsets from DemoConfig.realtime_priority, whose highest value keeps the plant <= 99
LOOP_PRIORITY_OFFSETS = {"controller": 0, "estimator": 1, "plant": 2}
LOOP_PRIORITY_MAX = 99 - max(LOOP_PRIORITY_OFFSETS.values())
BRING_UP_TIMEOUT = 300.0  # [s] per transition: a configure that compiles the rollouts takes seconds
# what the other nodes publish from start-up on, matched by the recorder before the plant starts
NODE_OUTPUTS = (
    topics.ESTIMATE,
    topics.RESIDUAL,
    topics.INNOVATION,
    topics.COMMAND,
    topics.CMD_VEL,
    topics.OPTIMAL_PATH,
    topics.CERTIFICATE_STATUS,
)


@dataclass(frozen=True)
class DemoConfig:
    """What :func:`run_demo` runs; ``overrides`` maps node -> {param: value} (applied last)."""

    benchmark: str = "bicycle"
    mode: str = "lockstep"
    duration: float = 12.0
    algorithm: str = "mppi"
    config_dir: Path | None = None
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    bag: Path = Path("bags/demo")
    timeout: float = 170.0
    domain_id: int | None = None
    plot: bool = True
    faults: tuple[Fault, ...] = ()
    announce: bool = False  # print the ROS_DOMAIN_ID at the start (the CLI does)
    cpu_hog: bool = False  # a busy loop on the last CPU from the plant's start to the end (rostools.load)
    # SCHED_FIFO priority of the loop (controller P, estimator P + 1, plant P + 2); 0: the normal policy
    realtime_priority: int = 0

    def __post_init__(self) -> None:
        if self.benchmark not in BENCHMARKS:
            raise ConfigError(f"benchmark={self.benchmark!r}: expected one of {BENCHMARKS}")
        if self.mode not in ("lockstep", "realtime"):
            raise ConfigError(f"mode={self.mode!r}: expected lockstep or realtime")
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"duration={self.duration!r} must be > 0 seconds")
        unknown = set(self.overrides) - set(NODE_MODULES)
        if unknown:
            raise ConfigError(
                f"overrides for unknown nodes {sorted(unknown)}; nodes are {sorted(NODE_MODULES)}"
            )
        for node, values in self.overrides.items():
            check_parameter_names(node, values, "--set")
        if isinstance(self.realtime_priority, bool) or not (
            isinstance(self.realtime_priority, int) and 0 <= self.realtime_priority <= LOOP_PRIORITY_MAX
        ):
            raise ConfigError(
                f"realtime_priority={self.realtime_priority!r} must be an integer in [0, {LOOP_PRIORITY_MAX}]"
            )


def node_specs(node: str) -> tuple:
    """The declared parameters (ParamSpec) of ``node`` (imports its module)."""
    import importlib

    return tuple(importlib.import_module(NODE_MODULES[node]).SPECS)


def check_parameter_names(node: str, values: dict[str, Any], where: str) -> None:
    """Refuse parameter names ``node`` does not declare (ROS would ignore them silently)."""
    import difflib

    declared = [spec.name for spec in node_specs(node)] + ["use_sim_time", "params_file"]
    for name in values:
        if name not in declared:
            close = difflib.get_close_matches(name, declared, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{where}: {node} has no parameter {name!r}{hint}")


def find_config_dir(given: Path | None = None) -> Path | None:
    """``given``, else ./config, else the source tree's config/, else the installed share/cert_mppi_ros/config
    (None if none has the node files: the nodes then run on their parameter defaults)."""
    if given is not None:
        if not (given / "plant.yaml").is_file():
            raise ConfigError(f"config directory {str(given)!r} has no plant.yaml")
        return given
    return next((c for c in config_dirs() if (c / "plant.yaml").is_file()), None)


def node_parameters(config: DemoConfig) -> dict[str, dict[str, Any]]:
    """The parameters of every node for ``config``: YAML files, then the demo's settings, then overrides."""
    directory = find_config_dir(config.config_dir)
    params: dict[str, dict[str, Any]] = {}
    for node in START_ORDER:
        files = (
            [directory / f"{node}.yaml"]
            if directory is not None and (directory / f"{node}.yaml").is_file()
            else []
        )
        params[node] = load_params(files, node)
        for file in files:
            check_parameter_names(node, params[node], str(file))
    for node in ("plant", "estimator", "controller", "certificate_monitor"):
        params[node]["benchmark"] = config.benchmark
    for node in MANAGED:
        params[node]["use_sim_time"] = True
        params[node]["autostart"] = False
    params["plant"].update(mode=config.mode, duration=float(config.duration))
    if config.mode == "realtime":
        # real time: an estimate older than two control periods is stale (dropped and reported) rather
        # than answered late; otherwise a slow controller works through a growing backlog
        period = 1.0 / float(params["controller"].get("control_rate", 20.0))
        params["controller"].setdefault("max_age", 2.0 * period)
        params["controller"]["max_age"] = min(float(params["controller"]["max_age"]), 2.0 * period)
    # fuse the rollouts (in the controller's configure, before the plant starts), so that the compute
    # figure the demo prints is the one a deployment sees (3 s lockstep demo, this VM: eager 106 ms median
    # per step, compiled 19 ms) and a real-time step fits in its period; ~20 s of compilation at start-up
    params["controller"].setdefault("compile", True)
    params["controller"]["algorithm"] = config.algorithm
    # lockstep: the controller answers the plant's call steps (deterministic, bags replay bit-exact); real
    # time: its own timer, as on a vehicle (12 s real-time demo, this VM, quiet: timer 0.122-0.125 m
    # lateral RMSE, 2-3 stale estimates; call-grid answering 0.34-0.51 m, 61-67 stale; docs/ros.md)
    params["controller"].setdefault("mode", "lockstep" if config.mode == "lockstep" else "timer")
    if config.realtime_priority:
        for node, offset in LOOP_PRIORITY_OFFSETS.items():
            params[node]["thread_priority"] = config.realtime_priority + offset  # --set still wins
    for node, values in config.overrides.items():
        params[node].update(values)
    # the monitor's prediction test checks the model the controller rolls out: the residual (calibrated
    # beside it); for another model there is no calibration and the test is off (said on /diagnostics).
    # Its calibration is of the call-grid loop (commands in force from their stamps) over 12 s episodes: in
    # real time (a command acts from the plant tick after it arrives; runs of minutes) it is off unless
    # set, because its false-alarm rate there is not the calibrated one (a 5-minute real-time run under
    # load alarmed at t = 15.6 s, S = 26.1 > h = 25.9; docs/monitor.md)
    monitor, controller = params["certificate_monitor"], params["controller"]
    if (
        controller.get("model", "residual") == "residual"
        and controller.get("algorithm", "mppi") == "mppi"
        and config.mode == "lockstep"
    ):
        monitor.setdefault("rollout_model", controller.get("model_path", ""))
    else:
        monitor.setdefault("watch_prediction", False)
        if monitor["watch_prediction"]:
            monitor.setdefault("rollout_model", controller.get("model_path", ""))
    # lockstep start: every edge from the plant is matched before step 0 (recorder, estimator, controller;
    # /clock: the three use_sim_time nodes and the recorder), plus start_delay for the remaining edges to be discovered
    params["plant"]["wait_for"] = [
        f"{topics.ODOM_MEASURED}:2",
        f"{topics.EXTRINSIC}:3",
        f"{topics.CONTROL_APPLIED}:2",
        f"{topics.ODOM_TRUE}:1",
        f"{topics.CLOCK}:4",
        f"{topics.REFERENCE_PATH}:2",  # controller and recorder: the path before the first estimate
    ]
    params["plant"].setdefault("start_delay", 1.5)
    params["recorder"]["output"] = str(config.bag)
    mutes = plant_mutes(config.faults)
    if mutes:
        params["plant"]["mute"] = list(params["plant"].get("mute") or []) + mutes
    return params


def run_demo(config: DemoConfig) -> dict[str, Any]:
    """Run the episode; return the summary (``text`` is what the demo prints, ``ok`` its verdict)."""
    start = wallclock.monotonic()
    bag = Path(config.bag)
    if bag.exists():
        raise ConfigError(f"bag {str(bag)!r} exists already; choose another --name")
    bag.parent.mkdir(parents=True, exist_ok=True)
    params = node_parameters(config)
    params_file = bag.parent / f"{bag.name}.params.yaml"
    params_file.write_text(yaml.safe_dump({n: {"ros__parameters": p} for n, p in params.items()}), "utf8")
    params["recorder"]["params_file"] = str(params_file)
    with reserved_domain(config.domain_id) as domain:
        if config.announce:
            print(
                f"demo: ROS_DOMAIN_ID={domain} (attach with: ROS_DOMAIN_ID={domain} cert-mppi echo "
                f"{topics.CERTIFICATE_STATUS}, or Foxglove / ros2 topic echo on that domain)",
                flush=True,
            )
        return _run(config, start, bag, params, domain)


@contextlib.contextmanager
def reserved_domain(given: int | None) -> Iterator[int]:
    """``given``, else a ROS_DOMAIN_ID reserved for the run by domain_coordinator (ros-jazzy-domain-
    coordinator: a port per domain, so parallel runs and test processes never share one)."""
    if given:
        yield int(given)
        return
    try:
        import domain_coordinator
    except ImportError:  # a full ROS install without the package: the pid-derived domain
        yield domain_id_for()
        return
    with domain_coordinator.domain_id() as domain:
        yield int(domain)


def _run(config: DemoConfig, start: float, bag: Path, params: dict, domain: int) -> dict[str, Any]:
    from cert_mppi_ros.rostools.probe import Probe

    logs = bag.parent / f"{bag.name}.logs"
    finished = False
    failure = ""
    codes: dict[str, int] = {}
    injected: list[dict[str, Any]] = []
    hog: dict[str, Any] = {}
    with (
        contextlib.ExitStack() as load,
        Launch(domain, logs) as launch,
        Probe(domain, name="demo_driver") as probe,
    ):
        diags = probe.subscribe(topics.DIAGNOSTICS)
        clock = probe.subscribe(topics.CLOCK) if config.faults else []
        for node in START_ORDER:
            if node == "plant":
                managed = [n for n in MANAGED if not params[n].get("autostart", False)]
                try:  # configure (load, build, compile) every managed node, then activate them
                    bring_up(probe, managed, BRING_UP_TIMEOUT)
                except LifecycleError as exc:
                    failure = f"lifecycle bring-up: {exc}"
                    break
                # nothing may be published before the recorder has matched the other nodes' publishers
                # (the plant's own edges are in its wait_for): an unmatched edge would lose messages
                if not probe.spin_until(lambda: _recorder_matched(diags), 60, launch.check_alive):
                    failure = f"the recorder did not match {', '.join(NODE_OUTPUTS)} within 60 s"
                if config.cpu_hog:  # the load starts with the episode; it ends with it or at the timeout
                    from cert_mppi_ros.rostools.load import cpu_hog

                    hog = load.enter_context(
                        cpu_hog(max(1.0, start + config.timeout - wallclock.monotonic()))
                    )
            launch.start(node, params[node])
            if node == "recorder":  # the recorder must be up before anything it records is published
                probe.spin_until(lambda: _recording(diags), 30, launch.check_alive)
        deadline = start + config.timeout
        signals = [f for f in config.faults if f.signal]
        faulted: set[str] = set()

        def check() -> None:
            # inject the faults that are due (simulated time from /clock); a faulted node may exit
            now = _clock_seconds(clock)
            for fault in signals:
                if (
                    fault.label not in {i["fault"] for i in injected}
                    and now is not None
                    and now >= fault.time
                ):
                    injected.append(fault.inject(launch, probe, now))
                    faulted.add(fault.node)
            for name, proc in launch.nodes.items():
                if name not in faulted and not proc.alive():
                    launch.check_alive()

        seen = {"diags": 0, "finished": False}

        def episode_over() -> bool:
            # scan only the diagnostics that arrived since the last call: the list grows all episode
            if not seen["finished"]:
                seen["finished"] = _plant_finished(diags[seen["diags"] :])
                seen["diags"] = len(diags)
            if seen["finished"]:
                return True
            # the plant itself was faulted: nothing finishes the episode, settle 5 s after the fault
            return any(i["node"] == "plant" and wallclock.monotonic() > i["wall"] + 5.0 for i in injected)

        try:
            if not failure:
                finished = probe.spin_until(episode_over, max(1.0, deadline - wallclock.monotonic()), check)
                if not finished:
                    failure = f"the episode did not finish within {config.timeout:.0f} s"
            probe.spin(1.0)  # the last command and diagnostics reach the recorder
        except ConfigError as exc:
            failure = str(exc)
        for fault in signals:  # a stalled node must run again to shut down cleanly
            if fault.node in launch.nodes:
                launch.nodes[fault.node].signal(__import__("signal").SIGCONT)
        load.close()  # the hog stops before the nodes are shut down
        codes = launch.stop_all()
    faulted_nodes = {i["node"] for i in injected}
    bad = {name: code for name, code in codes.items() if code != 0 and name not in faulted_nodes}
    if bad and not failure:
        failure = f"nodes exited with non-zero codes: {bad} (logs in {logs})"
    summary = summarize_bag(bag)
    summary["wall_s"] = wallclock.monotonic() - start
    summary["failure"] = failure
    if hog:
        summary["cpu_hog"] = hog
    if config.faults:
        summary["faults"] = check_faults(bag, config.faults, injected, params)
        summary["injected"] = injected
    summary["degraded"] = degradation(summary)
    summary["verdict"] = verdict(summary)
    summary["ok"] = summary["verdict"] != "failed"
    summary["logs"] = str(logs)
    if config.plot and summary.get("arrays"):
        from cert_mppi_ros.viz.episode import plot_episode

        summary["plot"] = str(plot_episode(summary["arrays"], bag.parent / f"{bag.name}.png"))
    summary["text"] = format_summary(summary)
    arrays = summary.pop("arrays", None)
    (bag.parent / f"{bag.name}.summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    summary["arrays"] = arrays
    return summary


def _clock_seconds(clock: list) -> float | None:
    if not clock:
        return None
    stamp = clock[-1][1].clock
    return int(stamp.sec) + int(stamp.nanosec) * 1e-9


EXIT_CODES = {"ok": 0, "failed": 1, "degraded": 3}


def degradation(summary: dict[str, Any]) -> list[str]:
    """What degraded a finished run (empty: clean), from the summary of its bag."""
    out = []
    if summary.get("complete") is False:
        out.append("the bag is incomplete")
    c = summary.get("controller", {})
    realtime = summary.get("mode") == "realtime" or "plant" in summary
    c = dict(c)
    c["steps_stop"] = int(float(c.get("steps_stop", 0) or 0)) - int(c.get("stops_after_finish", 0) or 0)
    for key, what in (
        ("steps_safe", "control steps in safe mode"),
        ("steps_stop", "stop commands"),
        ("stale_drops", "estimates dropped as stale"),
        ("skipped_steps", "control steps skipped"),
        ("incomplete_steps", "incomplete input sets"),
    ):
        if int(float(c.get(key, 0) or 0)) > 0:
            out.append(f"{int(float(c[key]))} {what}")
    if realtime and int(float(c.get("deadline_misses", 0) or 0)) > 0:
        out.append(f"{int(float(c['deadline_misses']))} controller deadline misses")
    p = summary.get("plant", {})
    if int(float(p.get("deadline_misses", 0) or 0)) > 0:
        out.append(f"{int(float(p['deadline_misses']))} late plant ticks")
    if int(float(summary.get("plant_own_stop_steps", 0) or 0)) > 0:
        out.append(f"the plant braked on its own for {summary['plant_own_stop_steps']} steps")
    for node, why in summary.get("scheduling_refused", {}).items():
        out.append(f"{node}: {why}")
    for node, errors in summary.get("callback_errors", {}).items():
        if errors:
            out.append(f"{node}: {errors} callback errors")
    m = summary.get("monitor")
    if m and m["level"] != "OK":
        out.append(f"certificate monitor ended {m['level']}: {m['message']}")
    return out


def verdict(summary: dict[str, Any]) -> str:
    """``failed`` (a failure, or a fault not handled as documented), ``degraded`` or ``ok``."""
    if summary.get("failure") or any(not f["ok"] for f in summary.get("faults", [])):
        return "failed"
    if summary.get("faults"):
        return "ok"  # a fault run is degraded by design; its verdict is the fault checks
    degraded = summary["degraded"] if "degraded" in summary else degradation(summary)
    return "degraded" if degraded else "ok"


def _statuses(diags: list, name: str) -> list:
    return [s for _, a in diags for s in a.status if is_node_status(s.name, name)]


def _recording(diags: list) -> bool:
    return any(s.message.startswith("recording") for s in _statuses(diags, "recorder"))


def _recorder_matched(diags: list) -> bool:
    found = _statuses(diags, "recorder")
    matched = {kv.value for kv in found[-1].values if kv.key == "matched"} if found else set()
    names = set(next(iter(matched)).split(",")) if matched else set()
    return all(topic in names for topic in NODE_OUTPUTS)


def _plant_finished(diags: list) -> bool:
    return any(s.message == "finished" for s in _statuses(diags, "plant"))


# -- reading a recorded episode -----------------------------------------------------------------------
def _messages(bag: Path, topic: str) -> list:
    return [deserialize(m.data, m.msgtype) for m in read_bag(bag, [topic])]


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _state(msg: Any, benchmark: str) -> np.ndarray:
    from cert_mppi_ros.core.messages import state_from_odometry

    return state_from_odometry(msg, get_benchmark(benchmark).odometry)


def recorded_parameters(bag: Path) -> dict[str, dict[str, Any]]:
    """The node parameters a bag's run used (from ``custom_data``), ``{}`` if it holds none."""
    text = bag_info(bag).custom_data.get(PARAMS_KEY)
    if not text:
        return {}
    from cert_mppi_ros.ros.params import upgrade_recorded

    data = yaml.safe_load(text) or {}
    return {
        node: upgrade_recorded(node, (section or {}).get("ros__parameters", {}))
        for node, section in data.items()
    }


def _last_values(statuses: list) -> dict[str, str]:
    return {kv.key: kv.value for kv in statuses[-1].values} if statuses else {}


def summarize_bag(bag: str | Path) -> dict[str, Any]:
    """Tracking, estimation and timing figures of a recorded episode (the demo's printout)."""
    bag = Path(bag)
    info = bag_info(bag)
    params = recorded_parameters(bag)
    benchmark = params.get("plant", {}).get("benchmark", "bicycle")
    true_msgs = _messages(bag, topics.ODOM_TRUE)
    out: dict[str, Any] = {
        "bag": str(bag),
        "benchmark": benchmark,
        "complete": info.complete,
        "messages": info.message_count,
        "steps": len(true_msgs),
    }
    if not true_msgs:
        return out
    times = np.array([_stamp(m) for m in true_msgs]) * 1e-9
    states = np.array([_state(m, benchmark) for m in true_msgs])
    arrays: dict[str, Any] = {"benchmark": benchmark, "times": times, "states": states}
    record = get_benchmark(benchmark)
    for index in record.angle_states:
        states[:, index] = np.unwrap(states[:, index])
    if record.tracks_path:
        from cert_mppi_ros.core.paths import ReferencePath

        paths = _messages(bag, topics.REFERENCE_PATH)
        if paths:
            points = np.array([[p.pose.position.x, p.pose.position.y] for p in paths[-1].poses])
            path = ReferencePath.from_waypoints(points)
            _, lateral = path.project(states[:, :2])
            out["lateral_rmse_m"] = float(np.sqrt(np.mean(lateral**2)))
            out["lateral_max_m"] = float(np.abs(lateral).max())
            arrays.update(path=np.stack([path.x, path.y], -1), lateral=lateral)
    else:
        plant = params.get("controller", {})
        amplitude, omega = float(plant.get("ref_amplitude", 1.0)), float(plant.get("ref_omega", 0.5))
        error = states[:, 0] - amplitude * np.sin(omega * times)
        out["q_rmse"] = float(np.sqrt(np.mean(error**2)))
        arrays.update(q_error=error)
    estimates = {_stamp(m): _state(m, benchmark) for m in _messages(bag, topics.ESTIMATE)}
    if estimates:
        common = [i for i, m in enumerate(true_msgs) if _stamp(m) in estimates]
        est = np.array([estimates[_stamp(true_msgs[i])] for i in common])
        err = est - states[common]
        for index in record.angle_states:
            err[:, index] = (err[:, index] + np.pi) % (2 * np.pi) - np.pi
        out["estimate_rmse"] = np.sqrt(np.mean(err**2, axis=0)).tolist()
        arrays.update(estimate_times=times[common], estimate_error=err)
    timed = [(m.log_time, deserialize(m.data, m.msgtype)) for m in read_bag(bag, [topics.DIAGNOSTICS])]
    diags = [a for _, a in timed]
    # the controller as the episode ended: its inputs go stale once the plant has finished, and the
    # stop that follows (stale_timeout later) is the end of the run, not a fault in it
    finish = next(
        (
            t
            for t, a in timed
            for s in a.status
            if is_node_status(s.name, "plant") and s.message == "finished"
        ),
        None,
    )
    during = [(t, a) for t, a in timed if finish is None or t <= finish + 200_000_000]
    controller = _last_values(_statuses([(0, a) for a in diags], "controller"))
    at_finish = _last_values(_statuses(during, "controller"))
    # stop commands after the plant finished (its inputs went stale) belong to no step of the episode
    after = int(controller.get("steps_stop", 0)) - int(at_finish.get("steps_stop", 0))
    plant_diag = _last_values(_statuses([(0, a) for a in diags], "plant"))
    out["controller"] = {
        k: controller[k]
        for k in (
            "mode",
            "algorithm",
            "calls",
            "compute_ms_median",
            "compute_ms_p95",
            "compute_ms_p99",
            "compute_ms_max",
            "deadline_misses",
            "steps_nominal",
            "steps_safe",
            "steps_stop",
            "stale_drops",
            "skipped_steps",
            "incomplete_steps",
        )
        if k in controller
    }
    out["controller"]["stops_after_finish"] = after
    out["mode"] = params.get("plant", {}).get("mode", "lockstep")
    if "deadline_misses" in plant_diag:
        keys = ("deadline_misses", "ticks", "max_interval_ms", "realtime_factor")
        out["plant"] = {k: plant_diag[k] for k in keys if k in plant_diag}
    if "own_stop_steps" in plant_diag:
        out["plant_own_stop_steps"] = int(plant_diag["own_stop_steps"])
    runtime = {}
    scheduling: dict[str, str] = {}
    refused: dict[str, str] = {}
    for array in diags:
        for status in array.status:
            if status.name.endswith(": runtime"):
                values = {kv.key: kv.value for kv in status.values}
                node = status.name.split(":")[0]
                runtime[node] = int(values.get("callback_errors", 0))
                if "scheduling" in values:
                    scheduling[node] = values["scheduling"]
                if values.get("scheduling_error"):
                    refused[node] = values["scheduling_error"]
    out["callback_errors"] = runtime
    if refused or any(value != "normal" for value in scheduling.values()):
        out["scheduling"] = scheduling
    if refused:
        out["scheduling_refused"] = refused
    statuses = _messages(bag, topics.CERTIFICATE_STATUS)
    if statuses:
        last = statuses[-1]
        level = last.level[0] if isinstance(last.level, bytes | bytearray) else int(last.level)
        out["monitor"] = {
            "level": {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}.get(level, str(level)),
            "message": last.message,
            "values": {kv.key: kv.value for kv in last.values},
        }
    out["arrays"] = arrays
    return out


def format_summary(summary: dict[str, Any]) -> str:
    """The demo's printout."""
    lines = [
        f"bag: {summary['bag']} ({summary.get('messages', 0)} messages, complete={summary.get('complete')})"
    ]
    if summary.get("failure"):
        lines.append(f"FAILED: {summary['failure']}")
    if "lateral_rmse_m" in summary:
        lines.append(
            f"tracking: lateral RMSE {summary['lateral_rmse_m']:.3f} m, max {summary['lateral_max_m']:.3f} m "
            f"over {summary['steps']} plant steps"
        )
    if "q_rmse" in summary:
        lines.append(f"tracking: q RMSE {summary['q_rmse']:.4f} m over {summary['steps']} plant steps")
    if "estimate_rmse" in summary:
        lines.append("estimator: RMSE per state " + ", ".join(f"{v:.4f}" for v in summary["estimate_rmse"]))
    c = summary.get("controller", {})
    if "compute_ms_median" in c:
        lines.append(
            f"controller ({c.get('algorithm')}): compute per control step median {float(c['compute_ms_median']):.2f} ms, "
            f"p95 {float(c['compute_ms_p95']):.2f} ms, p99 {float(c.get('compute_ms_p99', 'nan')):.2f} ms, max {float(c['compute_ms_max']):.2f} ms over {c.get('calls')} "
            f"steps; modes nominal/safe/stop {c.get('steps_nominal')}/{c.get('steps_safe')}/{c.get('steps_stop')}; "
            f"stale estimates dropped {c.get('stale_drops', 0)}, control steps skipped {c.get('skipped_steps', 0)}"
            + (f"; deadline misses {c.get('deadline_misses')}" if summary.get("mode") == "realtime" else "")
        )
    if "plant" in summary:
        p = summary["plant"]
        lines.append(
            f"plant (real time): deadline misses {p.get('deadline_misses')} of {p.get('ticks')} ticks "
            f"(> 1.5 periods apart), longest tick interval {float(p.get('max_interval_ms', 0)):.1f} ms, "
            f"real-time factor {float(p.get('realtime_factor', 'nan')):.3f}"
        )
    if "cpu_hog" in summary:
        h = summary["cpu_hog"]
        lines.append(
            f"load: a busy loop on CPU {h['cpu']} burned {float(h.get('busy_s', 0)):.1f} s of CPU over "
            f"{float(h.get('wall_s', 0)):.1f} s"
        )
    if "scheduling" in summary:
        lines.append(
            "scheduling: "
            + ", ".join(f"{node} {what}" for node, what in sorted(summary["scheduling"].items()))
        )
    m = summary.get("monitor")
    if m:
        gamma = m["values"].get("gamma")
        lines.append(
            f"certificate monitor: {m['level']}: {m['message']}" + (f" (gamma {gamma})" if gamma else "")
        )
    for f in summary.get("faults", []):
        lines.append(f"fault {f['fault']}: {'OK' if f['ok'] else 'FAILED'}: {f['message']}")
    if "verdict" in summary:
        bad = summary.get("degraded") or []
        lines.append(
            f"verdict: {summary['verdict']} (exit {EXIT_CODES[summary['verdict']]})"
            + (": degraded by " + "; ".join(bad) if bad else "")
        )
    if "wall_s" in summary:
        lines.append(f"wall time {summary['wall_s']:.1f} s")
    if summary.get("plot"):
        lines.append(f"plot: {summary['plot']}")
    return "\n".join(lines)
