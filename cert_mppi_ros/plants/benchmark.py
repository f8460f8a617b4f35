"""One record per benchmark: what the rest of the package looks up instead of branching on its name.

A :class:`Benchmark` holds the plant (class and parameter type), its nominal extrinsic input xi, the
measurement noise its odometry carries, the MPPI settings and tracking cost it is controlled with, how its
datasets and experiment episodes are randomized, and the conditions its models are evaluated under.
:func:`get_benchmark` returns the record of a name and refuses an unknown one naming it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..core.errors import ConfigError
from ..core.messages import OdometryLayout
from .bicycle import BicycleParams, KinematicBicycle
from .duffing import Duffing, DuffingParams
from .episodes import double_lane_change_episode, duffing_episode
from .excitation import bicycle_excitation, duffing_excitation

DEFAULT_SAMPLES = 1500  # MPPI rollouts M (the paper's), every benchmark's default
DEFAULT_HORIZON = 2.0  # MPPI horizon T [s] (the paper's)


class DatasetRange(NamedTuple):
    """How a dataset randomizes extrinsic input ``extrinsic_index``: the :class:`~cert_mppi_ros.data.dataset.DatasetSpec`
    field (and ``cert-mppi dataset`` option) ``name`` holds an interval ``(low, high)``, or, ``symmetric``, a
    magnitude ``v`` for ``(-v, v)``."""

    name: str
    extrinsic_index: int
    symmetric: bool = False

    @property
    def option(self) -> str:
        return "--" + self.name.replace("_", "-")


class Bound(NamedTuple):
    """One clause of an evaluation condition: ``low < xi[extrinsic_index] < high`` (of its magnitude with
    ``magnitude``) at every step of a window; a None side is open."""

    extrinsic_index: int
    low: float | None = None
    high: float | None = None
    magnitude: bool = False


@dataclass(frozen=True)
class Benchmark:
    """A benchmark plant and the defaults everything else takes from it.

    ``nominal_extrinsic`` (extrinsic_dim,): xi of the residual models' nominal plant and the nodes' xi when
    none is published. ``measurement_std`` (state_dim,): the odometry noise std the simulator adds and the
    shipped Koopman estimator assumes (its R). ``mppi_noise_std`` (control_dim,) and ``mppi_rate_limit``
    (control_dim,) or None: MPPI's exploration std Sigma_u^(1/2) and its per-second rate limit.
    ``state_weights`` / ``control_weights`` / ``terminal_weights``: the diagonal tracking cost Q, R, Q_f;
    ``angle_states``: the state indices wrapped to (-pi, pi] in the cost. ``tracks_path``: the reference is a
    path in the plane (a vehicle) rather than a time-indexed state reference. ``odometry``: where each state
    entry travels in ``nav_msgs/Odometry`` (:class:`~cert_mppi_ros.core.messages.OdometryLayout`, read and
    written by every node, bag tool and replay). ``position_states``: the
    state indices of the position in the plane, ``speed_state`` that of the forward speed and
    ``accel_control`` the control index of the longitudinal acceleration (a vehicle's; empty/None
    otherwise): what the nodes' stop, envelope and ``cmd_vel`` read. ``timed_reference``: the reference and
    the plant's forcing are functions of absolute time (the controller's clock is then the stamp, not the
    time since its first estimate). ``mppi_samples`` M and
    ``mppi_horizon`` T [s]: MPPI's defaults. ``monitor_alternatives``: the certificate monitor's bank of
    alternative vehicles, (name, control scale (control_dim,), xi scale (extrinsic_dim,)) each
    (:class:`cert_mppi_ros.certify.prediction_test.Alternative`). ``dataset_ranges``: the randomized
    extrinsic ranges of its datasets (:class:`DatasetRange`, one per extrinsic input, in option order);
    ``excitation``: the dataset trajectories' exciting inputs (:mod:`~cert_mppi_ros.plants.excitation`);
    ``episode``: the experiments' randomized episode (:mod:`~cert_mppi_ros.plants.episodes`);
    ``evaluation_conditions``: named conditions on xi that the neural evaluation splits its errors by, each
    a tuple of :class:`Bound`. A record without ``excitation`` or ``episode`` cannot generate datasets or
    run the experiments (refused naming it).
    """

    name: str
    plant_type: type[KinematicBicycle] | type[Duffing]
    parameter_type: type
    nominal_extrinsic: tuple[float, ...]
    measurement_std: tuple[float, ...]
    mppi_noise_std: tuple[float, ...]
    mppi_rate_limit: tuple[float, ...] | None
    state_weights: tuple[float, ...]
    control_weights: tuple[float, ...]
    terminal_weights: tuple[float, ...]
    angle_states: tuple[int, ...]
    tracks_path: bool
    odometry: OdometryLayout
    position_states: tuple[int, ...] = ()
    speed_state: int | None = None
    accel_control: int | None = None
    timed_reference: bool = False
    mppi_samples: int = DEFAULT_SAMPLES
    mppi_horizon: float = DEFAULT_HORIZON
    monitor_alternatives: tuple[tuple[str, tuple[float, ...], tuple[float, ...]], ...] = ()
    dataset_ranges: tuple[DatasetRange, ...] = ()
    excitation: (
        Callable[[Any, np.random.Generator, np.ndarray, float], tuple[np.ndarray, np.ndarray]] | None
    ) = None
    episode: Callable[[np.random.Generator, int, Mapping[str, Any]], Any] | None = None
    evaluation_conditions: tuple[tuple[str, tuple[Bound, ...]], ...] = ()

    def extrinsic_box(self, ranges: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The (low, high) bounds (extrinsic_dim,) of a dataset's extrinsic schedules from its ``ranges``
        (the values of the :attr:`dataset_ranges` fields, e.g. a DatasetSpec's)."""
        low, high = np.empty(self.extrinsic_dim), np.empty(self.extrinsic_dim)
        for entry in self.dataset_ranges:
            value = ranges[entry.name]
            if entry.symmetric:
                low[entry.extrinsic_index], high[entry.extrinsic_index] = -value, value
            else:
                low[entry.extrinsic_index], high[entry.extrinsic_index] = value[0], value[1]
        return low, high

    def require(self, field: str) -> Any:
        """The record's ``field`` (a callable), :class:`ConfigError` naming the benchmark when it has none."""
        value = getattr(self, field)
        if value is None:
            raise ConfigError(f"benchmark {self.name} has no {field} (a Benchmark record field)")
        return value

    @property
    def heading_state(self) -> int | None:
        """The state index of the heading in the plane (the odometry's ``yaw`` entry), None without one."""
        fields = self.odometry.fields
        return fields.index("yaw") if "yaw" in fields else None

    @property
    def state_dim(self) -> int:
        return int(self.plant_type.state_dim)

    @property
    def control_dim(self) -> int:
        return int(self.plant_type.control_dim)

    @property
    def extrinsic_dim(self) -> int:
        return int(self.plant_type.extrinsic_dim)

    def __post_init__(self) -> None:
        for field, value, dim in (
            ("nominal_extrinsic", self.nominal_extrinsic, self.extrinsic_dim),
            ("measurement_std", self.measurement_std, self.state_dim),
            ("mppi_noise_std", self.mppi_noise_std, self.control_dim),
            ("mppi_rate_limit", self.mppi_rate_limit, self.control_dim),
            ("state_weights", self.state_weights, self.state_dim),
            ("control_weights", self.control_weights, self.control_dim),
            ("terminal_weights", self.terminal_weights, self.state_dim),
        ):
            if value is not None and len(value) != dim:
                raise ConfigError(f"benchmark {self.name}: {field}={value!r} must have {dim} entries")
        if self.odometry.state_dim != self.state_dim:
            raise ConfigError(
                f"benchmark {self.name}: odometry fields {self.odometry.fields!r} must have {self.state_dim} entries"
            )
        for field, indices, dim in (
            ("angle_states", self.angle_states, self.state_dim),
            ("position_states", self.position_states, self.state_dim),
            ("speed_state", () if self.speed_state is None else (self.speed_state,), self.state_dim),
            ("accel_control", () if self.accel_control is None else (self.accel_control,), self.control_dim),
        ):
            if any(not 0 <= i < dim for i in indices):
                raise ConfigError(f"benchmark {self.name}: {field}={indices!r} must index 0..{dim - 1}")
        if self.dataset_ranges and sorted(r.extrinsic_index for r in self.dataset_ranges) != list(
            range(self.extrinsic_dim)
        ):
            raise ConfigError(
                f"benchmark {self.name}: dataset_ranges must give each of the {self.extrinsic_dim} extrinsic "
                f"inputs one range, got indices {[r.extrinsic_index for r in self.dataset_ranges]}"
            )
        for condition, bounds in self.evaluation_conditions:
            if any(not 0 <= b.extrinsic_index < self.extrinsic_dim for b in bounds):
                raise ConfigError(
                    f"benchmark {self.name}: evaluation condition {condition!r} must index 0..{self.extrinsic_dim - 1}"
                )
        for name, control_scale, extrinsic_scale in self.monitor_alternatives:
            if len(control_scale) != self.control_dim or len(extrinsic_scale) != self.extrinsic_dim:
                raise ConfigError(
                    f"benchmark {self.name}: monitor alternative {name!r} must scale {self.control_dim} "
                    f"controls and {self.extrinsic_dim} extrinsic inputs"
                )


