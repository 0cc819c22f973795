"""Reference trajectories for the point x = (x, y) a0 ahead of the axle.

Each trajectory is an object with ``sample(t) -> (p, dp, ddp)``, position,
velocity and acceleration as 2-arrays, built from validated parameters by
:func:`make_trajectory`. A new trajectory is one class with a ``schema`` and
a ``@register``; nothing else changes.

The control step reads ``sample_xy(t)``: the same numbers as plain float pairs
(a 2-array costs ~10x its two floats to build and read). The built-in
trajectories compute the pairs and ``sample`` wraps them in arrays; a
trajectory that only defines ``sample`` gets ``sample_xy`` from it.

Sizes are not given by the paper; the defaults are the project's
(docs/model.md, section 6): a circle of radius 2 m at 0.15 rad/s about the
origin, started from (2.2, -0.2) heading +y (:data:`DEFAULT_START_POSE`).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, Mapping

import numpy as np

from .errors import SettingsError
from .settings import POINTS, Param, Schema, Settings

#: (x, y, psi) start pose of the circle scenarios: 0.28 m off the reference, heading +y.
DEFAULT_START_POSE = (2.2, -0.2, math.pi / 2)

Sample = tuple[np.ndarray, np.ndarray, np.ndarray]
Pair = tuple[float, float]
PairSample = tuple[Pair, Pair, Pair]


class Trajectory(ABC):
    name: str = ""
    schema: Schema

    def __init__(self, settings: Settings):
        self.settings = settings

    def sample(self, t: float) -> Sample:
        """(p, dp/dt, d^2p/dt^2) at time t, each a 2-array."""
        p, dp, ddp = self.sample_xy(t)
        return np.array(p), np.array(dp), np.array(ddp)

    def sample_xy(self, t: float) -> PairSample:
        """What ``sample`` gives, as (x, y) pairs of Python floats."""
        if type(self).sample is Trajectory.sample:
            raise NotImplementedError(f"{type(self).__name__} defines neither sample nor sample_xy")
        p, dp, ddp = self.sample(t)
        return (float(p[0]), float(p[1])), (float(dp[0]), float(dp[1])), (float(ddp[0]), float(ddp[1]))


TRAJECTORIES: dict[str, type[Trajectory]] = {}


def register(cls: type[Trajectory]) -> type[Trajectory]:
    TRAJECTORIES[cls.name] = cls
    return cls


def make_trajectory(name: str, params: Mapping[str, Any] | None = None) -> Trajectory:
    """The trajectory registered as ``name`` with ``params`` (missing ones default)."""
    try:
        cls = TRAJECTORIES[name]
    except (KeyError, TypeError):
        raise SettingsError("trajectory", name, f"unknown trajectory; known: {', '.join(TRAJECTORIES)}") from None
    return cls(cls.schema.parse(params))


def _circle(cx: float, cy: float, radius: float, theta: float, omega: float) -> PairSample:
    c, s = math.cos(theta), math.sin(theta)
    return ((cx + radius * c, cy + radius * s),
            (-radius * omega * s, radius * omega * c),
            (-radius * omega**2 * c, -radius * omega**2 * s))


_CENTER = (Param("center_x", float, 0.0, "centre x", "m"), Param("center_y", float, 0.0, "centre y", "m"))


@register
class Circle(Trajectory):
    """p = c + R (cos(w t + phase), sin(w t + phase)); counter-clockwise for w > 0."""

    name = "circle"
    schema = Schema("circle", _CENTER + (
        Param("radius", float, 2.0, "radius", "m", lo=0.0, lo_open=True),
        Param("omega", float, 0.15, "angular rate about the centre (sign = direction)", "rad/s"),
        Param("phase", float, 0.0, "angle at t = 0", "rad"),
    ))

    def sample_xy(self, t: float) -> PairSample:
        s = self.settings
        return _circle(s.center_x, s.center_y, s.radius, s.omega * t + s.phase, s.omega)


@register
class Concentric(Trajectory):
    """Concentric circles (study 6.1): the radius jumps every ``switch_period`` s.

    Segment k (k = floor(t / switch_period)) uses radii[k % 2] and omegas[k % 2];
    the polar angle is continuous (integral of the segment rates), so each
    switch is a purely radial jump of the reference. Default: 2 m at 0.15 rad/s
    first (so the circle scenarios' start pose fits), then 1 m at 0.3 rad/s;
    both are 0.3 m/s along the path. dp and ddp are those of the current
    circle (the jump's impulse is not represented).
    """

    name = "concentric"
    schema = Schema("concentric", _CENTER + (
        Param("radius_a", float, 2.0, "radius of the first (even) segments", "m", lo=0.0, lo_open=True),
        Param("omega_a", float, 0.15, "rate of the first segments", "rad/s"),
        Param("radius_b", float, 1.0, "radius of the second (odd) segments", "m", lo=0.0, lo_open=True),
        Param("omega_b", float, 0.3, "rate of the second segments", "rad/s"),
        Param("switch_period", float, 40.0, "time between jumps", "s", lo=0.0, lo_open=True),
        Param("phase", float, 0.0, "angle at t = 0", "rad"),
    ))

    def sample_xy(self, t: float) -> PairSample:
        s = self.settings
        T = s.switch_period
        k = math.floor(t / T) if t > 0 else 0
        n_a = (k + 1) // 2  # completed segments of each kind before segment k
        n_b = k // 2
        theta = s.phase + T * (n_a * s.omega_a + n_b * s.omega_b)
        tk = t - k * T
        radius, omega = (s.radius_a, s.omega_a) if k % 2 == 0 else (s.radius_b, s.omega_b)
        return _circle(s.center_x, s.center_y, radius, theta + omega * tk, omega)


@register
class Line(Trajectory):
    """Straight line from (x0, y0) at constant speed along ``heading``."""

    name = "line"
    schema = Schema("line", (
        Param("x0", float, 0.0, "start x", "m"),
        Param("y0", float, 0.0, "start y", "m"),
        Param("heading", float, 0.0, "direction of travel (counter-clockwise from +x)", "rad"),
        Param("speed", float, 0.3, "speed along the line", "m/s", lo=0.0),
    ))

    def sample_xy(self, t: float) -> PairSample:
        s = self.settings
        ux, uy = math.cos(s.heading), math.sin(s.heading)
        return ((s.x0 + s.speed * t * ux, s.y0 + s.speed * t * uy),
                (s.speed * ux, s.speed * uy), (0.0, 0.0))


@register
class Figure8(Trajectory):
    """Lemniscate of Gerono: p = c + (A sin(w t), (B/2) sin(2 w t)); crosses itself at c."""

    name = "figure8"
    schema = Schema("figure8", _CENTER + (
        Param("amplitude_x", float, 2.0, "half width A", "m", lo=0.0, lo_open=True),
        Param("amplitude_y", float, 2.0, "B; half height is B/2", "m", lo=0.0, lo_open=True),
        Param("omega", float, 0.1, "rate (one loop of the 8 takes 2 pi / omega)", "rad/s"),
    ))

    def sample_xy(self, t: float) -> PairSample:
        s = self.settings
        w, A, B = s.omega, s.amplitude_x, s.amplitude_y
        a1, a2 = w * t, 2.0 * w * t
        return ((s.center_x + A * math.sin(a1), s.center_y + 0.5 * B * math.sin(a2)),
                (A * w * math.cos(a1), B * w * math.cos(a2)),
                (-A * w * w * math.sin(a1), -2.0 * B * w * w * math.sin(a2)))


@register
class Waypoints(Trajectory):
    """Piecewise-linear path through ``points`` at constant ``speed``.

    Before t = 0 and after the last point the reference holds still (dp = 0),
    unless ``loop`` is true, in which case the path closes back to the first
    point and repeats. ddp is zero (corners are velocity jumps).
    """

    name = "waypoints"
    schema = Schema("waypoints", (
        Param("points", POINTS, ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)),
              "the [x, y] points, in order", "m"),
        Param("speed", float, 0.3, "speed along the path", "m/s", lo=0.0, lo_open=True),
        Param("loop", bool, False, "close the path and repeat"),
    ))

    def __init__(self, settings: Settings):
        super().__init__(settings)
        pts = list(settings.points)
        if settings.loop:
            pts.append(pts[0])
        self._pts = pts
        lengths = [math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts, pts[1:])]
        if any(seg == 0.0 for seg in lengths):
            i = lengths.index(0.0)
            raise SettingsError("points", settings.points, f"points {i} and {i + 1} coincide")
        self._lengths = lengths
        self._cum = [0.0]
        for seg in lengths:
            self._cum.append(self._cum[-1] + seg)
        self.length = self._cum[-1]

    def sample_xy(self, t: float) -> PairSample:
        s = self.settings
        dist = s.speed * max(t, 0.0)
        moving = t >= 0.0
        if s.loop:
            dist = math.fmod(dist, self.length)
        elif dist >= self.length:
            last = self._pts[-1]
            return (float(last[0]), float(last[1])), (0.0, 0.0), (0.0, 0.0)
        i = 0
        while i < len(self._lengths) - 1 and dist >= self._cum[i + 1]:
            i += 1
        a, b = self._pts[i], self._pts[i + 1]
        frac = (dist - self._cum[i]) / self._lengths[i]
        ux, uy = (b[0] - a[0]) / self._lengths[i], (b[1] - a[1]) / self._lengths[i]
        v = s.speed if moving else 0.0
        return ((a[0] + frac * (b[0] - a[0]), a[1] + frac * (b[1] - a[1])),
                (v * ux, v * uy), (0.0, 0.0))
