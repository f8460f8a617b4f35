"""The foundation's commands: simulate writes a plot, dataset writes a manifest, bad input exits 2."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cert_mppi_ros.cli.main import main

CLI = [sys.executable, "-m", "cert_mppi_ros.cli.main"]


def test_simulate_writes_plot_and_reports_errors(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "lateral RMSE" in out and "position RMSE" in out
    png = tmp_path / "simulate.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rmse = float(out.split("lateral RMSE ")[1].split()[0])
    assert 0.0 < rmse < 1.0  # pure pursuit stays within a lane width


def test_dataset_command_writes_manifest(tmp_path):
    out = tmp_path / "ds"
    args = [
        "dataset",
        "--benchmark",
        "duffing",
        "--trajectories",
        "3",
        "--duration",
        "1",
        "--seed",
        "4",
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 4 and manifest["shapes"]["states"] == [3, 51, 2]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--benchmark", "boat", "--trajectories", "2"], "benchmark='boat'"),
        (["--benchmark", "bicycle", "--trajectories", "0"], "trajectories=0"),
        (["--benchmark", "bicycle", "--mu-range", "0.1", "0.9"], "mu_range"),
    ],
)
def test_dataset_bad_input_exits_2_with_named_value(tmp_path, args, message):
    result = subprocess.run(
        [*CLI, "dataset", *args, "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2
    assert message in result.stderr
    assert not (tmp_path / "x").exists()


def test_help_everywhere():
    for args in (
        ["--help"],
        ["simulate", "--help"],
        ["dataset", "--help"],
        ["train", "--help"],
        ["bench", "--help"],
    ):
        result = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0 and "usage" in result.stdout, args


# the packages of pure computation: none of their modules may import rclpy (the nodes are thin adapters)
NON_ROS_PACKAGES = (
    "core", "plants", "data", "koopman", "neural", "certify", "mppi", "control", "experiments", "viz",
)  # fmt: skip


def test_core_imports_no_rclpy():
    root = Path(__file__).parents[1] / "cert_mppi_ros"
    modules = sorted(
        f"cert_mppi_ros.{package}.{file.stem}" if file.stem != "__init__" else f"cert_mppi_ros.{package}"
        for package in NON_ROS_PACKAGES
        for file in (root / package).glob("*.py")
    )
    assert len(modules) > 60
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "    assert 'rclpy' not in sys.modules, name\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


def test_core_is_the_ground_floor():
    """cert_mppi_ros.core imports no other package of cert_mppi_ros (scenarios and the simulation loop,
    which need the plants, live in plants/)."""
    import ast

    root = Path(__file__).parents[1] / "cert_mppi_ros"
    above = sorted(
        p.name for p in root.iterdir() if p.is_dir() and (p / "__init__.py").is_file() and p.name != "core"
    )
    found = []
    for file in sorted((root / "core").glob("*.py")):
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ImportFrom):
                name = ("." * node.level) + (node.module or "")
                parts = name.lstrip(".").split(".")
                absolute = name.startswith("cert_mppi_ros.") and len(parts) > 1 and parts[1] in above
                relative = node.level >= 2 and parts[0] in above
                if absolute or relative:
                    found.append(f"{file.name}: from {name} import ...")
            elif isinstance(node, ast.Import):
                found += [
                    f"{file.name}: import {a.name}"
                    for a in node.names
                    if a.name.split(".")[1:2] in ([p] for p in above)
                ]
    assert not found, found
