"""Node parameters as data: one :class:`ParamSpec` per parameter, declared with a descriptor.

A node lists its specs; :func:`declare` declares them (type, description, range, read-only flag) and
returns their values; the same list prints the ``--help`` table without starting ROS. Values come from
``--ros-args -p name:=value`` or ``--ros-args --params-file config/<node>.yaml``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from cert_mppi_ros.core.errors import ConfigError


@dataclass(frozen=True)
class ParamSpec:
    """A declared parameter. ``low``/``high`` bound numbers (inclusive), ``choices`` strings."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = True
    array_of: str | None = None  # element type of a list parameter: "string", "double", "integer", "bool"

    def check(self, value: Any) -> str | None:
        """None if ``value`` is acceptable, else the reason (naming the parameter and the value)."""
        if isinstance(self.default, bool):
            if not isinstance(value, bool):
                return f"{self.name}={value!r} must be true or false"
            return None
        if isinstance(self.default, int | float) and not isinstance(self.default, bool):
            if isinstance(value, bool) or not isinstance(value, int | float):
                return f"{self.name}={value!r} must be a number"
            if value != value or value in (float("inf"), float("-inf")):
                return f"{self.name}={value!r} must be finite"
            if self.low is not None and value < self.low:
                return f"{self.name}={value!r} is below its minimum {self.low}"
            if self.high is not None and value > self.high:
                return f"{self.name}={value!r} is above its maximum {self.high}"
        if self.choices is not None and value not in self.choices:
            return f"{self.name}={value!r} is not one of {self.choices}"
        return None


def help_text(prog: str, description: str, specs: Sequence[ParamSpec]) -> str:
    """``--help`` output: usage, description and the parameter table."""
    lines = [
        f"usage: {prog} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE] ...]",
        "",
        description.strip(),
        "",
        "parameters (set with --ros-args -p NAME:=VALUE or --params-file):",
    ]
    for spec in specs:
        extra = []
        if spec.choices:
            extra.append("one of " + "|".join(spec.choices))
        if spec.low is not None or spec.high is not None:
            extra.append(
                f"range [{'' if spec.low is None else spec.low}, {'' if spec.high is None else spec.high}]"
            )
        if not spec.read_only:
            extra.append("settable at run time")
        suffix = f" ({'; '.join(extra)})" if extra else ""
        lines.append(f"  {spec.name} (default {spec.default!r}): {spec.description}{suffix}")
    return "\n".join(lines) + "\n"


