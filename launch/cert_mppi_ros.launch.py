"""Launch the closed loop on a full ROS 2 install: ``ros2 launch cert_mppi_ros cert_mppi_ros.launch.py``.

Starts the plant, estimator, controller, certificate_monitor and recorder, each as its own process with
``share/cert_mppi_ros/config/<node>.yaml`` (``config_dir:=`` for another directory), the topic wiring of
this project's own system (:data:`cert_mppi_ros.ros.topics.WIRING`, where the installed version has it)
and these arguments:

- ``benchmark:=bicycle|duffing``: the plant, and the models the other nodes load;
- ``use_sim_time:=true|false``: whether the estimator, controller and monitor run on the plant's
  ``/clock`` (the plant publishes it and runs on wall time itself);
- ``with_plant:=false``: no simulated plant (drive a vehicle of your own: remap its topics);
- ``record:=false``: no bag; ``bag:=DIR``: the recorder's output (empty: ``bags/run_<UTC time>``);
- ``start_delay:=S``: wall seconds the plant waits before step 0, for the others to come up.

Without ``launch``/``launch_ros`` (a venv: they have no wheels) ``cert-mppi demo`` runs the same nodes.
"""

from __future__ import annotations

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

PACKAGE = "cert_mppi_ros"
NODES = ("plant", "estimator", "controller", "certificate_monitor", "recorder")
BENCHMARK_NODES = ("plant", "estimator", "controller", "certificate_monitor")
SIM_TIME_NODES = ("estimator", "controller", "certificate_monitor")  # the plant is the clock


def remappings(node: str) -> list[tuple[str, str]]:
    """(relative name, topic) rules that wire ``node`` into this project's system ([] if none)."""
    try:
        from cert_mppi_ros.ros import topics
    except ImportError:  # the package is not importable from the launching interpreter
        return []
    return list(getattr(topics, "WIRING", {}).get(node, {}).items())


def generate_launch_description() -> LaunchDescription:
    """The five nodes and their launch arguments."""
    arg = LaunchConfiguration
    arguments = [
        DeclareLaunchArgument(
            "benchmark",
            default_value="bicycle",
            choices=["bicycle", "duffing"],
            description="plant to simulate and the models to load",
        ),
        DeclareLaunchArgument(
            "use_sim_time",
            default_value="true",
            choices=["true", "false"],
            description="estimator, controller and monitor on the plant's /clock",
        ),
        DeclareLaunchArgument(
            "with_plant",
            default_value="true",
            choices=["true", "false"],
            description="start the simulated plant (false: a vehicle of your own)",
        ),
        DeclareLaunchArgument(
            "record", default_value="true", choices=["true", "false"], description="start the recorder"
        ),
        DeclareLaunchArgument(
            "bag", default_value="", description="recorder output directory (empty: bags/run_<UTC time>)"
        ),
        DeclareLaunchArgument(
            "config_dir",
            default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "config"]),
            description="directory of the <node>.yaml parameter files",
        ),
        DeclareLaunchArgument(
            "start_delay", default_value="3.0", description="plant: wall seconds to wait before step 0"
        ),
    ]
    conditions = {
        "plant": IfCondition(arg("with_plant")),
        "recorder": IfCondition(arg("record")),
    }
    nodes = []
    for name in NODES:
        overrides: dict[str, object] = {}
        if name in BENCHMARK_NODES:
            overrides["benchmark"] = ParameterValue(arg("benchmark"), value_type=str)
        if name in SIM_TIME_NODES:
            overrides["use_sim_time"] = ParameterValue(arg("use_sim_time"), value_type=bool)
        if name == "plant":
            overrides["start_delay"] = ParameterValue(arg("start_delay"), value_type=float)
        if name == "recorder":
            overrides["output"] = ParameterValue(arg("bag"), value_type=str)
        nodes.append(
            Node(
                package=PACKAGE,
                executable=name,
                name=name,
                output="screen",
                parameters=[PathJoinSubstitution([arg("config_dir"), f"{name}.yaml"]), overrides],
                remappings=remappings(name),
                condition=conditions.get(name),
            )
        )
    return LaunchDescription([*arguments, *nodes])