_RECORDS = (
    Benchmark(
        name="bicycle",  # state [p_x, p_y, psi, v], control [delta rad, a m/s^2], xi [mu, wind m/s]
        plant_type=KinematicBicycle,
        parameter_type=BicycleParams,
        nominal_extrinsic=(0.9, 0.0),  # a dry, calm road
        measurement_std=(0.1, 0.1, 0.02, 0.1),
        mppi_noise_std=(0.05, 1.0),
        mppi_rate_limit=(0.8, 8.0),
        state_weights=(4.0, 4.0, 2.0, 0.5),
        control_weights=(2.0, 0.05),
        terminal_weights=(8.0, 8.0, 4.0, 1.0),
        angle_states=(2,),
        tracks_path=True,
        odometry=OdometryLayout(("position.x", "position.y", "yaw", "linear.x")),  # v: body-frame forward
        position_states=(0, 1),
        speed_state=3,
        accel_control=1,
        # a friction lower than reported (a stuck or wrong estimate); less steering than commanded (an
        # actuator fault, or a longer wheelbase)
        monitor_alternatives=(
            ("friction x0.5", (1.0, 1.0), (0.5, 1.0)),
            ("steering x0.7", (0.7, 1.0), (1.0, 1.0)),
        ),
        dataset_ranges=(DatasetRange("mu_range", 0), DatasetRange("wind_max", 1, symmetric=True)),
        excitation=bicycle_excitation,
        episode=double_lane_change_episode,
        evaluation_conditions=(
            ("low_friction", (Bound(0, high=0.5),)),
            ("strong_wind", (Bound(1, low=3.0, magnitude=True),)),
            ("benign", (Bound(0, low=0.8), Bound(1, high=1.0, magnitude=True))),
        ),
    ),
    Benchmark(
        name="duffing",  # state [q, q'], control [u], xi [a_w]
        plant_type=Duffing,
        parameter_type=DuffingParams,
        nominal_extrinsic=(0.0,),  # no forcing
        measurement_std=(0.02, 0.05),
        mppi_noise_std=(1.0,),
        mppi_rate_limit=None,
        state_weights=(20.0, 1.0),
        control_weights=(0.02,),
        terminal_weights=(20.0, 1.0),
        angle_states=(),
        tracks_path=False,
        odometry=OdometryLayout(("position.x", "linear.x")),
        timed_reference=True,
        dataset_ranges=(DatasetRange("amplitude_range", 0),),
        excitation=duffing_excitation,
        episode=duffing_episode,
        evaluation_conditions=(
            ("strong_forcing", (Bound(0, low=0.6),)),
            ("weak_forcing", (Bound(0, high=0.2),)),
        ),
    ),
)
REGISTRY: dict[str, Benchmark] = {record.name: record for record in _RECORDS}
BENCHMARKS: tuple[str, ...] = tuple(REGISTRY)


def get_benchmark(name: str) -> Benchmark:
    """The record of benchmark ``name``; :class:`ConfigError` naming it when there is none."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise ConfigError(f"benchmark={name!r} is unknown; expected one of {BENCHMARKS}") from None
