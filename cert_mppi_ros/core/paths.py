"""Reference paths: the double lane change and user waypoint files, as arc-length-parameterized polylines.

The double lane change follows the smooth ISO 3888-1 equivalent used by Falcone et al. (2007,
"Predictive active steering control for autonomous vehicle systems", IEEE TCST 15(3)):

    y(x) = dy1/2 (1 + tanh z1) - dy2/2 (1 + tanh z2),
    z1 = 2.4/25 (x - 27.19) - 1.2,   z2 = 2.4/21.95 (x - 56.46) - 1.2,   dy1 = 4.05 m, dy2 = 5.7 m,

whose two tanh steps overlap: the path rises to y ~ 3.5 m near x ~ 53 m, then moves right and settles
at y = 4.05 - 5.7 = -1.65 m beyond x ~ 100 m. Its peak curvature is about 0.027 1/m, i.e. 2.7 m/s^2 of
lateral acceleration at 10 m/s: close to the mu = 0.3 limit (2.94 m/s^2), so after a friction drop the
tyres work near saturation.

Limits (checked by :meth:`ReferencePath.from_waypoints` and :func:`load_waypoints_csv` before anything
that grows with the coordinates is allocated; a violation is a :class:`~.errors.PathError` naming the
value and the limit): every coordinate finite with |x|, |y| <= ``MAX_COORDINATE`` = 1e6 m, path length
<= ``MAX_PATH_LENGTH`` = 100 km, at most ``MAX_SAMPLES`` = 1e6 resampled points (length / spacing + 2;
400 001 for 100 km at the default 0.25 m).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path as FilePath

import numpy as np

from .errors import PathError

MAX_COORDINATE = 1e6  # [m] bound on |x| and |y| of a waypoint
MAX_PATH_LENGTH = 100e3  # [m] longest path (100 km)
MAX_SAMPLES = 1_000_000  # most resampled points of a path (length / spacing + 2)


@dataclass(frozen=True)
class ReferencePath:
    """A planar path sampled densely; all arrays have shape (P,).

    Attributes: ``x``, ``y`` [m]; ``s`` cumulative arc length [m] (strictly increasing, s[0] = 0);
    ``heading`` [rad] (unwrapped); ``curvature`` [1/m].
    """

    x: np.ndarray
    y: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray

    @classmethod
    def from_waypoints(cls, points: np.ndarray, spacing: float = 0.25) -> ReferencePath:
        """Build a path from (P, 2) waypoints [m], resampled every ``spacing`` metres of arc length.

        Raises :class:`PathError` (naming the value and the limit), before allocating anything that grows
        with the coordinates, for a non-finite coordinate, one beyond :data:`MAX_COORDINATE`, a path
        longer than :data:`MAX_PATH_LENGTH` or one that would take more than :data:`MAX_SAMPLES` points.
        """
        try:
            points = np.asarray(points, dtype=float)
        except (TypeError, ValueError) as exc:
            raise PathError(f"waypoints: not an array of numbers ({exc})") from None
        if points.ndim != 2 or points.shape[1] != 2:
            raise PathError(f"waypoints: expected shape (P, 2), got {points.shape}")
        if len(points) < 2:
            raise PathError(f"waypoints: need at least 2 points, got {len(points)}")
        spacing = float(spacing)
        if not (np.isfinite(spacing) and spacing > 0):
            raise PathError(f"spacing={spacing!r} must be a finite number of metres > 0")
        if not np.isfinite(points).all():
            row = int(np.argwhere(~np.isfinite(points))[0][0])
            raise PathError(f"waypoints: non-finite coordinate in row {row}: {points[row].tolist()}")
        far = np.abs(points) > MAX_COORDINATE
        if far.any():
            row, col = (int(i) for i in np.argwhere(far)[0])
            raise PathError(
                f"waypoints: row {row}: {'xy'[col]}={points[row, col]:g} m is beyond the bound "
                f"|x|, |y| <= {MAX_COORDINATE:g} m"
            )
        seg = np.hypot(*np.diff(points, axis=0).T)
        length = float(seg.sum())
        if length > MAX_PATH_LENGTH:
            raise PathError(
                f"waypoints: path length {length:.6g} m exceeds the maximum {MAX_PATH_LENGTH:g} m"
            )
        samples = length / spacing + 2
        if samples > MAX_SAMPLES:
            raise PathError(
                f"waypoints: {length:.6g} m at spacing {spacing:g} m would take {samples:.3g} points, "
                f"more than the maximum {MAX_SAMPLES}"
            )
        if np.any(seg <= 1e-9):
            row = int(np.argmax(seg <= 1e-9))
            raise PathError(f"waypoints: rows {row} and {row + 1} coincide at {points[row].tolist()}")
        s_knots = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.arange(0.0, s_knots[-1], spacing)
        s = np.append(s, s_knots[-1]) if s_knots[-1] - s[-1] > 1e-9 else s
        x = np.interp(s, s_knots, points[:, 0])
        y = np.interp(s, s_knots, points[:, 1])
        return cls._from_samples(x, y)

    @classmethod
    def _from_samples(cls, x: np.ndarray, y: np.ndarray) -> ReferencePath:
        dx, dy = np.gradient(x), np.gradient(y)
        heading = np.unwrap(np.arctan2(dy, dx))
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        curvature = np.gradient(heading, s) if len(s) > 2 else np.zeros_like(s)
        return cls(x=x, y=y, s=s, heading=heading, curvature=curvature)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def sample(self, s: np.ndarray | float) -> np.ndarray:
        """Pose ``[x, y, heading]`` at arc length(s) ``s`` [m] (clamped to the path), shape (..., 3)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        return np.stack(
            [np.interp(s, self.s, self.x), np.interp(s, self.s, self.y), np.interp(s, self.s, self.heading)],
            -1,
        )

    @cached_property
    def _segments(self) -> tuple[np.ndarray, ...]:
        """Start points, components and squared lengths of the P - 1 segments (each (P-1,)), computed once."""
        dx, dy = np.diff(self.x), np.diff(self.y)
        return self.x[:-1], self.y[:-1], dx, dy, dx * dx + dy * dy

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest-point projection of (B, 2) points: arc length s (B,) and signed lateral error (B,) [m].

        The lateral error is positive when the point lies to the left of the path direction.
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        x0, y0, dx, dy, seg_len2 = self._segments
        rx, ry = points[:, :1] - x0, points[:, 1:2] - y0  # (B, P-1)
        t = np.clip((rx * dx + ry * dy) / seg_len2, 0.0, 1.0)
        ex, ey = rx - t * dx, ry - t * dy
        dist2 = ex * ex + ey * ey
        idx = np.argmin(dist2, axis=1)
        rows = np.arange(len(points))
        s = self.s[idx] + t[rows, idx] * np.sqrt(seg_len2[idx])
        cross = dx[idx] * ry[rows, idx] - dy[idx] * rx[rows, idx]
        return s, np.sign(cross) * np.sqrt(dist2[rows, idx])

    def project_local(self, point: np.ndarray, s_from: float, s_to: float) -> tuple[float, float]:
        """Closest point to ``point`` (2,) [m] among the segments within arc length ``[s_from, s_to]``: its
        arc length [m] and the signed lateral error [m] (positive left of the path). O(window), and on a
        path that crosses itself it stays on the lap the window is on (:meth:`project` may not)."""
        lo = max(0, int(np.searchsorted(self.s, s_from, side="right")) - 1)
        hi = min(len(self.s) - 1, int(np.searchsorted(self.s, s_to, side="left")) + 1)
        hi = max(hi, lo + 1)
        x0, y0 = self.x[lo:hi], self.y[lo:hi]
        dx, dy = self.x[lo + 1 : hi + 1] - x0, self.y[lo + 1 : hi + 1] - y0
        rx, ry = point[0] - x0, point[1] - y0
        t = np.clip((rx * dx + ry * dy) / (dx * dx + dy * dy), 0.0, 1.0)
        ex, ey = rx - t * dx, ry - t * dy
        j = int(np.argmin(ex * ex + ey * ey))
        s = float(self.s[lo + j] + t[j] * (self.s[lo + j + 1] - self.s[lo + j]))
        cross = dx[j] * ry[j] - dy[j] * rx[j]
        return s, float(math.copysign(math.hypot(ex[j], ey[j]), cross))

    def distance(self, state: np.ndarray) -> float:
        """Distance [m] of the position ``state[:2]`` from the path (the absolute lateral offset)."""
        _, lateral = self.project(np.asarray(state, dtype=float)[None, :2])
        return float(abs(lateral[0]))

    def to_csv(self, file: str | FilePath) -> None:
        """Write the path as a ``x,y`` waypoint CSV with a header."""
        with open(file, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["x", "y"])
            writer.writerows(np.stack([self.x, self.y], -1).tolist())


