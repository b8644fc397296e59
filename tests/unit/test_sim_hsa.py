"""The soft struts' behaviour as the plate shows it: stroke, hysteresis, creep, pose, load, wear, faults, the puck."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.bench_plant import loop_width
from services.actuation.chain import CommandChain
from services.sim import hsa
from services.sim.physics import Rig
from shared.config import load_config, replace


@pytest.fixture
def cfg():
    # the nominal plant, and a puck that stays put: its weight would tilt the soft plate as it slides
    return replace(
        load_config("center"), **{"sim.plant": "nominal", "sim.puck.mu_static": 1.0, "sim.puck.mu_kinetic": 1.0}
    )


def _rig(cfg, seed=0):
    return Rig(cfg, np.random.default_rng(seed))


def _chain(cfg):
    return CommandChain(cfg.actuation, cfg.geometry, smoothing=0.0)


def _hold(rig, ticks, seconds, dt=0.05):
    rig.set_goal_ticks(ticks)
    for _ in range(int(round(seconds / dt))):
        rig.step(dt)
    return rig.truth().plate_rpy_rad[:2].copy()


def _gains(cfg, prepare=None, tilt=0.06):
    """Achieved / commanded tilt for +roll, -roll, +pitch, -pitch, each on a fresh rig."""
    out = []
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        rig, chain = _rig(cfg), _chain(cfg)
        if prepare is not None:
            prepare(rig, chain)
        base = _hold(rig, chain.level_ticks(), 3.0)
        cmd = [0.0, 0.0]
        cmd[axis] = sign * tilt
        out.append((_hold(rig, chain.tilt_to_ticks(*cmd), 3.0)[axis] - base[axis]) / (sign * tilt))
    return np.array(out)


def _asymmetry(g):
    return max(abs(g[0] - g[1]) / (0.5 * (g[0] + g[1])), abs(g[2] - g[3]) / (0.5 * (g[2] + g[3])))


def _loop_width(rig, chain, period=8.0):
    return loop_width(rig, chain, period=period, dt=0.05)


def test_extension_per_radian_falls_toward_the_ends_of_travel():
    theta = np.linspace(-3.5, 4.5, 801)
    ext = hsa.stroke(theta, 0.0123, 4.5, 3.5)
    slope = np.gradient(ext, theta)
    assert np.all(np.diff(ext) >= 0)  # monotone: a monotone servo path is a monotone strut path
    assert slope[np.argmin(np.abs(theta))] == pytest.approx(0.0123, rel=1e-3)  # Table I near neutral
    assert slope[np.argmin(np.abs(theta - 4.0))] < 0.3 * 0.0123  # flattening at the end of extension
    assert slope[np.argmin(np.abs(theta + 3.0))] < 0.3 * 0.0123  # and of contraction


def test_the_simulators_play_mix_is_the_sum_of_the_play_operators():
    rng = np.random.default_rng(4)
    radii = hsa.PLAY_FRACS[:, None] * rng.uniform(0.5e-3, 1.5e-3, 6)
    x_prev, y0 = rng.normal(0, 1e-3, 6), rng.normal(0, 5e-4, (3, 6))
    # monotone per column, rising or falling, some far enough to engage the plays and some not
    x = x_prev + np.cumsum(rng.uniform(0, 3e-5, (50, 6)), axis=0) * np.array([1, -1, 1, -1, 0.01, -0.01])
    y = hsa.play(x, x_prev, y0, radii)
    want = (1.0 - 3.0 * hsa.PLAY_W) * x + hsa.PLAY_W * (y[:, 0] + y[:, 1] + y[:, 2])
    for r in (radii, np.broadcast_to(radii[:, None, :], (3, 50, 6)).copy()):
        got, y_end = hsa.play_mix(x, x_prev, y0, r, hsa.PLAY_W)
        assert np.array_equal(got, want) and np.array_equal(y_end, y[-1])


def test_intact_struts_draw_a_rate_independent_hysteresis_loop(cfg):
    chain = _chain(cfg)
    no_creep = replace(cfg, **{"sim.strut.creep_frac": 0.0})
    slow = _loop_width(_rig(no_creep), chain, period=32.0)
    fast = _loop_width(_rig(no_creep), chain, period=8.0)
    assert slow > math.radians(0.2)  # a loop a camera sees
    assert slow == pytest.approx(fast, rel=0.1)  # the same at four times the speed: not a lag
    flat = replace(no_creep, **{"sim.strut.hysteresis_m": 0.0})
    assert abs(_loop_width(_rig(flat), chain, period=32.0)) < 0.05 * slow


def test_creep_lets_part_of_a_step_arrive_over_seconds(cfg):
    chain = _chain(cfg)

    def drift(c):
        rig = _rig(c)
        _hold(rig, chain.level_ticks(), 1.0)
        early = _hold(rig, chain.tilt_to_ticks(0.0, 0.06), 0.5)[1]
        late = _hold(rig, chain.tilt_to_ticks(0.0, 0.06), 6.0)[1]
        return late - early

    assert drift(cfg) > 0.05 * 0.06 * 0.5  # still moving the same way seconds after the step
    assert abs(drift(replace(cfg, **{"sim.strut.creep_frac": 0.0}))) < 0.1 * drift(cfg)


def test_the_rigid_ik_residual_changes_with_pose_and_load(cfg):
    memoryless = replace(cfg, **{"sim.strut.hysteresis_m": 0.0, "sim.strut.creep_frac": 0.0})
    small, large = _gains(memoryless, tilt=0.03)[2], _gains(memoryless, tilt=0.12)[2]
    assert small > 1.02 * large  # the struts bend harder, and reach their ends, at large tilt
    chain = _chain(cfg)
    pitch = []
    for x in (0.1, -0.1):
        rig = _rig(cfg)
        rig.place_puck((x, 0.0))
        pitch.append(_hold(rig, chain.level_ticks(), 1.0)[1])
    assert pitch[0] > pitch[1]  # the soft plate sinks toward the puck (positive pitch lowers +x)


def test_wear_accumulates_with_servo_travel_faster_with_the_time_scale(cfg):
    chain = _chain(cfg)

    def wear_after(c, moves):
        rig = _rig(c)
        for k in range(moves):
            _hold(rig, chain.tilt_to_ticks(0.0, 0.1 if k % 2 == 0 else -0.1), 0.5)
        return rig.truth().wear

    fast = replace(cfg, **{"sim.strut.wear_time_scale": 20000.0})
    assert wear_after(fast, 0) == 0.0  # a rig at rest does not age
    w4, w8 = wear_after(fast, 4), wear_after(fast, 8)
    assert 0 < w4 < w8 < 1 and w8 == pytest.approx(2 * w4, rel=0.25)  # in proportion to travel
    assert wear_after(cfg, 8) < 0.01 * w8  # real time: hours of use, not seconds
    assert wear_after(replace(cfg, **{"sim.strut.wear_time_scale": 0.0}), 8) == 0.0


def test_cut_struts_lower_the_tilt_gain_and_make_plus_and_minus_differ(cfg):
    intact = _gains(cfg)
    cut = _gains(cfg, lambda rig, chain: rig.inject("cut"))
    assert np.all(cut < 0.97 * intact)  # every direction loses gain
    assert _asymmetry(cut) > 3 * _asymmetry(intact) and _asymmetry(cut) > 0.02  # and + no longer mirrors -


def test_further_extension_of_buckled_struts_barely_moves_the_plate(cfg):
    cfg = replace(cfg, **{"sim.strut.snap_rate_hz": 0.0})  # the buckled struts' own wandering aside
    chain = _chain(cfg)

    def effect(buckle):
        rig = _rig(cfg)
        if buckle:
            chain.set_buckle(cfg.actuation.buckle_servo_ids)
        ticks = chain.level_ticks()
        base = _hold(rig, ticks, 8.0)  # long enough for the buckle's creep to have arrived
        assert rig.truth().buckled[0] == buckle
        more = ticks.copy()
        more[0] += 400  # servo 1, buckled when the fault is on
        return np.abs(_hold(rig, more, 2.0) - base).max()

    intact = effect(False)
    buckled = effect(True)
    chain.clear_offsets()
    assert buckled < 0.2 * intact


def test_buckling_widens_the_hysteresis_loop_and_a_retraction_clears_it(cfg):
    cfg = replace(cfg, **{"sim.strut.snap_rate_hz": 0.0})  # no snap-through: the loop alone
    chain = _chain(cfg)
    rig = _rig(cfg)
    level0 = _hold(rig, chain.level_ticks(), 3.0)
    intact = _loop_width(rig, chain)
    chain.set_buckle(cfg.actuation.buckle_servo_ids)
    _hold(rig, chain.level_ticks(), 3.0)
    assert rig.truth().buckled[[0, 2, 4]].all()
    buckled = _loop_width(rig, chain)
    assert buckled > 1.2 * intact
    chain.clear_offsets()  # retract the buckled struts
    level1 = _hold(rig, chain.level_ticks(), 3.0)
    assert not rig.truth().buckled.any()
    assert _loop_width(rig, chain) == pytest.approx(intact, rel=0.1)
    assert np.abs(level1 - level0).max() < 0.3 * buckled  # what is left is the intact loop's memory


def test_buckled_struts_snap_through_more_often_under_load(cfg):
    chain = _chain(cfg)

    def snaps(snap_load_n):
        rig = _rig(replace(cfg, **{"sim.strut.snap_load_n": snap_load_n}))
        chain.set_buckle(cfg.actuation.buckle_servo_ids)
        _hold(rig, chain.level_ticks(), 60.0, dt=0.2)
        chain.clear_offsets()
        return rig.snaps

    # the same struts and loads; a smaller load scale makes the same load count for more
    assert snaps(1.0) > snaps(1e6) + 3


def test_the_plates_ringing_shakes_the_puck_out_of_the_dead_zone(cfg):
    cfg = replace(load_config("center"), **{"sim.plant": "nominal"})
    chain = _chain(cfg)
    mu = cfg.sim.puck.mu_static

    def moved(com_height_m):
        rig = _rig(replace(cfg, **{"sim.puck.com_height_m": com_height_m}))
        # find the commanded pitch that holds the plate at 85 % of the dead zone's edge (tan tilt = μs)
        cmd = 0.85 * mu / cfg.sim.strut.tilt_gain
        for _ in range(3):
            got = _hold(rig, chain.tilt_to_ticks(0.0, cmd), 3.0)[1] - cfg.sim.strut.tilt_offset_rad[1]
            cmd *= 0.85 * mu / got
        _hold(rig, chain.tilt_to_ticks(0.0, cmd), 3.0)
        rig.place_puck((0.0, 0.0))
        for k in range(10):  # quick small roll steps ring the plate; its mean tilt stays put
            _hold(rig, chain.tilt_to_ticks(0.008 if k % 2 == 0 else -0.008, cmd), 0.2, dt=0.01)
        return float(np.hypot(*rig.truth().puck_xy_m))

    assert moved(0.006) > 0.001  # the plate's angular acceleration pushes the puck's raised centre loose
    assert moved(0.0) < 0.0002  # a puck centred in the pivot plane feels only the tilt: it stays
