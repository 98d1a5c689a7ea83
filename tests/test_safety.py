"""The safety filter: each rule against a hand-computed projection, the log's round trip, and the
deliberately bad policy on the simulated rig (0 retina contacts with the filter)."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from rcmact_cli.core.errors import ConfigError
from rcmact_cli.policy.safety import (BIT, SafetyConfig, SafetyFilter, limit_rate, read_log,
                                      reason_names, write_log)
from rcmact_cli.sim.controller import rot_x, rot_z
from rcmact_cli.sim.scene import PhantomGeometry

# A port straight above the floor centre, (0, 0, 19.5), with the shaft pointing down: the tool's
# frame is then c = x, w = -y, s = -z at zero roll, and the lowest tool points are the pad
# corners half a pad length (0.2 mm) below the tip, whatever the jaw opening.
G = PhantomGeometry(port_elevation_deg=90.0)
DOWN = rot_x(np.pi)
HZ = 15.0


def guard(q0, transform=(np.eye(3), np.zeros(3)), **limits) -> SafetyFilter:
    R, d = transform
    # the hand values below use a 0.02 mm floor margin, whatever the default
    f = SafetyFilter(SafetyConfig(**{"floor_margin_mm": 0.02, **limits}), G, (R @ G.port + d, R @ DOWN))
    f.reset(transform, np.asarray(q0, float), 0.0)
    return f


def q(x, y, z, theta=0.0, grip=0.0):
    return np.array([x, y, z, theta, grip], dtype=np.float64)


def test_tool_points_by_hand():
    P = G.tool_points(np.array([0.0, 0.0, 1.0]), np.eye(3), 0.1)
    assert P.shape == (17, 3)
    xs = sorted({round(v, 9) for v in P[:16, 0]})
    assert xs == [-0.16, -0.1, 0.1, 0.16]  # h and h + pad thickness either side
    assert sorted({round(v, 9) for v in P[:16, 1]}) == [-0.1, 0.1]  # half the pad width
    assert sorted({round(v, 9) for v in P[:16, 2]}) == [0.8, 1.2]  # half the pad length
    assert np.allclose(P[16], [0.0, 0.0, 1.0 - 0.25 - 0.3])  # shaft end: 0.25 back, one radius down


def test_limit_rate_by_hand():
    z = np.zeros(3)
    # speed: 1 mm in 0.1 s wants 10 mm/s; capped at 2 mm/s (the accel limit is loose)
    p, bits = limit_rate(np.array([1.0, 0, 0]), z, z, 0.1, 2.0, 1000.0)
    assert np.allclose(p, [0.2, 0, 0]) and bits == BIT["speed"]
    # accel: from rest, 1 mm/s^2 allows 0.1 mm/s after 0.1 s: 0.01 mm
    p, bits = limit_rate(np.array([0.05, 0, 0]), z, z, 0.1, 100.0, 1.0)
    assert np.allclose(p, [0.01, 0, 0]) and bits == BIT["accel"]
    # braking: at 1.5 mm/s, 0.1 mm before the goal with 10 mm/s^2: |v| <= sqrt(2 * 10 * 0.1) = 1.414
    p, bits = limit_rate(np.array([0.1]), np.zeros(1), np.array([1.5]), 0.01, 100.0, 10.0)
    assert np.allclose(p, [np.sqrt(2.0) * 0.01]) and bits == BIT["accel"]
    # ...but never slowing by more than a dt: from 2 mm/s at most 0.1 mm/s less
    p, bits = limit_rate(np.array([0.1]), np.zeros(1), np.array([2.0]), 0.01, 100.0, 10.0)
    assert np.allclose(p, [1.9 * 0.01]) and bits == BIT["accel"]
    goal = np.array([0.01, 0.02, 0.0])
    p, bits = limit_rate(goal, z, z, 0.1, 2.0, 10.0)  # inside every limit: the goal itself
    assert bits == 0 and np.array_equal(p, goal)


def test_floor_lifts_the_tip_straight_up_to_the_margin():
    f = guard(q(0, 0, 0.3))
    step = f(q(0.0, 0.0, 0.25), q(0, 0, 0.3), 1 / HZ)
    # lowest point = tip z - 0.2 must be >= 0.02: tip z 0.22 wanted 0.25 is already clear
    assert step.reasons == 0 and np.array_equal(step.sent, q(0.0, 0.0, 0.25))
    f = guard(q(0, 0, 0.3))
    step = f(q(0.0, 0.0, 0.1), q(0, 0, 0.3), 1 / HZ)
    assert reason_names(step.reasons) == ["floor"]
    assert np.allclose(step.sent, q(0.0, 0.0, 0.22), atol=1e-6)
    assert f.clearance(step.sent) == pytest.approx(0.02, abs=1e-6)


def test_the_floor_margin_grows_with_the_age_of_the_transform():
    f = guard(q(0, 0, 0.6), margin_growth_mm_per_sqrt_s=0.1)
    step = f(q(0, 0, 0.6), q(0, 0, 0.6), 4.0)  # 0.02 + 0.1 * sqrt(4) = 0.22: tip at 0.42 is clear
    assert step.reasons == 0
    step = f(q(0, 0, 0.35), q(0, 0, 0.6), 9.0)  # 0.02 + 0.1 * 3 = 0.32: lifted to 0.52
    assert reason_names(step.reasons) == ["floor"] and np.allclose(step.sent, q(0, 0, 0.52), atol=1e-6)
    f.set_transform((np.eye(3), np.zeros(3)), 9.0)  # a fresh estimate: back to 0.02
    step = f(q(0, 0, 0.45), q(0, 0, 0.52), 9.0 + 1 / HZ)
    assert step.reasons == 0


def test_the_zone_is_mapped_with_the_current_transform():
    R, d = rot_z(0.3) @ rot_x(0.02), np.array([1.0, 2.0, 3.0])
    to_robot = lambda p: R @ np.asarray(p, float) + d  # noqa: E731
    f = guard(np.concatenate([to_robot([0, 0, 0.3]), [0, 0]]), (R, d))
    step = f(np.concatenate([to_robot([0.0, 0.0, 0.1]), [0, 0]]), np.concatenate([to_robot([0, 0, 0.3]), [0, 0]]),
             1 / HZ)
    assert reason_names(step.reasons) == ["floor"]
    assert np.allclose(step.sent[:3], to_robot([0.0, 0.0, 0.22]), atol=1e-6)


def test_descent_is_bounded_in_the_slow_zone():
    # from tip z 0.5 (lowest 0.3, inside 0.02 + 0.3) the tip may drop 1.5 mm/s / 15 Hz = 0.1 mm
    f = guard(q(0, 0, 0.5))
    step = f(q(0, 0, 0.3), q(0, 0, 0.5), 1 / HZ)
    assert reason_names(step.reasons) == ["descent"]
    assert np.allclose(step.sent, q(0, 0, 0.4))
    # from above the zone it may come down to the zone's top: tip 0.52 (lowest 0.32)
    f = guard(q(0, 0, 0.75))
    step = f(q(0, 0, 0.5), q(0, 0, 0.75), 1 / HZ)
    assert reason_names(step.reasons) == ["descent"]
    assert np.allclose(step.sent, q(0, 0, 0.52))
    f = guard(q(0, 0, 2.0))
    step = f(q(0, 0, 1.8), q(0, 0, 2.0), 1 / HZ)  # well above: free
    assert step.reasons == 0


def test_speed_and_acceleration_per_channel():
    f = guard(q(0, 0, 5.0))
    step = f(q(1.0, 0, 5.0, 1.0, 1.0), q(0, 0, 5.0), 1 / HZ)
    # x: 15 mm/s wanted, 6 mm/s cap, 60 mm/s^2 * (1/15 s) = 4 mm/s from rest: 4/15 mm
    # theta: 15 rad/s wanted, 2 rad/s cap, reachable from rest in one step (30/15): 2/15 rad
    # gripper: 15 strokes/s wanted, 4/s cap, reachable in one step (60/15): 4/15
    assert np.allclose(step.sent, q(4 / 15, 0, 5.0, 2 / 15, 4 / 15))
    assert set(reason_names(step.reasons)) == {"speed", "accel"}
    step = f(q(1.0, 0, 5.0, 1.0, 1.0), step.sent, 2 / HZ)  # 6 mm/s reached: + 6/15 mm
    assert step.sent[0] == pytest.approx(4 / 15 + 6 / 15)


def test_workspace_joint_limits_and_wall():
    f = guard(q(0, 0, 5.0, 4 * np.pi))
    step = f(q(0, 0, 5.0, 4 * np.pi + 0.05), q(0, 0, 5.0, 4 * np.pi), 1 / HZ)
    assert reason_names(step.reasons) == ["joint_limit"] and step.sent[3] == 4 * np.pi
    # depth below 2 mm from the RCM: out to 2 mm along the shaft (window margin 0.1 mm: 17.7 + 0.2 < 17.9)
    f = guard(q(0, 0, 17.5), wall_margin_mm=0.1)
    step = f(q(0, 0, 18.5), q(0, 0, 17.5), 1 / HZ)
    assert reason_names(step.reasons) == ["joint_limit"] and np.allclose(step.sent, q(0, 0, 17.5))
    # far out toward the wall: pulled along the line to the eye centre until the farthest tool
    # point is wall_margin_mm inside the sphere
    c = G.eye_centre
    out = c + np.array([11.3, 0.0, 0.0])
    f = guard(q(*out))
    goal, bits = f.project_workspace(q(*out))
    assert bits == BIT["wall"]
    r = np.linalg.norm(f.tool_points_c0(goal) - c, axis=1).max()
    assert r == pytest.approx(G.eye_inner_radius - 0.3, abs=1e-6)
    moved = goal[:3] - out
    assert np.allclose(np.cross(moved, c - out), 0, atol=1e-9) and moved @ (c - out) > 0


def test_watchdog_holds_a_stale_policy_and_stops_on_non_finite():
    q0 = q(0.1, 0.0, 5.0, 0.2, 0.3)
    f = guard(q0)
    fresh = f(q(0.12, 0.0, 5.0, 0.2, 0.3), q0, 0.4, chunk_t_s=0.0)  # 0.4 s old: fine
    assert fresh.reasons == 0
    meas = q(0.11, 0.0, 5.0, 0.2, 0.31)
    stale = f(q(0.2, 0.0, 5.0, 0.2, 0.3), meas, 0.6, chunk_t_s=0.0)  # 0.6 s > 0.5 s: hold
    assert reason_names(stale.reasons) == ["stale"] and stale.stop is None
    assert np.allclose(stale.sent, [0.11, 0.0, 5.0, 0.2, 0.3])  # measured pose, last sent gripper
    bad = f(q(np.nan, 0, 5.0), meas, 0.7)
    assert bad.stop.startswith("non_finite") and np.isfinite(bad.sent).all()
    assert bad.reasons & BIT["non_finite"]


def test_rcm_offset_stops_the_trial():
    f = guard(q(0, 0, 5.0))
    f.set_transform((np.eye(3), np.array([0.0, 5.5, 0.0])))  # the port now 5.5 mm from the RCM
    step = f(q(0, 0, 5.0), q(0, 0, 5.0), 1 / HZ)
    assert step.stop.startswith("rcm_offset") and step.reasons & BIT["rcm_offset"]


def test_a_safe_target_passes_bit_for_bit_and_is_not_logged():
    f = guard(q(0.0, 0.0, 3.0))
    target = q(0.1 / 3, -0.02, 2.99, 0.01, 0.05)
    step = f(target, q(0.0, 0.0, 3.0), 1 / HZ)
    assert step.reasons == 0 and np.array_equal(step.sent, target) and not f.log


def test_log_round_trip(tmp_path):
    f = guard(q(0, 0, 0.3))
    f(q(0, 0, 0.1), q(0, 0, 0.3), 1 / HZ)
    f(q(0, 0, np.inf), q(0, 0, 0.3), 2 / HZ)
    with h5py.File(tmp_path / "t.h5", "w") as h:
        write_log(h, f, 1000, stop="non_finite: x")
    with h5py.File(tmp_path / "t.h5") as h:
        log = read_log(h)
        assert read_log(h5py.File(tmp_path / "t.h5")) is not None
    assert list(log["t_ns"]) == [1000 + round(1e9 / HZ), 1000 + round(2e9 / HZ)]
    assert [reason_names(int(m)) for m in log["reason"]] == [["floor"], ["non_finite"]]
    assert np.array_equal(log["commanded"][0], q(0, 0, 0.1)) and np.isinf(log["commanded"][1, 2])
    assert np.allclose(log["sent"][0], q(0, 0, 0.22), atol=1e-6)
    assert log["counts"]["floor"] == 1 and log["n_targets"] == 2 and log["stop"] == "non_finite: x"
    assert log["config"] == dataclasses.asdict(f.config)
    with h5py.File(tmp_path / "none.h5", "w") as h:
        assert read_log(h) is None


@pytest.mark.parametrize("field, value", [("max_speed_mm_s", 0.0), ("floor_margin_mm", -0.1),
                                          ("stale_s", float("nan"))])
def test_bad_limits_are_refused(field, value):
    with pytest.raises(ConfigError, match=field.replace("_", "-")):
        SafetyConfig(**{field: value})


# --- on the simulated rig ---------------------------------------------------------------
@pytest.fixture(scope="module")
def env():
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
    from rcmact_cli.sim.rig import IDEAL

    # the ideal rig (flat retina, 10 um touches): the default floor margin is sized for its
    # start fit; the paper rig's calibration error is larger (docs/results.md, "Safety filter")
    return EyeSimEnv(EnvConfig(render=False, rig=IDEAL))


@pytest.mark.parametrize("bad", ["retina", "noise"])
def test_a_bad_policy_touches_the_retina_without_the_filter_and_never_with_it(env, bad):
    from tests.safety_helpers import scripted_trial

    seeds = range(3)
    off = [scripted_trial(env, s, bad=bad) for s in seeds]
    on = [scripted_trial(env, s, bad=bad, safety=SafetyConfig()) for s in seeds]
    assert all(r["contact_steps"] > 0 for r in off)
    assert [r["contact_steps"] for r in on] == [0, 0, 0]
    # the margin covers the error of the start fit the zones are mapped with
    assert min(r["min_clearance_mm"] for r in on) > 0
    assert all(r["counts"]["floor"] > 0 for r in on)


def test_the_expert_plan_still_succeeds_through_the_filter(env):
    from tests.safety_helpers import scripted_trial

    on = [scripted_trial(env, s, safety=SafetyConfig()) for s in range(3)]
    assert all(r["outcome"]["success"] for r in on) and all(r["contact_steps"] == 0 for r in on)


def test_limits_and_the_switch_come_from_the_runtime_and_a_config_file(tmp_path):
    from rcmact_cli.core.errors import InputError
    from rcmact_cli.stages.rollout import resolve_config

    assert resolve_config(tmp_path).runtime.safety is True  # the rcmact preset filters (docs/policy.md)
    assert resolve_config(tmp_path, runtime="paper").runtime.safety is False  # the paper's does not
    switch, off = tmp_path / "on.toml", tmp_path / "off.toml"
    switch.write_text("[runtime]\nsafety = true\n")
    off.write_text("[runtime]\nsafety = false\n")
    assert resolve_config(tmp_path, switch, runtime="paper").runtime.safety is True
    assert resolve_config(tmp_path, off).runtime.safety is False
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text("[safety_limits]\nfloor_margin_mm = 0.1\n")
    bad.write_text("[safety_limits]\nfloor_margin_mm = -1\n")
    assert resolve_config(tmp_path, good).safety_limits.floor_margin_mm == 0.1
    with pytest.raises(InputError, match="safety_limits.floor_margin_mm"):
        resolve_config(tmp_path, bad)
