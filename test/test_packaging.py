"""The package builds with colcon and every executable resolves the way `ros2 run` resolves it.

`ros2 run PKG EXE` asks the ament index for the package prefix (a marker file under
share/ament_index/resource_index/packages/PKG on AMENT_PREFIX_PATH), then runs PREFIX/lib/PKG/EXE.
ros2cli has no wheels, so this test performs that resolution itself with ament_index_python.
"""

import ast
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path
from xml.etree import ElementTree

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "cert_mppi_ros"


def console_scripts() -> list[str]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "CONSOLE_SCRIPTS":
            return [ast.literal_eval(elt).split("=")[0].strip() for elt in node.value.elts]
    raise AssertionError("setup.py has no CONSOLE_SCRIPTS list")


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