class PathDistance:
    """Distance [m] of a state's position from ``path``, for a check every control step: the projection
    local to the last progress (``window`` m around it, O(window)), and the global :meth:`ReferencePath.
    project` (O(path)) only when that local distance exceeds ``exact_above`` m or there is no progress yet.
    The local distance is never below the global one, so any decision against a threshold at or above
    ``exact_above`` is the one the global projection gives."""

    def __init__(self, path: ReferencePath, exact_above: float, window: float = 20.0) -> None:
        self.path, self.exact_above, self.window = path, float(exact_above), float(window)
        self.progress: float | None = None

    def __call__(self, state: np.ndarray) -> float:
        point = np.asarray(state, dtype=float)[:2]
        if self.progress is not None:
            s, lateral = self.path.project_local(
                point, self.progress - self.window, self.progress + self.window
            )
            if abs(lateral) <= self.exact_above:
                self.progress = s
                return abs(lateral)
        s_all, lateral_all = self.path.project(point[None])
        self.progress = float(s_all[0])
        return float(abs(lateral_all[0]))


def double_lane_change(length: float = 120.0, spacing: float = 0.25) -> ReferencePath:
    """The smooth double lane change of Falcone et al. (2007) from x = 0 to ``length`` metres."""
    x = np.arange(0.0, length + 1e-9, spacing)
    z1 = 2.4 / 25.0 * (x - 27.19) - 1.2
    z2 = 2.4 / 21.95 * (x - 56.46) - 1.2
    y = 4.05 / 2.0 * (1.0 + np.tanh(z1)) - 5.7 / 2.0 * (1.0 + np.tanh(z2))
    return ReferencePath._from_samples(x, y)


