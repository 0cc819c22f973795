"""Reference trajectories: analytic values, derivatives against finite differences, registry errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.errors import SettingsError
from controller.trajectories import DEFAULT_START_POSE, TRAJECTORIES, make_trajectory

PARAMS = {
    "circle": {},
    "concentric": {},
    "line": {"heading": 0.7, "speed": 0.4, "x0": 1.0},
    "figure8": {},
    "waypoints": {"points": [[0, 0], [2, 0], [2, 1]], "speed": 0.5, "loop": True},
}


def test_registry_has_the_five_names():
    assert set(TRAJECTORIES) == {"circle", "concentric", "line", "figure8", "waypoints"}


@pytest.mark.parametrize("name", sorted(PARAMS))
def test_derivatives_match_finite_differences(name):
    traj = make_trajectory(name, PARAMS[name])
    h = 1e-5
    # avoid the concentric jumps (multiples of 40 s) and waypoint corners
    for t in (0.3, 3.7, 12.9, 33.3, 61.1):
        p, dp, ddp = traj.sample(t)
        pp, dpp, _ = traj.sample(t + h)
        pm, dpm, _ = traj.sample(t - h)
        assert all(a.shape == (2,) for a in (p, dp, ddp))
        np.testing.assert_allclose(dp, (pp - pm) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(ddp, (dpp - dpm) / (2 * h), atol=1e-5)


def test_circle_defaults_and_start_pose():
    traj = make_trajectory("circle", {})
    p, dp, ddp = traj.sample(0.0)
    np.testing.assert_allclose(p, [2.0, 0.0])
    np.testing.assert_allclose(dp, [0.0, 0.3])  # 2 m x 0.15 rad/s, counter-clockwise
    np.testing.assert_allclose(ddp, [-2.0 * 0.15**2, 0.0])
    p, _, _ = traj.sample(2 * math.pi / 0.15)
    np.testing.assert_allclose(p, [2.0, 0.0], atol=1e-12)
    x, y, psi = DEFAULT_START_POSE
    assert (x, y) == (2.2, -0.2) and psi == math.pi / 2  # heading +y, along dp(0)


def test_concentric_jumps_radially_every_40_s():
    traj = make_trajectory("concentric", {})
    before, _, _ = traj.sample(40.0 - 1e-9)
    after, dp_after, _ = traj.sample(40.0)
    assert math.hypot(*before) == pytest.approx(2.0)
    assert math.hypot(*after) == pytest.approx(1.0)
    # polar angle continuous: 40 s x 0.15 rad/s = 6 rad
    assert math.atan2(after[1], after[0]) == pytest.approx(math.atan2(math.sin(6.0), math.cos(6.0)))
    assert math.hypot(*dp_after) == pytest.approx(0.3)  # 1 m x 0.3 rad/s
    p80, _, _ = traj.sample(80.0)
    assert math.hypot(*p80) == pytest.approx(2.0)
    assert math.atan2(p80[1], p80[0]) == pytest.approx(math.atan2(math.sin(18.0), math.cos(18.0)))


def test_waypoints_path_and_hold():
    traj = make_trajectory("waypoints", {"points": [[0, 0], [2, 0], [2, 1]], "speed": 0.5})
    np.testing.assert_allclose(traj.sample(2.0)[0], [1.0, 0.0])
    np.testing.assert_allclose(traj.sample(5.0)[0], [2.0, 0.5])
    np.testing.assert_allclose(traj.sample(5.0)[1], [0.0, 0.5])
    p, dp, _ = traj.sample(100.0)
    np.testing.assert_allclose(p, [2.0, 1.0])
    np.testing.assert_allclose(dp, [0.0, 0.0])
    loop = make_trajectory("waypoints", {"points": [[0, 0], [2, 0], [2, 1]], "speed": 0.5, "loop": True})
    total = 2 + 1 + math.sqrt(5)
    np.testing.assert_allclose(loop.sample(2.0 + total / 0.5)[0], [1.0, 0.0], atol=1e-9)


def test_figure8_crosses_its_centre():
    traj = make_trajectory("figure8", {"center_x": 1.0})
    for t in (0.0, math.pi / 0.1):
        np.testing.assert_allclose(traj.sample(t)[0], [1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("name,params,key", [
    ("spiral", {}, "trajectory"),
    ("circle", {"radius": -1.0}, "radius"),
    ("circle", {"radius": float("inf")}, "radius"),
    ("circle", {"radios": 2.0}, "radios"),
    ("circle", {"omega": "fast"}, "omega"),
    ("waypoints", {"points": [[0, 0]]}, "points"),
    ("waypoints", {"points": [[0, 0], [0, 0]]}, "points"),
    ("waypoints", {"points": [[0, 0], [1]]}, "points"),
    ("concentric", {"switch_period": 0.0}, "switch_period"),
])
def test_bad_names_and_params_raise_naming_them(name, params, key):
    with pytest.raises(SettingsError) as ei:
        make_trajectory(name, params)
    assert ei.value.key == key
    assert repr(key) in str(ei.value)


# --- the float path of the control step (sample_xy) against the arrays and numpy's formula
@pytest.mark.parametrize("name", sorted(PARAMS))
def test_sample_xy_is_sample_as_floats_bit_for_bit(name):
    traj = make_trajectory(name, PARAMS[name])
    rnd = np.random.default_rng(3)
    for t in np.concatenate(([0.0, -1.0, 40.0, 1e4], rnd.uniform(-5, 200, 300))):
        arrays, pairs = traj.sample(float(t)), traj.sample_xy(float(t))
        for a, p in zip(arrays, pairs):
            assert isinstance(a, np.ndarray) and a.shape == (2,)
            assert all(type(x) is float for x in p)
            assert a[0] == p[0] and a[1] == p[1]


def test_circle_pairs_against_the_numpy_formula():
    s = {"center_x": 0.4, "center_y": -1.2, "radius": 1.7, "omega": -0.23, "phase": 0.9}
    traj = make_trajectory("circle", s)
    c, R, w = np.array([s["center_x"], s["center_y"]]), s["radius"], s["omega"]
    for t in np.random.default_rng(4).uniform(0, 500, 500):
        th = w * t + s["phase"]
        u = np.array([np.cos(th), np.sin(th)])
        want = (c + R * u, R * w * np.array([-u[1], u[0]]), -R * w**2 * u)
        for got, ref in zip(traj.sample_xy(float(t)), want):
            np.testing.assert_allclose(got, ref, rtol=1e-15, atol=1e-15 * (abs(R) + 1))


def test_a_trajectory_with_only_sample_feeds_the_controller_the_same():
    from controller import make_controller
    from controller.trajectories import Trajectory

    class ArraysOnly(Trajectory):  # a user's trajectory written against the array interface
        def __init__(self, inner):
            self.inner = inner

        def sample(self, t):
            return self.inner.sample(t)

    ref = make_trajectory("figure8", {})
    a = make_controller("fo-sta-ac", {}, ref, 0.01)
    b = make_controller("fo-sta-ac", {}, ArraysOnly(ref), 0.01)
    for k in range(300):
        pose, vel = (0.1 * math.sin(k / 30), 0.05 * k / 300, 0.3), (0.2, 0.05)
        assert a.step(k * 0.01, pose, vel) == b.step(k * 0.01, pose, vel)
    assert a.state() == b.state()
