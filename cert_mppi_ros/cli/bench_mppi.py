"""``cert-mppi bench mppi``: milliseconds per ICODE-MPPI control step, and the same problem in pytorch_mppi.

Both controllers roll out the same predictor object (same dynamics code, residual network and integrator),
with the same running and terminal cost, M, T, Sigma_u, lambda_T and box limits, on the double lane change
(friction 0.9, wind 3 m/s), the plant advancing 50 ms between calls. For cost parity our controller adds
pytorch_mppi's perturbation term; pytorch_mppi has no rate limits, which only add work on our side.
"""

from __future__ import annotations

import argparse
from typing import Any

from .options import add_mppi_size_options


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "mppi",
        help="ms per MPPI control step (M=1500, T=2 s, dt=0.02) and the pytorch_mppi ratio",
        description="Times MppiController.command on the double lane change with the default ICODE residual "
        "(--model), then the same problem through pytorch_mppi (benchmark-only dependency). Prints median and "
        "p95 ms per control step, the pytorch_mppi figure, the ratio and the torch thread count.",
    )
    add_mppi_size_options(parser)
    parser.add_argument("--dt", type=float, default=0.02, help="rollout step [s] (default 0.02)")
    parser.add_argument("--steps", type=int, default=40, help="timed control steps (default 40)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed control steps first (default 5)")
    parser.add_argument(
        "--model", default="residual", help="rollout model (cert_mppi_ros.mppi.models; default: residual)"
    )
    parser.add_argument("--model-file", help="artifact for --model (default: its shipped file)")
    parser.add_argument("--integrator", help="rollout integrator (default: the controller's default)")
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's setting)")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="rollout worker processes (default 1: in-process; see docs/mppi.md)",
    )
    parser.add_argument("--no-compile", action="store_true", help="time the eager rollout instead")
    parser.add_argument("--no-peer", action="store_true", help="skip pytorch_mppi")
    parser.add_argument(
        "--no-peer-compiled",
        action="store_true",
        help="skip the pytorch_mppi run with its dynamics compiled by torch.compile",
    )
    parser.add_argument("--peer-steps", type=int, default=8, help="timed pytorch_mppi steps (default 8)")
    parser.add_argument(
        "--peer-threads",
        type=int,
        help="torch threads of the pytorch_mppi run (default: torch's setting at start-up, i.e. all cores)",
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        metavar="P",
        help="time both controllers at SCHED_FIFO priority P, this process and its rollout workers, from "
        "after the build (as the controller node runs with thread_priority; docs/ros.md, 'Real-time "
        "scheduling'): the compute without the scheduler's other tasks; refused with the reason where the "
        "system does not allow it (default 0: the normal policy)",
    )
    parser.add_argument(
        "--period-ms",
        type=float,
        default=0.0,
        help="start a control step every PERIOD ms, as the controller node's timer does (50 at 20 Hz), "
        "instead of back to back; the time between steps is where the next perturbations are drawn "
        "(default 0: back to back)",
    )
    parser.add_argument(
        "--no-prefetch",
        action="store_true",
        help="draw each step's perturbations inside the step (MppiConfig.prefetch_noise=False)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", help="write a PNG of the sorted step times here")
    parser.add_argument("--json", action="store_true", help="print the numbers as JSON")
    parser.set_defaults(func=run)


def _stats(ms):
    import numpy as np

    ms = np.asarray(ms, dtype=float)
    return {
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "mean_ms": float(ms.mean()),
        "max_ms": float(ms.max()),
        "min_ms": float(ms.min()),
        "steps": int(ms.size),
    }