def load_waypoints_csv(file: str | FilePath, spacing: float = 0.25) -> ReferencePath:
    """Read a waypoint CSV (columns ``x,y`` in metres; a header row is optional; '#' starts a comment).

    Raises
    ------
    PathError
        naming the file, the line number and the offending text for any malformed row, a coordinate
        beyond :data:`MAX_COORDINATE`, a file that is not UTF-8 text (a binary file) or a path beyond
        the limits of :meth:`ReferencePath.from_waypoints`.
    """
    file = FilePath(file)
    if not file.is_file():
        raise PathError(f"waypoint file {str(file)!r} does not exist")
    rows: list[tuple[float, float]] = []
    try:
        with open(file, newline="", encoding="utf-8") as handle:
            for lineno, row in enumerate(csv.reader(handle), start=1):
                rows.extend(_waypoint_row(file, lineno, row))
    except UnicodeDecodeError as exc:
        raise PathError(
            f"{file}: not a text CSV file (byte {exc.object[exc.start]:#04x} at offset {exc.start} is not UTF-8)"
        ) from None
    except csv.Error as exc:
        raise PathError(f"{file}: not a CSV file ({exc})") from None
    except OSError as exc:
        raise PathError(f"waypoint file {str(file)!r}: {exc.strerror or exc}") from None
    if len(rows) < 2:
        raise PathError(f"{file}: need at least 2 waypoints, found {len(rows)}")
    try:
        return ReferencePath.from_waypoints(np.array(rows), spacing=spacing)
    except PathError as exc:
        raise PathError(f"{file}: {exc}") from None


def _waypoint_row(file: FilePath, lineno: int, row: list[str]) -> list[tuple[float, float]]:
    """The waypoint of one CSV row ([] for a blank, comment or header row); PathError if malformed."""
    cells = [c.strip() for c in row]
    if not cells or not any(cells) or cells[0].startswith("#"):
        return []
    if lineno == 1 and not _is_number(cells[0]):
        return []  # header
    if len(cells) < 2:
        raise PathError(f"{file}:{lineno}: expected 2 columns x,y, got {_show(row)}")
    try:
        x, y = float(cells[0]), float(cells[1])
    except ValueError:
        raise PathError(f"{file}:{lineno}: not a number in {_show(row)}") from None
    if not (np.isfinite(x) and np.isfinite(y)):
        raise PathError(f"{file}:{lineno}: non-finite coordinate in {_show(row)}")
    for name, value in (("x", x), ("y", y)):
        if abs(value) > MAX_COORDINATE:
            raise PathError(
                f"{file}:{lineno}: {name}={value:g} m is beyond the bound |x|, |y| <= {MAX_COORDINATE:g} m"
            )
    return [(x, y)]


def _show(row: list[str], limit: int = 60) -> str:
    """``repr`` of a CSV row, shortened to ``limit`` characters (a binary file makes long rows)."""
    text = repr(row)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
