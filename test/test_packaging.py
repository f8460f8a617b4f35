"""The package builds with colcon and every executable resolves the way `ros2 run` resolves it.

`ros2 run PKG EXE` asks the ament index for the package prefix (a marker file under
share/ament_index/resource_index/packages/PKG on AMENT_PREFIX_PATH), then runs PREFIX/lib/PKG/EXE.
ros2cli has no wheels, so this test performs that resolution itself with ament_index_python.
"""

import ast
import importlib
import importlib.util
import os
import runpy
import shutil
import subprocess
import sys
import sysconfig
import types
from pathlib import Path
from xml.etree import ElementTree

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "cert_mppi_ros"
LAUNCH_FILE = ROOT / "launch" / "cert_mppi_ros.launch.py"
LAUNCHED = ("plant", "estimator", "controller", "certificate_monitor", "recorder")


def console_scripts() -> list[str]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "CONSOLE_SCRIPTS":
            return [ast.literal_eval(elt).split("=")[0].strip() for elt in node.value.elts]
    raise AssertionError("setup.py has no CONSOLE_SCRIPTS list")


def console_script_targets() -> dict[str, str]:
    """``{executable: module:function}`` of setup.py's CONSOLE_SCRIPTS."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "CONSOLE_SCRIPTS":
            pairs = [ast.literal_eval(elt).split("=") for elt in node.value.elts]
            return {name.strip(): target.strip() for name, target in pairs}
    raise AssertionError("setup.py has no CONSOLE_SCRIPTS list")


def test_every_node_has_its_executable_its_config_and_a_launcher_entry():
    """The six node executables (the exciter too, which no launch file starts: it drives a real vehicle)
    are the nodes Launch.start knows, each with config/<node>.yaml."""
    from cert_mppi_ros.rostools.launch import NODE_MODULES

    targets = console_script_targets()
    nodes = {name: target for name, target in targets.items() if name != "cert-mppi"}
    assert set(nodes) == set(NODE_MODULES) == {*LAUNCHED, "exciter"}
    for name, target in nodes.items():
        assert target == f"{NODE_MODULES[name]}:main", name
        assert (ROOT / "config" / f"{name}.yaml").is_file(), name


def test_package_xml_declares_ament_python_and_depends():
    root = ElementTree.parse(ROOT / "package.xml").getroot()
    assert root.attrib["format"] == "3"
    assert root.findtext("name") == PACKAGE
    assert root.find("export/build_type").text == "ament_python"
    deps = {e.text for e in root.findall("exec_depend")}
    wanted = {
        "rclpy",
        "std_msgs",
        "geometry_msgs",
        "nav_msgs",
        "diagnostic_msgs",
        "visualization_msgs",
        "rosgraph_msgs",
    }
    assert wanted <= deps


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    colcon = Path(sys.executable).parent / "colcon"
    if not colcon.exists():
        pytest.fail(f"colcon is not installed next to {sys.executable}; run scripts/setup.sh")
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / PACKAGE
    files = (
        subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        .stdout.decode()
        .split("\0")
    )
    for rel in filter(None, files):
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    result = subprocess.run(
        [str(colcon), "build", "--base-paths", "src", "--event-handlers", "console_direct-"],
        cwd=ws,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return ws / "install"


def test_every_executable_resolves_like_ros2_run_and_prints_help(colcon_install):
    from ament_index_python.packages import get_package_prefix

    prefix_path = str(colcon_install / PACKAGE)
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = prefix_path + os.pathsep + env.get("AMENT_PREFIX_PATH", "")
    site = Path(prefix_path) / Path(sysconfig.get_path("purelib")).relative_to(sys.prefix)
    env["PYTHONPATH"] = str(site) + os.pathsep + env.get("PYTHONPATH", "")
    old = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = env["AMENT_PREFIX_PATH"]
    try:
        prefix = Path(get_package_prefix(PACKAGE))
    finally:
        if old is None:
            os.environ.pop("AMENT_PREFIX_PATH")
        else:
            os.environ["AMENT_PREFIX_PATH"] = old
    assert prefix == Path(prefix_path)
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    assert (prefix / "share" / PACKAGE / "package.xml").is_file()
    for yaml in (ROOT / "config").glob("*.yaml"):
        assert (prefix / "share" / PACKAGE / "config" / yaml.name).is_file(), yaml.name
    assert (prefix / "share" / PACKAGE / "launch" / LAUNCH_FILE.name).is_file()  # for ros2 launch
    names = console_scripts()
    assert "cert-mppi" in names
    for name in names:
        exe = prefix / "lib" / PACKAGE / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
        out = subprocess.run([str(exe), "--help"], env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, f"{name} --help failed:\n{out.stdout}\n{out.stderr}"
        assert "usage" in out.stdout.lower(), out.stdout


def test_every_executable_is_on_path_in_the_venv():
    bindir = Path(sys.executable).parent
    for name in console_scripts():
        assert (bindir / name).is_file(), f"{name} is not in {bindir}; run scripts/setup.sh"
    out = subprocess.run([str(bindir / "cert-mppi"), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "simulate" in out.stdout and "dataset" in out.stdout


def test_setup_installs_the_launch_file_to_share(monkeypatch):
    import setuptools

    captured: dict = {}
    monkeypatch.setattr(setuptools, "setup", lambda **kwargs: captured.update(kwargs))
    monkeypatch.chdir(ROOT)  # colcon and pip run setup.py from the package directory
    runpy.run_path(str(ROOT / "setup.py"))
    data_files = dict(captured["data_files"])
    assert data_files[f"share/{PACKAGE}/launch"] == ["launch/cert_mppi_ros.launch.py"]
    assert sorted(data_files[f"share/{PACKAGE}/config"]) == sorted(
        f"config/{f.name}" for f in (ROOT / "config").glob("*.yaml")
    )


def _load_launch_file() -> types.ModuleType:
    spec = importlib.util.spec_from_file_location("cert_mppi_ros_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_launch_description_builds_with_launch_ros():
    pytest.importorskip("launch_ros")  # no wheels: runs on a full ROS install only
    from launch.actions import DeclareLaunchArgument
    from launch_ros.actions import Node

    description = _load_launch_file().generate_launch_description()
    nodes = [e for e in description.entities if isinstance(e, Node)]
    assert [n.node_executable for n in nodes] == list(LAUNCHED)
    assert {n.node_package for n in nodes} == {PACKAGE}
    names = {a.name for a in description.entities if isinstance(a, DeclareLaunchArgument)}
    assert {"benchmark", "use_sim_time", "with_plant", "record", "bag", "config_dir"} <= names


class _Call:
    """A stand-in for a launch class: remembers how it was constructed."""

    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and (self.args, self.kwargs) == (other.args, other.kwargs)

    __hash__ = None


def test_launch_description_wires_every_node_to_its_config_and_arguments(monkeypatch):
    """Without launch_ros: build the description against stand-ins and check what it asks launch for."""
    names = {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument"],
        "launch.conditions": ["IfCondition"],
        "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution"],
        "launch_ros.actions": ["Node"],
        "launch_ros.parameter_descriptions": ["ParameterValue"],
        "launch_ros.substitutions": ["FindPackageShare"],
    }
    made = {}
    for module_name, classes in names.items():
        module = types.ModuleType(module_name)
        for cls in classes:
            made[cls] = type(cls, (_Call,), {})
            setattr(module, cls, made[cls])
        monkeypatch.setitem(sys.modules, module_name, module)
    for parent in ("launch", "launch_ros"):
        if parent not in sys.modules:
            monkeypatch.setitem(sys.modules, parent, types.ModuleType(parent))
    from cert_mppi_ros.ros import topics
    from cert_mppi_ros.rostools.launch import NODE_MODULES

    arg = made["LaunchConfiguration"]
    (entities,) = _load_launch_file().generate_launch_description().args
    declared = {e.args[0]: e.kwargs for e in entities if isinstance(e, made["DeclareLaunchArgument"])}
    plant_specs = {s.name: s for s in importlib.import_module(NODE_MODULES["plant"]).SPECS}
    assert declared["benchmark"]["choices"] == list(plant_specs["benchmark"].choices)
    assert declared["use_sim_time"]["default_value"] == "true"
    assert declared["config_dir"]["default_value"] == made["PathJoinSubstitution"](
        [made["FindPackageShare"](PACKAGE), "config"]
    )
    nodes = [e for e in entities if isinstance(e, made["Node"])]
    assert [n.kwargs["executable"] for n in nodes] == list(LAUNCHED)
    assert set(LAUNCHED) <= set(console_scripts())
    for node in nodes:
        name = node.kwargs["executable"]
        assert node.kwargs["package"] == PACKAGE and node.kwargs["name"] == name
        config, overrides = node.kwargs["parameters"]
        assert config == made["PathJoinSubstitution"]([arg("config_dir"), f"{name}.yaml"])
        assert (ROOT / "config" / f"{name}.yaml").is_file(), name
        declared_params = {s.name for s in importlib.import_module(NODE_MODULES[name]).SPECS}
        assert set(overrides) <= declared_params | {"use_sim_time"}, (name, sorted(overrides))
        sim_time = overrides.get("use_sim_time")
        if name in ("estimator", "controller", "certificate_monitor"):
            assert sim_time == made["ParameterValue"](arg("use_sim_time"), value_type=bool), name
        else:
            assert sim_time is None, f"{name} must not wait for /clock (the plant publishes it)"
        if name != "recorder":
            assert overrides["benchmark"] == made["ParameterValue"](arg("benchmark"), value_type=str)
        assert node.kwargs["remappings"] == list(getattr(topics, "WIRING", {}).get(name, {}).items())
    conditions = {n.kwargs["executable"]: n.kwargs["condition"] for n in nodes}
    assert conditions["plant"] == made["IfCondition"](arg("with_plant"))
    assert conditions["recorder"] == made["IfCondition"](arg("record"))
    assert conditions["controller"] is None
