"""Rigid Stewart IK against forward kinematics, and the strut-length ↔ ticks mapping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.config import ActuationConfig, GeometryConfig, ServoCalib
from shared.kinematics import (
    StewartGeometry,
    euler_from_rotation,
    hexagon_normals,
    hexagon_vertices,
    lengths_to_ticks,
    rotation,
    ticks_to_lengths,
)


@pytest.fixture
def geo() -> StewartGeometry:
    return StewartGeometry(GeometryConfig())


def test_level_plate_has_nominal_struts(geo):
    assert np.allclose(geo.ik(0.0, 0.0), 0.136, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_ik_fk_round_trip(geo, seed):
    rng = np.random.default_rng(seed)
    roll, pitch, yaw = rng.uniform(-0.15, 0.15, 3)
    xyz = (rng.uniform(-0.005, 0.005), rng.uniform(-0.005, 0.005), geo.height_m + rng.uniform(-0.005, 0.005))
    lengths = geo.ik(roll, pitch, yaw, xyz)
    pose = geo.fk(lengths)
    assert np.allclose(pose[:3], xyz, atol=1e-8)
    assert np.allclose(pose[3:], [roll, pitch, yaw], atol=1e-8)


def test_ik_matches_the_formula(geo):
    # L = ||R·P − B + T|| column by column, written out for one strut
    R = rotation(0.1, -0.05, 0.02)
    T = np.array([0, 0, geo.height_m])
    expected = np.linalg.norm(R @ geo.P[:, 3] - geo.B[:, 3] + T)
    assert geo.ik(0.1, -0.05, 0.02)[3] == pytest.approx(expected)


def test_tilting_lengthens_the_struts_on_the_raised_side(geo):
    lengths = geo.ik(0.0, 0.1)  # positive pitch lowers +x: struts attached at +x get shorter
    top_x = geo.P[0]
    assert np.all(lengths[top_x > 0.03] < 0.136) and np.all(lengths[top_x < -0.03] > 0.136)


def test_euler_round_trip():
    for rpy in [(0.1, -0.2, 0.3), (-0.05, 0.01, -1.0)]:
        assert np.allclose(euler_from_rotation(rotation(*rpy)), rpy)


def test_ticks_mapping_is_linear_extension_and_invertible():
    servos = ActuationConfig().servos
    lengths = np.array([0.136, 0.1483, 0.136 - 0.0123, 0.14, 0.13, 0.136])
    ticks = lengths_to_ticks(lengths, servos)
    assert ticks[0] == servos[0].neutral_ticks
    # one radian of servo rotation is 12.3 mm of extension: 4096/2π ticks, sign from the mounting direction
    assert ticks[1] - servos[1].neutral_ticks == pytest.approx(servos[1].direction * 4096 / (2 * math.pi), abs=1)
    assert ticks[2] - servos[2].neutral_ticks == pytest.approx(-servos[2].direction * 4096 / (2 * math.pi), abs=1)
    assert np.allclose(ticks_to_lengths(ticks, servos), lengths, atol=0.0123 * 2 * math.pi / 4096)


def test_worn_hsa_needs_more_rotation_per_millimetre_less():
    new = (ServoCalib(),) * 6
    worn = (ServoCalib(nominal_len_m=0.124, ext_rate_m_per_rad=0.0138),) * 6
    assert lengths_to_ticks(np.full(6, 0.146), new)[0] - 2048 > lengths_to_ticks(np.full(6, 0.134), worn)[0] - 2048


def test_hexagon_has_24cm_sides_and_outward_normals():
    v = hexagon_vertices(0.24)
    sides = np.linalg.norm(np.roll(v, -1, axis=0) - v, axis=1)
    assert np.allclose(sides, 0.24)
    mids = (np.roll(v, -1, axis=0) + v) / 2
    n = hexagon_normals()
    assert np.allclose(np.sum(mids * n, axis=1), 0.24 * math.sqrt(3) / 2)
