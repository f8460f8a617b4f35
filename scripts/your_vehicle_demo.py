#!/usr/bin/env python3
"""Bring your own vehicle, measured: excite, record, convert, train, certify, deploy on a foreign vehicle.

The vehicle is ``test/foreign_vehicle.py`` (a dynamic bicycle with tyre slip, a steering servo and an
acceleration lag, stepped on the wall clock, best-effort odometry): dynamics this project did not build.
Its road friction changes every 15-30 s (seeded, uniform in [0.3, 0.9]) and it publishes it as xi on
``/vehicle/extrinsic`` (a road-condition estimate; it has no wind). The stages, each a plain command of
this package:

1. **record**: the ``exciter`` and ``recorder`` executables drive and record it for ``--record-seconds``
   (default 330 s of excitation);
2. **convert**: ``cert-mppi dataset --from-bag BAG --odom /vehicle/odom --cmd /vehicle/cmd --extrinsic
   /vehicle/extrinsic --vehicle ...``;
3. **train**: ``cert-mppi train residual --config config/train_quick.yaml`` and ``cert-mppi train koopman``
   (with its certificates), then ``cert-mppi certify --check``;
4. **evaluate**: the double lane change at 10 m/s with the friction dropping from 0.9 to 0.3 at t = 5 s on
   the same vehicle, ICODE-MPPI with (a) the nominal model, (b) the residual learned from its bags, (c)
   the residual shipped for the project's own bicycle, and pure pursuit for reference; offline (the
   controller node's own MPPI object, ``NodeMppi``, at its timer-mode settings: 20 Hz commands held by
   the vehicle, rollouts at the command period, ``actuation_delay`` 0.08 s, the vehicle's noisy
   odometry), ``--seeds`` seeds each (MPPI noise and odometry noise);
5. **deploy**: one live run per model through the ``controller`` executable (``-p model_path:=...``) on
   the vehicle node, the same manoeuvre.

Writes ``OUT/results.json``, ``OUT/results.md`` (the tables) and ``OUT/your_vehicle.png``. Real time:
about 6 min of recording plus 5-10 min (2 cores). ``--from-stage convert`` (or later) reuses OUT's files.

    .venv/bin/python scripts/your_vehicle_demo.py --out runs/your_vehicle
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))  # the foreign vehicle is a test fixture: the plant we did not build

STAGES = ("record", "convert", "train", "evaluate", "deploy")
CONDITIONS = ("filtered", "odometry", "supervised")  # what MPPI plans from (closed_loop)
# the vehicle's spec sheet (test/foreign_vehicle.py): l_f + l_r, steering and acceleration limits
VEHICLE = {"wheelbase": 2.5, "steer_limit": 0.5, "accel_min": -4.0, "accel_max": 3.0}
SERVO_LAG = 0.08  # [s] its steering servo's time constant: the controller's actuation_delay (issue 13)
# the exciter's limits for this vehicle: the double lane change at mu 0.3 asks for more lateral
# acceleration than the grip gives, so the data must reach the friction limit (the default 4 m/s^2 and
# 0.03 rad of steering dither stay below it at the low-friction levels' speeds: docs/your_vehicle.md)
EXCITATION = {"max_lateral_accel": 6.0, "steer_dither": 0.08, "resume_after_stale": True}
SPEED = 10.0
DROP_TIME, MU_BEFORE, MU_AFTER = 5.0, 0.9, 0.3
CLI = [sys.executable, "-m", "cert_mppi_ros.cli.main"]
# the filter MPPI plans from offline (condition 'filtered'): the world-frame lifted filter the measured tables
# of docs/your_vehicle.md used; CERT_MPPI_ESTIMATOR_MODEL=cert_mppi_ros/models/koopman_bicycle_pose.npz runs
# the estimator node's default since issue 15, the pose-frame model's state EKF (Q x 3, its NIS choice on
# this vehicle). Measured, 10 seeds (0-9), filtered: nominal 0.245 m (median 0.162), learned 0.382 m (0.431),
# pure pursuit 0.058 m: the learned residual still loses.
ESTIMATOR_MODEL = Path(
    os.environ.get("CERT_MPPI_ESTIMATOR_MODEL", ROOT / "cert_mppi_ros" / "models" / "koopman_bicycle.npz")
)


def friction_schedule(seed: int, seconds: float):
    """mu(t): piecewise constant, a new level uniform in [0.3, 0.9] every 15-30 s (seeded)."""
    rng = np.random.default_rng(seed)
    times, levels, t = [], [], 0.0
    while t < seconds + 120.0:
        times.append(t)
        levels.append(float(rng.uniform(0.3, 0.9)))
        t += float(rng.uniform(15.0, 30.0))
    edges, values = np.array(times), np.array(levels)
    return lambda s: float(values[np.searchsorted(edges, s, side="right") - 1])


def drop_friction(t: float) -> float:
    return MU_BEFORE if t < DROP_TIME else MU_AFTER


def run(cmd: list[str], log: Path) -> str:
    """Run a CLI command, echo it, keep its output in ``log``; raise with its stderr when it fails."""
    print("$", " ".join(str(c) for c in cmd), flush=True)
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=ROOT)
    log.write_text(done.stdout + done.stderr)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}): {done.stderr[-3000:]}")
    return done.stdout


# -- 1. record ------------------------------------------------------------------------------------
def record(out: Path, seconds: float, seed: int) -> dict:
    from foreign_vehicle import ForeignVehicleNode

    from cert_mppi_ros.ros import topics
    from cert_mppi_ros.ros.conversions import status_values
    from cert_mppi_ros.ros.diagnostics import is_node_status
    from cert_mppi_ros.rostools.launch import Launch, domain_id_for
    from cert_mppi_ros.rostools.probe import Probe

    bag = out / "bags" / "excitation"
    bag.parent.mkdir(parents=True, exist_ok=True)
    domain = domain_id_for(offset=977)
    mu = friction_schedule(seed, seconds)
    start_points = np.array([[0.0, 0.0], [1.0, 0.0]])  # the vehicle starts at rest at the origin, heading 0
    with Launch(domain, out / "logs_record") as launch, Probe(domain) as probe:
        diags = probe.subscribe(topics.DIAGNOSTICS)
        vehicle = ForeignVehicleNode(
            probe.node, start_points, speed=0.0, seed=seed, friction=mu, extrinsic_topic="/vehicle/extrinsic"
        )
        launch.start(
            "recorder",
            {"output": str(bag), "topics": ["/vehicle/odom", "/vehicle/cmd", "/vehicle/extrinsic"]},
        )
        probe.spin(3.0)  # the recorder subscribes before the drive starts
        launch.start(
            "exciter",
            {
                "duration": float(seconds),
                "seed": int(seed),
                "wheelbase": VEHICLE["wheelbase"],
                **EXCITATION,
            },
            wiring=False,
            remaps={"odom": "/vehicle/odom", "cmd": "/vehicle/cmd"},
        )
        assert probe.spin_until(lambda: len(vehicle.command_stamps) > 3, 120, launch.check_alive)
        vehicle.running = True
        started = time.monotonic()

        def mode() -> str:
            found = [s for _, a in diags for s in a.status if is_node_status(s.name, "exciter")]
            return status_values(found[-1]).get("mode", "") if found else ""

        last_print = 0.0
        while mode() != "done" and time.monotonic() - started < seconds + 60.0:
            probe.spin(1.0)
            launch.check_alive()
            if time.monotonic() - last_print > 30.0:
                last_print = time.monotonic()
                s = vehicle.plant.state
                print(
                    f"  recording: {time.monotonic() - started:5.0f} s, mode {mode()}, v {s[3]:.1f} m/s, "
                    f"mu {vehicle.plant.mu:.2f}",
                    flush=True,
                )
        probe.spin(2.0)
        codes = {"recorder": launch.stop("recorder"), "exciter": launch.stop("exciter")}
    states = np.array([s for _, s, _ in vehicle.log])
    origin = states[0, :2]
    summary = {
        "bag": str(bag),
        "excitation_s": float(seconds),
        "driven_s": float(vehicle.log[-1][0] - vehicle.log[0][0]),
        "exciter_final_mode": mode(),
        "exit_codes": codes,
        "speed_range_m_s": [float(states[:, 3].min()), float(states[:, 3].max())],
        "max_distance_from_start_m": float(np.hypot(*(states[:, :2] - origin).T).max()),
        "friction_levels": sorted({round(mu(t), 3) for t in np.arange(0.0, seconds, 1.0)}),
    }
    print(f"  recorded: {summary}", flush=True)
    return summary


# -- 2./3. convert and train ----------------------------------------------------------------------
def convert(out: Path) -> dict:
    vehicle = [a for k, v in VEHICLE.items() for a in ("--vehicle", f"{k}={v:g}")]
    text = run(
        [*CLI, "dataset", "--from-bag", out / "bags" / "excitation", "--odom", "/vehicle/odom"]
        + ["--cmd", "/vehicle/cmd", "--extrinsic", "/vehicle/extrinsic", *vehicle, "--out", out / "dataset"]
        + ["--force"],
        out / "convert.log",
    )
    return {"output": text.strip().splitlines()[-1]}


def train(out: Path) -> dict:
    models = out / "models"
    text = run(
        [*CLI, "train", "residual", "--benchmark", "bicycle", "--data", out / "dataset"]
        + ["--config", ROOT / "config" / "train_quick.yaml", "--out", models, "--name", "residual_vehicle"]
        + ["--force", "--quiet", "--no-checkpoint"],
        out / "train_residual.log",
    )
    koopman = run(
        [
            *CLI,
            "train",
            "koopman",
            "--data",
            out / "dataset",
            "--out",
            models / "koopman_vehicle.npz",
            "--force",
        ],
        out / "train_koopman.log",
    )
    check = run([*CLI, "certify", models / "koopman_vehicle.npz", "--check"], out / "certify.log")
    return {
        "residual": text.strip().splitlines(),
        "koopman": koopman.strip().splitlines()[-6:],
        "certify": check,
    }


# -- 4. evaluate offline --------------------------------------------------------------------------
def controller_values(model_name: str, model_path: str, seed: int) -> dict:
    from cert_mppi_ros.nodes.controller import SPECS

    values = {spec.name: spec.default for spec in SPECS}
    return values | VEHICLE | {"model": model_name, "model_path": model_path, "seed": seed}


def closed_loop(task: tuple[str, str, int, str]) -> dict:
    """The double lane change with the friction drop on the foreign vehicle, offline: the controller's
    MPPI (``NodeMppi``, timer-mode settings) every 50 ms on the estimate rolled ``actuation_delay`` ahead
    under the held command (``control.stop.roll``, as the node does), the vehicle at 50 Hz holding each
    command. The estimate is the vehicle's noisy odometry, or (``filtered``) the estimator's filter of
    issue 13 on it: the shipped Koopman model's lifted Kalman filter, Q x 10, R = the odometry's
    covariance. ``condition``: 'odometry', 'filtered', or 'supervised' (filtered, and the controller node's
    :class:`~cert_mppi_ros.control.supervisor.Supervisor` with its default tracking-error watchdog: the
    safe mode, pure pursuit at half speed, while the estimate is more than 2 m off the path).
    ``model_name='pure_pursuit'``: the model-free baseline (no delay compensation).
    ``task = (model_name, model_path, seed, condition)``."""
    import torch
    from foreign_vehicle import SlipBicycle

    from cert_mppi_ros.control.baseline import PurePursuit
    from cert_mppi_ros.control.mppi_nominal import NodeMppi
    from cert_mppi_ros.control.stop import BrakeToHold, roll
    from cert_mppi_ros.control.supervisor import SAFE, Supervisor
    from cert_mppi_ros.koopman.estimator import LiftedKalmanFilter
    from cert_mppi_ros.koopman.model import KoopmanModel
    from cert_mppi_ros.koopman.state_filter import StateKalmanFilter, state_process_cov
    from cert_mppi_ros.plants import make_plant
    from cert_mppi_ros.plants.scenario import double_lane_change_scenario

    model_name, model_path, seed, condition = task
    filtered = condition in ("filtered", "supervised")
    seconds = 12.0

    torch.set_num_threads(1)
    scenario = double_lane_change_scenario(
        speed=SPEED, mu_before=MU_BEFORE, mu_after=MU_AFTER, drop_time=DROP_TIME, wind=0.0, duration=seconds
    )
    plant = make_plant("bicycle", VEHICLE)
    if model_name == "pure_pursuit":
        controller, delay = PurePursuit(plant, scenario), 0.0
    else:
        controller, delay = (
            NodeMppi(controller_values(model_name, model_path, seed), plant, scenario),
            SERVO_LAG,
        )
        if condition == "supervised":
            controller = Supervisor(
                safe=PurePursuit(plant, scenario, speed_scale=0.5),
                stopper=BrakeToHold(2, 1),
                nominal=controller,
                tracking_error=scenario.path.distance,
                tracking_limit=2.0,  # the controller node's max_tracking_error default
            )
    safe_steps = 0
    car = SlipBicycle()
    car.state[:4] = [0.0, 0.0, 0.0, SPEED]
    noise = np.array([0.02, 0.02, 0.005, 0.02])  # the vehicle node's odometry noise
    rng = np.random.default_rng(seed)
    koopman = KoopmanModel.load(ESTIMATOR_MODEL)
    if koopman.frame.is_pose:  # the estimator node's default: the pose model's state EKF, Q x 3 here
        kf = StateKalmanFilter(
            koopman, process_cov=state_process_cov(koopman) * 3.0, measurement_cov=np.diag(noise**2)
        )
    else:  # the world-frame lifted filter, Q x 10 here (issue 13)
        kf = LiftedKalmanFilter(koopman, process_cov=koopman.Q * 10.0, measurement_cov=np.diag(noise**2))
    kf.reset(car.state[:4].copy())
    command, lateral, compute = np.zeros(2), [], []
    for k in range(round(seconds / 0.02)):
        t = k * 0.02
        car.mu = drop_friction(t)
        xi = np.array([car.mu, 0.0])
        measured = car.state[:4] + noise * rng.standard_normal(4)  # the odometry, 50 Hz
        if filtered and k > 0:
            kf.predict(command, koopman.disturbance(t, xi[None])[0])
            estimate = kf.update(measured).state
        else:
            estimate = measured
        if k % 5 == 0:  # 20 Hz
            state = roll(plant, estimate, command, xi, t, delay) if delay > 0 else estimate
            began = time.perf_counter()
            decision = controller.command(t + delay, state, xi)
            if isinstance(controller, Supervisor):
                safe_steps += decision.mode == SAFE
                decision = decision.command
            command = np.asarray(decision, dtype=float)
            compute.append(time.perf_counter() - began)
        car.step(command, 0.02)
        lateral.append(float(scenario.path.project(car.state[None, :2])[1][0]))
    lateral = np.array(lateral)
    return {
        "lateral_rmse_m": float(np.sqrt(np.mean(lateral**2))),
        "lateral_max_m": float(np.abs(lateral).max()),
        "after_drop_rmse_m": float(np.sqrt(np.mean(lateral[round(DROP_TIME / 0.02) :] ** 2))),
        "compute_ms_median": 1e3 * float(np.median(compute)),
        "safe_steps": int(safe_steps),
        "lateral_m": lateral.tolist(),
    }


def models(out: Path) -> dict[str, tuple[str, str]]:
    learned = out / "models" / "residual_vehicle.json"
    return {
        "pure pursuit (reference)": ("pure_pursuit", ""),
        "(a) nominal model": ("plant", ""),
        "(b) residual learned from its bags": ("residual", str(learned)),
        "(c) residual shipped for our bicycle": ("residual", ""),
    }


def evaluate(out: Path, seeds: int, condition: str, first_seed: int) -> dict:
    """Every model of :func:`models` on seeds ``first_seed ... first_seed + seeds - 1`` (two processes)."""
    from multiprocessing import Pool

    from tqdm import tqdm

    tasks = [
        (model_name, path, seed, condition)
        for model_name, path in models(out).values()
        for seed in range(first_seed, first_seed + seeds)
    ]
    with Pool(2) as pool:
        done = list(tqdm(pool.imap(closed_loop, tasks), total=len(tasks), desc="closed loops"))
    results = {}
    for index, (label, (model_name, path)) in enumerate(models(out).items()):
        runs = done[index * seeds : (index + 1) * seeds]
        rmse = np.array([r["lateral_rmse_m"] for r in runs])
        results[label] = {
            "model": model_name,
            "model_path": path,
            "lateral_rmse_m": rmse.tolist(),
            "mean_m": float(rmse.mean()),
            "sem_m": float(rmse.std(ddof=1) / np.sqrt(len(rmse))) if len(rmse) > 1 else float("nan"),
            "median_m": float(np.median(rmse)),
            "lateral_max_m": [r["lateral_max_m"] for r in runs],
            "after_drop_rmse_m": [r["after_drop_rmse_m"] for r in runs],
            "compute_ms_median": float(np.median([r["compute_ms_median"] for r in runs])),
            "safe_steps": [r["safe_steps"] for r in runs],
            "trace_first_seed": runs[0]["lateral_m"],
        }
    return results


# -- 5. deploy live -------------------------------------------------------------------------------
def deploy(out: Path) -> dict:
    from foreign_vehicle import drive

    from cert_mppi_ros.rostools.launch import domain_id_for

    results = {}
    for index, (label, (model_name, path)) in enumerate(models(out).items()):
        algorithm = "pure_pursuit" if model_name == "pure_pursuit" else "mppi"
        params = {**VEHICLE}
        if algorithm == "mppi":
            params |= {
                "model": model_name,
                "model_path": path,
                "compile": True,
                "actuation_delay": SERVO_LAG,
            }
        result = drive(
            out / f"deploy_{index}",
            domain_id_for(offset=983 + 7 * index),
            algorithm,
            12.0,
            params,
            friction=drop_friction,
        )
        print(f"  live, {label}: {result['lateral_rmse_m']:.3f} m, {result['rate_hz']:.1f} Hz", flush=True)
        results[label] = result
    return results


# -- report ---------------------------------------------------------------------------------------
def report(out: Path, results: dict) -> None:
    lines = ["# Bring your own vehicle: measured", ""]
    if "record" in results:
        r = results["record"]
        lines += [
            f"Excitation: {r['excitation_s']:.0f} s through the `exciter` and `recorder` nodes, speeds "
            f"{r['speed_range_m_s'][0]:.1f}-{r['speed_range_m_s'][1]:.1f} m/s, at most "
            f"{r['max_distance_from_start_m']:.0f} m from the start, friction levels {r['friction_levels']}.",
            "",
        ]
    if "convert" in results:
        lines += [f"Dataset: {results['convert']['output']}", ""]
    for condition, evaluation in results.get("evaluate", {}).items():
        source = {
            "filtered": "the estimator's filter (shipped Koopman model, Q x 10) on the odometry",
            "odometry": "the raw odometry",
            "supervised": "the filter, under the controller's supervisor (safe mode while > 2 m off the path)",
        }[condition]
        lines += [
            "Double lane change at 10 m/s, friction 0.9 -> 0.3 at t = 5 s, offline (the controller's MPPI, "
            f"timer-mode settings), planning from {source}; lateral RMSE [m]:",
            "",
            "| model | mean +- s.e. | median | runs > 0.3 m | after the drop (mean) | max (worst) | safe-mode steps |",
            "|---|---|---|---|---|---|---|",
        ]
        for label, r in evaluation.items():
            rmse = np.array(r["lateral_rmse_m"])
            lines.append(
                f"| {label} | {r['mean_m']:.3f} +- {r['sem_m']:.3f} | {r['median_m']:.3f} | "
                f"{int((rmse > 0.3).sum())} of {len(rmse)} | {np.mean(r['after_drop_rmse_m']):.3f} | "
                f"{max(r['lateral_max_m']):.2f} | {sum(r.get('safe_steps', [0]))} |"
            )
        lines.append("")
    if "deploy" in results:
        lines += [
            "Live, through the `controller` executable on the vehicle node (one run each):",
            "",
            "| model | lateral RMSE [m] | max [m] | commands [Hz] | stop / safe steps |",
            "|---|---|---|---|---|",
        ]
        for label, r in results["deploy"].items():
            lines.append(
                f"| {label} | {r['lateral_rmse_m']:.3f} | {r['lateral_max_m']:.2f} | {r['rate_hz']:.1f} | "
                f"{r['steps_stop']} / {r['steps_safe']} |"
            )
        lines.append("")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if "evaluate" in results:
        plot(out, results["evaluate"]["filtered"])


def plot(out: Path, evaluation: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4))
    for index, (label, r) in enumerate(evaluation.items()):
        values = r["lateral_rmse_m"]
        left.scatter(np.full(len(values), index), values, s=18)
        left.errorbar(index, r["mean_m"], yerr=r["sem_m"], fmt="k_", capsize=6)
        trace = np.array(r["trace_first_seed"])
        right.plot(np.arange(len(trace)) * 0.02, trace, label=label, lw=1)
    left.set_xticks(range(len(evaluation)), [k.split(" (")[0] if k[0] != "(" else k[:3] for k in evaluation])
    left.set_yscale("log")  # a diverged run is hundreds of metres off
    left.set_ylabel("lateral RMSE [m]")
    left.set_title("per seed, mean +- s.e.")
    right.axvline(DROP_TIME, color="grey", ls="--", lw=0.8)
    right.set_xlabel("t [s]")
    right.set_ylabel("lateral error [m] (first seed)")
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "your_vehicle.png", dpi=120)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--record-seconds", type=float, default=330.0, help="excitation time [s] (330)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the excitation and the friction (0)")
    parser.add_argument("--seeds", type=int, default=20, help="seeds per model in the evaluation (20)")
    parser.add_argument(
        "--first-seed", type=int, default=100, help="first evaluation seed (100; the pilot runs used 0-9)"
    )
    parser.add_argument("--from-stage", choices=STAGES, default="record", help="start at this stage")
    parser.add_argument("--to-stage", choices=STAGES, default="deploy", help="stop after this stage")
    parser.add_argument(
        "--conditions",
        nargs="+",
        choices=CONDITIONS,
        default=list(CONDITIONS),
        help="evaluate: what MPPI plans from",
    )
    parser.add_argument("--report-only", action="store_true", help="only rewrite the tables and the plot")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    file = args.out / "results.json"
    results = json.loads(file.read_text()) if file.is_file() else {}
    todo = [] if args.report_only else STAGES[STAGES.index(args.from_stage) : STAGES.index(args.to_stage) + 1]
    for stage in todo:
        print(f"== {stage}", flush=True)
        began = time.monotonic()
        if stage == "record":
            results[stage] = record(args.out, args.record_seconds, args.seed)
        elif stage == "convert":
            results[stage] = convert(args.out)
        elif stage == "train":
            results[stage] = train(args.out)
        elif stage == "evaluate":
            results[stage] = results.get(stage, {}) | {
                condition: evaluate(args.out, args.seeds, condition, args.first_seed)
                for condition in args.conditions
            }
        else:
            results[stage] = deploy(args.out)
        results.setdefault("seconds", {})[stage] = time.monotonic() - began
        file.write_text(json.dumps(results, indent=1) + "\n")
    report(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