def _drive(command, scenario, steps: int, workers_cpu=None, period_s: float = 0.0):
    """Call ``command(t, x, xi)`` ``steps`` times at 20 Hz of plant time on the true plant, one call every
    ``period_s`` seconds of wall time (0: back to back).

    Returns wall-clock ms per call and CPU ms per call on the critical path: this process's CPU time or,
    with worker processes running beside it, the slowest worker's if larger (``workers_cpu()`` gives their
    CPU seconds of the call). On a machine other jobs also load, the CPU figure estimates the time the call
    takes on free cores (with one torch thread; with more, it sums the threads and overestimates).
    """
    import time

    import numpy as np

    from ..core.dynamics import rk4_step
    from ..plants import make_plant

    plant = make_plant(scenario.benchmark)
    state = scenario.initial_state.copy()
    wall, cpu = [], []
    for i in range(steps):
        t = 0.05 * i
        xi = scenario.extrinsic.at(t)
        start, start_cpu = time.perf_counter(), time.process_time()
        u = np.asarray(command(t, state, xi), dtype=float)
        wall.append((time.perf_counter() - start) * 1e3)
        slowest_worker = max(workers_cpu(), default=0.0) if workers_cpu is not None else 0.0
        cpu.append(max(time.process_time() - start_cpu, slowest_worker) * 1e3)
        for j in range(5):  # hold u for 50 ms of plant time
            state = rk4_step(plant, t + 0.01 * j, state[None], u[None], xi[None], 0.01)[0]
        if period_s > 0:
            time.sleep(max(0.0, start + period_s - time.perf_counter()))
    return wall, cpu


