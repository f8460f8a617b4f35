"""Proposition 2 measured fairly (issue 17, item 2): the cost-sample variance of MPPI's predictors at the same
states, from the same warm start, with the same noise.

States: every 0.5 s of one closed-loop run of the bicycle Table I episode 0 (pure pursuit on the double lane
change with the friction drop and wind; no predictor's own trajectory). At each state every predictor runs
one MPPI step (eager, the same seed, the same warm start: the oracle plant-MPPI's optimal sequence there),
so the M perturbation sequences are identical and only the rollout model differs. Reported per predictor
and M: the sample variance sigma_J^2 of the costs (what Proposition 2 bounds), the mean cost and the
coefficient of variation sigma_J / mean, medians over the states; over 10 seeds at a few states the variance
of the Monte Carlo mean cost and of the first command, the quantities that do fall as 1/M; and sigma_J^2
against a scaled Sigma_u, which eq. 10 does not contain.

    .venv/bin/python scripts/mppi_variance_report.py   # about 10 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from cert_mppi_ros.control.baseline import PurePursuit
from cert_mppi_ros.experiments.episodes import episode_scenario
from cert_mppi_ros.experiments.methods import ABLATIONS, get_method, load_method_model
from cert_mppi_ros.mppi import MppiController, default_config, default_cost, scenario_reference
from cert_mppi_ros.plants import make_plant
from cert_mppi_ros.plants.simulate import run_closed_loop

PREDICTORS = {  # label -> (method name, ablation?)
    "plant (oracle)": None,
    "nominal (no residual)": "no_icode",
    "nominal + ICODE residual": "csode_icode_mppi",
    "Koopman, uncertified": "koopman",
    "Koopman + ISS": "koopman_iss",
    "vanilla NODE": "vanilla_node",
}


def load(label: str):
    name = PREDICTORS[label]
    if name is None:
        return make_plant("bicycle")
    method = ABLATIONS[name] if name in ABLATIONS and name == "no_icode" else get_method("bicycle", name)
    return load_method_model("bicycle", method)


def states_of_one_run(step_s: float = 0.5):
    scenario = episode_scenario("bicycle", 0, {"duration": 12.0})
    plant = make_plant("bicycle")
    result = run_closed_loop(plant, scenario, PurePursuit(plant, scenario))
    every = int(round(step_s / scenario.dt))
    index = np.arange(every, len(result.times) - 1, every)
    return scenario, result.times[index], result.states[index], result.extrinsic[index]


def controller(model, samples: int, seed: int, scale: float = 1.0) -> MppiController:
    config = default_config(
        "bicycle",
        samples=samples,
        seed=seed,
        threads=1,
        keep_samples=0,
        noise_std=(0.05 * scale, 1.0 * scale),
    )
    return MppiController(model, default_cost("bicycle"), config)


def warm_start(scenario, time, state, xi) -> torch.Tensor:
    oracle = controller(make_plant("bicycle"), 1500, 0)
    oracle.reference = scenario_reference(scenario)
    for _ in range(4):  # a few iterations at the same time: the converged oracle sequence
        oracle.command(time, state, xi)
        oracle.last_time = None
    return oracle.nominal.clone()


def costs_at(
    mppi: MppiController, reference, time, state, xi, nominal, seed
) -> tuple[np.ndarray, np.ndarray]:
    mppi.reseed(seed)
    mppi.nominal = nominal.clone()
    mppi.previous_command = nominal[0].double().numpy().copy()
    times = time + np.arange(mppi.steps + 1) * mppi.config.dt
    result = mppi.solve(time, state, xi, reference(time, state, times))
    costs = result.costs.double().numpy().copy()
    return costs[np.isfinite(costs)], result.command.copy()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, nargs="+", default=[150, 500, 1500, 5000])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--out", default="docs/results/mppi_variance")
    args = parser.parse_args()
    torch.set_num_threads(2)
    scenario, times, states, xis = states_of_one_run()
    reference = scenario_reference(scenario)
    nominals = [warm_start(scenario, t, x, w) for t, x, w in zip(times, states, xis, strict=True)]
    per: dict[str, dict[str, dict[str, float]]] = {}
    with torch.no_grad():
        for label in PREDICTORS:
            model = load(label)
            per[label] = {}
            for m in args.samples:
                mppi = controller(model, m, 0)
                stats = []
                for t, x, w, u in zip(times, states, xis, nominals, strict=True):
                    costs, _ = costs_at(mppi, reference, t, x, w, u, 0)
                    var, mean = float(costs.var()), float(costs.mean())
                    stats.append((var, mean, np.sqrt(var) / mean, costs.size / m))
                s = np.array(stats)
                per[label][str(m)] = {
                    "sigma_J2_median": float(np.median(s[:, 0])),
                    "mean_cost_median": float(np.median(s[:, 1])),
                    "cv_median": float(np.median(s[:, 2])),
                    "finite_fraction": float(s[:, 3].min()),
                }
                print(label, m, per[label][str(m)], flush=True)
        # what falls as 1/M: the Monte Carlo mean and the command, over seeds (full pipeline, 5 states)
        model = load("nominal + ICODE residual")
        picks = np.linspace(0, len(times) - 1, 5).astype(int)
        seeds_part: dict[str, dict[str, float]] = {}
        for m in args.samples:
            mppi = controller(model, m, 0)
            mean_var, command_var, sample_var = [], [], []
            for i in picks:
                means, commands, variances = [], [], []
                for seed in range(args.seeds):
                    costs, command = costs_at(mppi, reference, times[i], states[i], xis[i], nominals[i], seed)
                    means.append(costs.mean())
                    commands.append(command[0])
                    variances.append(costs.var())
                mean_var.append(np.var(means))
                command_var.append(np.var(commands))
                sample_var.append(np.mean(variances))
            seeds_part[str(m)] = {
                "var_of_mean_cost": float(np.median(mean_var)),
                "var_of_steering_command": float(np.median(command_var)),
                "sigma_J2": float(np.median(sample_var)),
            }
            print("seeds", m, seeds_part[str(m)], flush=True)
        sigma_part: dict[str, float] = {}
        for scale in (0.5, 1.0, 2.0):
            mppi = controller(model, 1500, 0, scale)
            values = [
                costs_at(mppi, reference, t, x, w, u, 0)[0].var()
                for t, x, w, u in zip(times, states, xis, nominals, strict=True)
            ]
            sigma_part[f"{scale:g}"] = float(np.median(values))
            print("Sigma_u scale", scale, sigma_part[f"{scale:g}"], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = {"states": len(times), "per_predictor": per, "over_seeds": seeds_part, "sigma_u_scale": sigma_part}
    (out / "results.json").write_text(json.dumps(data, indent=1) + "\n")
    (out / "results.md").write_text(markdown(data, args))
    plot(data, out / "mppi_variance.png")
    print((out / "results.md").read_text())
    return 0


def markdown(data: dict, args) -> str:
    ms = [str(m) for m in args.samples]
    lines = [
        "# Proposition 2 measured at the same states with the same noise",
        "",
        f"Command: `python scripts/mppi_variance_report.py`; {data['states']} states of one pure-pursuit run of "
        "Table I's bicycle episode 0, the same warm start and seed for every predictor; medians over the "
        "states.",
        "",
        "| predictor | "
        + " | ".join(f"sigma_J^2 (M={m})" for m in ms)
        + " | mean J (M=1500) | CV (M=1500) |",
        "|---|" + "---|" * (len(ms) + 2),
    ]
    for label, rows in data["per_predictor"].items():
        cells = [f"{rows[m]['sigma_J2_median']:.4g}" for m in ms]
        ref = rows.get("1500", rows[ms[-1]])
        lines.append(
            f"| {label} | "
            + " | ".join(cells)
            + f" | {ref['mean_cost_median']:.4g} | {ref['cv_median']:.3g} |"
        )
    lines += [
        "",
        "Over seeds (nominal + ICODE residual, 5 states): the sample variance stays, the variance of the "
        "Monte Carlo mean and of the command fall with M.",
        "",
        "| M | sigma_J^2 | Var(mean J) over seeds | M Var(mean J) | Var(first steering command) [rad^2] |",
        "|---|---|---|---|---|",
    ]
    for m in ms:
        row = data["over_seeds"][m]
        lines.append(
            f"| {m} | {row['sigma_J2']:.4g} | {row['var_of_mean_cost']:.4g} | "
            f"{int(m) * row['var_of_mean_cost']:.4g} | {row['var_of_steering_command']:.3g} |"
        )
    lines += [
        "",
        "sigma_J^2 against the perturbation scale (Sigma_u times s^2, M = 1500): "
        + ", ".join(f"s = {k}: {v:.4g}" for k, v in data["sigma_u_scale"].items()),
        "",
        "![variance](mppi_variance.png)",
        "",
    ]
    return "\n".join(lines)


def plot(data: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for label, rows in data["per_predictor"].items():
        ms = sorted(int(m) for m in rows)
        axes[0].loglog(ms, [rows[str(m)]["sigma_J2_median"] for m in ms], marker="o", label=label)
    axes[0].set_xlabel("M")
    axes[0].set_ylabel("sigma_J^2 (median over states)")
    axes[0].legend(fontsize=7)
    seeds = data["over_seeds"]
    ms = sorted(int(m) for m in seeds)
    axes[1].loglog(
        ms, [seeds[str(m)]["sigma_J2"] for m in ms], marker="o", label="sigma_J^2 (sample variance)"
    )
    axes[1].loglog(
        ms, [seeds[str(m)]["var_of_mean_cost"] for m in ms], marker="s", label="Var(mean J) over seeds"
    )
    first = seeds[str(ms[0])]["var_of_mean_cost"] * ms[0]
    axes[1].loglog(ms, [first / m for m in ms], "k--", label="1/M")
    axes[1].set_xlabel("M")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