def declare(
    node: Any, specs: Sequence[ParamSpec], on_change: Callable[[str, Any], None] | None = None
) -> dict:
    """Declare ``specs`` on an rclpy node with descriptors; return ``{name: value}``.

    Raises :class:`ConfigError` naming the parameter when a supplied value is out of range. Parameters
    that are not read-only are validated when set at run time (the set is refused with the reason) and
    ``on_change(name, value)`` is called for accepted changes.
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult

    values = {}
    by_name = {spec.name: spec for spec in specs}
    for spec in specs:
        descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
        # a float parameter takes a whole number too (`-p duration:=360`, which rclpy would refuse as an
        # INTEGER for a DOUBLE): typed dynamically, checked by the spec, handed on as a float
        is_float = isinstance(spec.default, float)
        descriptor.dynamic_typing = is_float
        if spec.choices:
            descriptor.additional_constraints = "one of: " + ", ".join(spec.choices)
        if isinstance(spec.default, float) and (spec.low is not None or spec.high is not None):
            descriptor.floating_point_range = [
                FloatingPointRange(
                    from_value=float(-1e300 if spec.low is None else spec.low),
                    to_value=float(1e300 if spec.high is None else spec.high),
                    step=0.0,
                )
            ]
        elif isinstance(spec.default, int) and not isinstance(spec.default, bool) and spec.low is not None:
            descriptor.integer_range = [
                IntegerRange(
                    from_value=int(spec.low),
                    to_value=int(2**62 if spec.high is None else spec.high),
                    step=1,
                )
            ]
        default = spec.default
        if isinstance(default, list | tuple) and not default:
            from rclpy.parameter import Parameter

            kinds = {
                "string": Parameter.Type.STRING_ARRAY,
                "double": Parameter.Type.DOUBLE_ARRAY,
                "integer": Parameter.Type.INTEGER_ARRAY,
                "bool": Parameter.Type.BOOL_ARRAY,
            }
            if spec.array_of not in kinds:
                raise ConfigError(
                    f"parameter {spec.name}: an empty list default needs array_of in {tuple(kinds)}"
                )
            default = kinds[spec.array_of]
        elif isinstance(default, tuple):
            default = list(default)
        try:
            value = node.declare_parameter(spec.name, default, descriptor).value
        except Exception as exc:  # rclpy raises InvalidParameterValueException and friends
            raise ConfigError(f"parameter {spec.name}: {exc}") from None
        if isinstance(spec.default, list | tuple):
            value = [] if value is None else list(value)  # rclpy may hand back an array.array
        reason = spec.check(value)
        if reason is not None:
            raise ConfigError(f"parameter {reason}")
        values[spec.name] = float(value) if is_float else value

    def _on_set(parameters: list) -> Any:
        for parameter in parameters:
            spec = by_name.get(parameter.name)
            if spec is None:
                continue
            reason = spec.check(parameter.value)
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
        for parameter in parameters:
            if parameter.name in by_name and on_change is not None:
                value = parameter.value
                on_change(
                    parameter.name,
                    float(value) if isinstance(by_name[parameter.name].default, float) else value,
                )
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(_on_set)
    return values


# parameters every rclpy node understands without declaring them here
_ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")
_ROS_PREFIXES = ("qos_overrides.",)


def unknown_parameters(node: Any, specs: Sequence[ParamSpec]) -> list[str]:
    """Warnings for parameters given to ``node`` (``-p``, params files) that it does not declare.

    ROS ignores such a value silently, so a typo (``sampels``) would run with the default; each warning
    names the parameter and the closest declared name.
    """
    import difflib

    declared = [spec.name for spec in specs]
    given = getattr(node, "_parameter_overrides", None) or {}
    out = []
    for name in sorted(given):
        if name in declared or name in _ROS_PARAMETERS or name.startswith(_ROS_PREFIXES):
            continue
        close = difflib.get_close_matches(name, declared, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        out.append(f"unknown parameter {name!r} ignored{hint}")
    return out


def params_file_warnings(files: Sequence[str], node_name: str, namespace: str = "/") -> list[str]:
    """Warnings for params files that hold no section for this node (e.g. a misspelt ``controler:``).

    A section applies when its key is the node's name or fully qualified name, or a wildcard pattern
    (``/**``, ``/**/controller``, ``*``) that matches it.
    """
    import difflib
    import fnmatch

    import yaml

    fqn = (namespace.rstrip("/") + "/" + node_name) if namespace else "/" + node_name
    out = []
    for file in files:
        try:
            with open(file, encoding="utf8") as handle:
                data = yaml.safe_load(handle)
        except (OSError, yaml.YAMLError):
            continue  # reported (and fatal) before rclpy starts
        if not isinstance(data, dict):
            out.append(f"params file {file!r} is not a mapping of node names to ros__parameters")
            continue
        keys = [str(k) for k in data]

        def applies(key: str) -> bool:
            pattern = key if key.startswith("/") else "/" + key
            return key in (node_name, fqn) or fnmatch.fnmatchcase(fqn, pattern.replace("**", "*"))

        if not any(applies(k) for k in keys):
            close = difflib.get_close_matches(node_name, keys, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            out.append(
                f"params file {file!r} has no section for node {fqn!r}: sections {keys}{hint}; its values are ignored"
            )
    return out


# Parameters renamed since runs were recorded: node -> {old name: (new name, {old value: new value})}. A
# node refuses the old name (never ignores it); a recorded run's parameters are read in today's names
# (:func:`upgrade_recorded`), so an old bag replays as it ran.
RENAMED_PARAMETERS: dict[str, dict[str, tuple[str, dict[str, str]]]] = {
    # the rollout model is `model` (the CLI's word); its `plant` is the old `nominal` (the vehicle at the
    # measured xi), and `nominal` now means the vehicle at the nominal xi, as in the CLI
    "controller": {"predictor": ("model", {"nominal": "plant"})},
}


def upgrade_recorded(node: str, values: dict[str, Any]) -> dict[str, Any]:
    """``values`` (a node's recorded parameters) with the :data:`RENAMED_PARAMETERS` of ``node`` renamed,
    their values translated; an old name that is empty (today's declared placeholder) is dropped."""
    out = dict(values)
    for old, (new, translate) in RENAMED_PARAMETERS.get(node, {}).items():
        if old in out:
            value = out.pop(old)
            if value != "":
                out[new] = translate.get(value, value)
    return out


def renamed_error(node: str, values: dict[str, Any]) -> str | None:
    """The one-line refusal of an old parameter name that ``values`` (a node's declared parameters) set, or
    None; the old names are declared with an empty default so that setting one is seen, not ignored."""
    for old, (new, translate) in RENAMED_PARAMETERS.get(node, {}).items():
        if values.get(old):
            changed = ", ".join(f"{a!r} is now {b!r}" for a, b in translate.items())
            return f"parameter {old}={values[old]!r} was renamed {new} (same values, except that {changed})"
    return None


# The vehicle (bicycle benchmark): the plant parameters a node takes as ROS parameters, shared by the
# simulator (``plant``) and the ``controller`` (its nominal model, pure pursuit and stop), and recorded in
# the models trained for a vehicle (a controller refuses a model recorded for other values).
VEHICLE_SPECS = (
    ParamSpec("wheelbase", 2.5, "bicycle: the vehicle's wheelbase L [m]", low=0.1, high=20.0),
    ParamSpec("steer_limit", 0.5, "bicycle: the steering angle limit [rad]", low=0.01, high=1.5),
    ParamSpec("accel_min", -4.0, "bicycle: the strongest braking [m/s^2]", low=-20.0, high=-0.01),
    ParamSpec("accel_max", 3.0, "bicycle: the strongest acceleration [m/s^2]", low=0.01, high=20.0),
)


def vehicle_parameters(values: dict) -> dict[str, float] | None:
    """The plant parameters that :data:`VEHICLE_SPECS` set in a node's ``values`` (None for a plant whose
    parameters have no such fields, e.g. Duffing)."""
    from dataclasses import fields

    from cert_mppi_ros.plants.benchmark import get_benchmark

    own = {f.name for f in fields(get_benchmark(values["benchmark"]).parameter_type)}
    if not {spec.name for spec in VEHICLE_SPECS} <= own:
        return None
    return {spec.name: float(values[spec.name]) for spec in VEHICLE_SPECS}


# Real-time scheduling (cert_mppi_ros.core.scheduling), taken by every node: applied to all the process's
# threads once the node is running (a managed node: at its first activation, after configure has
# compiled), reported on /diagnostics (``<node>: runtime``, WARN when refused). ros2_control's names.
SCHEDULING_SPECS = (
    ParamSpec(
        "thread_priority",
        0,
        "SCHED_FIFO priority of the node's threads (0: the normal policy; needs CAP_SYS_NICE or ulimit -r)",
        low=0,
        high=99,
    ),
    ParamSpec(
        "cpu_affinity",
        (),
        "CPUs the node's threads may run on (empty: unchanged)",
        array_of="integer",
    ),
)