def _peer(controller, scenario, samples: int, steps: int, warmup: int, threads: int, compiled: bool = False):
    """pytorch_mppi on the same predictor and cost with ``threads`` torch threads (restored afterwards);
    ``compiled``: its dynamics function (our predictor's step) compiled with ``torch.compile``, the peer
    at its best (the first calls, which compile, are in the warm-up). Returns (wall ms, CPU ms per call,
    version)."""
    import math
    from importlib.metadata import version

    import numpy as np
    import torch
    from pytorch_mppi import MPPI

    config, cost = controller.config, controller.cost_config
    predictor, dtype, H = controller.predictor, controller.dtype, controller.steps
    q = torch.tensor(cost.state_weights, dtype=dtype) * config.dt
    r = torch.tensor(cost.control_weights, dtype=dtype) * config.dt
    qf = torch.tensor(cost.terminal_weights, dtype=dtype)
    mask = torch.zeros(len(cost.state_weights), dtype=dtype)
    for i in cost.angle_states:
        mask[i] = 1.0
    ctx: dict[str, torch.Tensor] = {}

    def wrap(error: torch.Tensor) -> torch.Tensor:
        return error - mask * (2 * math.pi * torch.round(error / (2 * math.pi)))

    step = torch.compile(predictor.step) if compiled else predictor.step

    def dynamics(state, u, t):
        return step(ctx["times"][t], state, u, ctx["xi"])

    def running_cost(state, u, t):
        error = wrap(state - ctx["reference"][t + 1])
        return (error * error * q).sum(-1) + (u * u * r).sum(-1)

    def terminal(states, actions):
        error = wrap(states[..., -1, :] - ctx["reference"][H])
        return (error * error * qf).sum(-1)

    peer = MPPI(
        dynamics,
        running_cost,
        predictor.state_dim,
        noise_sigma=torch.tensor(config.noise_covariance, dtype=dtype),
        num_samples=samples,
        horizon=H,
        lambda_=config.temperature,
        u_min=torch.tensor(config.control_low, dtype=dtype),
        u_max=torch.tensor(config.control_high, dtype=dtype),
        terminal_state_cost=terminal,
        step_dependent_dynamics=True,
    )
    torch.manual_seed(config.seed)
    reference = controller.reference
    offsets = np.arange(H + 1) * config.dt

    def command(t, state, xi):
        ctx["times"] = torch.as_tensor(t + offsets[:H], dtype=dtype)
        ctx["xi"] = torch.as_tensor(xi, dtype=dtype).expand(samples, -1)
        ctx["reference"] = torch.as_tensor(reference(t, state, t + offsets), dtype=dtype)
        with torch.no_grad():
            return peer.command(torch.as_tensor(state, dtype=dtype)).numpy()

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        wall, cpu = _drive(command, scenario, warmup + steps)
    finally:
        torch.set_num_threads(previous_threads)
    return wall[warmup:], cpu[warmup:], version("pytorch-mppi")


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import json
    import time

    import torch

    from ..mppi import MppiController, default_config, default_cost, scenario_reference
    from ..mppi.models import load_rollout_model
    from ..plants.scenario import double_lane_change_scenario

    peer_threads = args.peer_threads or torch.get_num_threads()  # before our controller sets its threads
    if not args.period_ms >= 0:
        from ..core.errors import ConfigError

        raise ConfigError(f"--period-ms {args.period_ms}: must be >= 0")
    scenario = double_lane_change_scenario()
    model = load_rollout_model(args.model, "bicycle", args.model_file).model
    overrides: dict[str, object] = dict(
        samples=args.samples,
        horizon=args.horizon,
        dt=args.dt,
        seed=args.seed,
        compile=not args.no_compile,
        threads=args.threads,
        workers=args.workers,
        keep_samples=0,
        prefetch_noise=not args.no_prefetch,
    )
    if args.integrator:
        overrides["integrator"] = args.integrator
    config = default_config("bicycle", **overrides)
    cost = dataclasses.replace(default_cost("bicycle"), perturbation_weight=1.0)
    start = time.perf_counter()
    controller = MppiController(model, cost, config, reference=scenario_reference(scenario))
    build_s = time.perf_counter() - start
    scheduling = "normal"
    if args.realtime_priority:
        from ..core.errors import ConfigError
        from ..core.scheduling import apply_scheduling

        applied = apply_scheduling(args.realtime_priority)
        if not applied.ok:
            controller.close()
            raise ConfigError(f"--realtime-priority {args.realtime_priority}: {applied.error}")
        scheduling = f"{applied.applied} ({applied.threads} threads)"
    with controller:
        wall, cpu = _drive(
            controller.command,
            scenario,
            args.warmup + args.steps,
            lambda: controller.worker_cpu_s,
            args.period_ms / 1e3,
        )
    ours, ours_cpu = wall[args.warmup :], cpu[args.warmup :]
    report: dict[str, Any] = {
        "problem": {
            "samples": config.samples,
            "horizon_s": config.horizon,
            "dt_s": config.dt,
            "rollout_steps": config.steps,
            "model": args.model,
            "integrator": config.integrator,
            "dtype": config.dtype,
        },
        "threads": torch.get_num_threads(),
        "workers": config.workers,
        "scheduling": scheduling,
        "compiled": config.compile,
        "prefetch_noise": config.prefetch_noise,
        "period_ms": args.period_ms,
        "build_s": build_s,
        "ours": _stats(ours),
        "ours_cpu": _stats(ours_cpu),
    }
    if not args.no_peer:
        peer_ms, peer_cpu, peer_version = _peer(
            controller, scenario, config.samples, args.peer_steps, 2, peer_threads
        )
        report["pytorch_mppi"] = {
            **_stats(peer_ms),
            "version": peer_version,
            "mode": "eager",
            "threads": peer_threads,
        }
        report["pytorch_mppi_cpu"] = _stats(peer_cpu)
        report["speedup"] = report["pytorch_mppi"]["median_ms"] / report["ours"]["median_ms"]
        report["speedup_cpu"] = report["pytorch_mppi_cpu"]["median_ms"] / report["ours_cpu"]["median_ms"]
        if not args.no_peer_compiled:
            peer_ms_c, peer_cpu_c, _ = _peer(
                controller, scenario, config.samples, args.peer_steps, 3, peer_threads, compiled=True
            )
            report["pytorch_mppi_compiled"] = {
                **_stats(peer_ms_c),
                "version": peer_version,
                "mode": "torch.compile(dynamics)",
                "threads": peer_threads,
            }
            report["pytorch_mppi_compiled_cpu"] = _stats(peer_cpu_c)
            # the ratio to report: the peer at its best
            report["speedup_compiled"] = (
                report["pytorch_mppi_compiled"]["median_ms"] / report["ours"]["median_ms"]
            )
    ours_stats = report["ours"]
    report["goals"] = {
        "median_le_8.3ms": ours_stats["median_ms"] <= 8.3,
        "max_le_20ms": ours_stats["max_ms"] <= 20.0,
        "speedup_ge_3x": (report["speedup"] >= 3.0) if "speedup" in report else None,
        # issue 17's goals (M = 1500, T = 2 s, 2 cores, the shipped residual)
        "median_le_4ms": ours_stats["median_ms"] <= 4.0,
        "max_le_10ms": ours_stats["max_ms"] <= 10.0,
    }
    if args.plot:
        from ..viz.tracking import plot_bench

        series = {"ICODE-MPPI": ours}
        if not args.no_peer:
            series["pytorch_mppi"] = peer_ms
        plot_bench(
            series,
            args.plot,
            title=f"M={config.samples}, T={config.horizon:g} s, {report['threads']} threads",
        )
        report["plot"] = args.plot
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    s = report["ours"]
    print(
        f"ICODE-MPPI control step, M={config.samples}, T={config.horizon:g} s at dt={config.dt:g} s "
        f"({config.steps} steps), model {args.model}, {config.integrator}, {config.dtype}, "
        f"{'compiled' if config.compile else 'eager'}, torch threads {report['threads']}, "
        f"{config.workers} rollout process(es), scheduling {scheduling}, "
        f"{'perturbations drawn ahead' if config.prefetch_noise else 'perturbations drawn in the step'}, "
        f"{f'a step every {args.period_ms:g} ms' if args.period_ms > 0 else 'steps back to back'}:"
    )
    print(
        f"  median {s['median_ms']:.2f} ms, p95 {s['p95_ms']:.2f} ms, min {s['min_ms']:.2f} ms, "
        f"max {s['max_ms']:.2f} ms "
        f"over {s['steps']} steps (build {build_s:.1f} s)"
    )
    c = report["ours_cpu"]
    print(
        f"  CPU time on the critical path: median {c['median_ms']:.2f} ms, p95 {c['p95_ms']:.2f} ms "
        "(estimates the wall time on cores no other job uses)"
    )
    if "pytorch_mppi" in report:
        p = report["pytorch_mppi"]
        print(
            f"pytorch_mppi {p['version']} (eager, torch threads {p['threads']}), same problem: "
            f"median {p['median_ms']:.2f} ms, "
            f"p95 {p['p95_ms']:.2f} ms over {p['steps']} steps; ratio {report['speedup']:.2f}x"
        )
        print(
            f"  CPU time: median {report['pytorch_mppi_cpu']['median_ms']:.2f} ms; "
            f"CPU-time ratio {report['speedup_cpu']:.2f}x"
        )
    if "pytorch_mppi_compiled" in report:
        p = report["pytorch_mppi_compiled"]
        print(
            f"pytorch_mppi {p['version']} with torch.compile(dynamics): median {p['median_ms']:.2f} ms, "
            f"p95 {p['p95_ms']:.2f} ms over {p['steps']} steps; ratio {report['speedup_compiled']:.2f}x "
            "(the ratio to report)"
        )
    goals = report["goals"]
    print(
        "goals: median <= 8.3 ms: {}; never > 20 ms: {}; >= 3x pytorch_mppi: {}; median <= 4 ms: {}; "
        "never > 10 ms: {}".format(
            *("met" if g else ("n/a" if g is None else "NOT met") for g in goals.values())
        )
    )
    if args.plot:
        print(f"plot: {args.plot}")
    return 0
