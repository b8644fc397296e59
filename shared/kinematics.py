"""Rigid Stewart-platform kinematics and the strut-length ↔ servo-ticks mapping.

The paper controls the soft platform through the inverse kinematics of a rigid
Stewart platform, L = ‖R·P − B + T‖ (one column per strut), then maps each
strut length to a servo angle by a linear extension assumption
L = nominal + rate·angle (Table I). Angles are roll φ about x, pitch θ about y,
yaw ψ about z, composed R = Rz(ψ)·Ry(θ)·Rx(φ).
"""

from __future__ import annotations

import math

import numpy as np

from shared.config import GeometryConfig, ServoCalib

G_MPS2 = 9.81  # standard gravity, m/s² (one definition for the sim's puck and the PID baseline)
TICKS_PER_REV = 4096
RAD_PER_TICK = 2 * math.pi / TICKS_PER_REV


def rotation(roll: float, pitch: float, yaw: float = 0.0) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def euler_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of ``rotation``: (roll, pitch, yaw)."""
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


class StewartGeometry:
    """Attachment points and neutral height of the rigid model.

    Base pairs are centred at 0°, 120°, 240° (±base half angle); top pairs at
    60°, 180°, 300° (±top half angle). Strut 2k joins the base point at
    c_k − β to the top point at c_k − 60° + τ; strut 2k+1 joins c_k + β to
    c_k + 60° − τ: the usual zig-zag. Strut i is driven by servo i+1.
    """

    def __init__(self, geo: GeometryConfig, nominal_len_m: float | np.ndarray = 0.136):
        b, t = geo.base_half_angle_rad, geo.top_half_angle_rad
        base_ang, top_ang = [], []
        for k in range(3):
            c = 2 * math.pi * k / 3
            base_ang += [c - b, c + b]
            top_ang += [c - math.pi / 3 + t, c + math.pi / 3 - t]
        self.B = np.array([[geo.base_radius_m * math.cos(a), geo.base_radius_m * math.sin(a), 0.0] for a in base_ang]).T
        self.P = np.array([[geo.top_radius_m * math.cos(a), geo.top_radius_m * math.sin(a), 0.0] for a in top_ang]).T
        # neutral height: level plate, strut lengths equal to the nominal (mean over struts)
        horiz = np.linalg.norm(self.P[:2] - self.B[:2], axis=0)
        L0 = float(np.mean(nominal_len_m))
        if np.any(horiz >= L0):
            raise ValueError("geometry: nominal strut length shorter than the horizontal attachment offset")
        self.height_m = float(np.mean(np.sqrt(L0**2 - horiz**2)))
        self._B_minus_h = self.B - np.array([[0.0], [0.0], [self.height_m]])

    def ik(self, roll: float, pitch: float, yaw: float = 0.0, xyz: tuple[float, float, float] | None = None) -> np.ndarray:
        """Strut lengths (6,) for a plate pose; translation defaults to the neutral height."""
        if xyz is None:
            legs = rotation(roll, pitch, yaw) @ self.P
            legs -= self._B_minus_h
        else:
            legs = rotation(roll, pitch, yaw) @ self.P - self.B + np.asarray(xyz, float)[:, None]
        return np.sqrt(np.einsum("ij,ij->j", legs, legs))

    def fk(
        self,
        lengths: np.ndarray,
        guess: np.ndarray | None = None,
        tol: float = 1e-10,
        max_iter: int = 50,
    ) -> np.ndarray:
        """Pose [x, y, z, roll, pitch, yaw] whose IK gives ``lengths`` (Newton, numeric Jacobian)."""
        q = np.array([0, 0, self.height_m, 0, 0, 0], float) if guess is None else np.array(guess, float)
        lengths = np.asarray(lengths, float)
        h = 1e-7
        for _ in range(max_iter):
            f = self.ik(q[3], q[4], q[5], q[:3]) - lengths
            if np.max(np.abs(f)) < tol:
                return q
            J = np.empty((6, 6))
            for j in range(6):
                dq = q.copy()
                dq[j] += h
                J[:, j] = (self.ik(dq[3], dq[4], dq[5], dq[:3]) - lengths - f) / h
            q = q - np.linalg.lstsq(J, f, rcond=None)[0]
        raise RuntimeError("forward kinematics did not converge (singular or unreachable lengths)")

    def tilt_jacobian(self) -> np.ndarray:
        """d(lengths)/d(roll, pitch) at level: (6, 2), for fast linearised maps."""
        h = 1e-6
        L0 = self.ik(0, 0)
        return np.stack([(self.ik(h, 0) - L0) / h, (self.ik(0, h) - L0) / h], axis=1)


def neutral_plate_height_m(geometry: GeometryConfig, servos: tuple[ServoCalib, ...]) -> float:
    """Height of the level plate's centre above the base from the rigid model (nominal strut lengths)."""
    return StewartGeometry(geometry, np.array([s.nominal_len_m for s in servos])).height_m


def lengths_to_angles(lengths_m: np.ndarray, servos: tuple[ServoCalib, ...]) -> np.ndarray:
    """Servo angles (rad from neutral, in each servo's own sense) for strut lengths."""
    nom = np.array([s.nominal_len_m for s in servos])
    rate = np.array([s.ext_rate_m_per_rad for s in servos])
    sign = np.array([s.direction for s in servos])
    return sign * (np.asarray(lengths_m) - nom) / rate


def angles_to_lengths(angles_rad: np.ndarray, servos: tuple[ServoCalib, ...]) -> np.ndarray:
    nom = np.array([s.nominal_len_m for s in servos])
    rate = np.array([s.ext_rate_m_per_rad for s in servos])
    sign = np.array([s.direction for s in servos])
    return nom + rate * sign * np.asarray(angles_rad)


def angles_to_ticks(angles_rad: np.ndarray, servos: tuple[ServoCalib, ...]) -> np.ndarray:
    neutral = np.array([s.neutral_ticks for s in servos])
    return neutral + np.rint(np.asarray(angles_rad) / RAD_PER_TICK).astype(np.int64)


def ticks_to_angles(ticks: np.ndarray, servos: tuple[ServoCalib, ...]) -> np.ndarray:
    neutral = np.array([s.neutral_ticks for s in servos])
    return (np.asarray(ticks) - neutral) * RAD_PER_TICK


def lengths_to_ticks(lengths_m: np.ndarray, servos: tuple[ServoCalib, ...]) -> np.ndarray:
    return angles_to_ticks(lengths_to_angles(lengths_m, servos), servos)


def ticks_to_lengths(ticks: np.ndarray, servos: tuple[ServoCalib, ...]) -> np.ndarray:
    return angles_to_lengths(ticks_to_angles(ticks, servos), servos)


def hexagon_vertices(side_m: float) -> np.ndarray:
    """(6, 2) corners of the regular hexagonal plate; flats at top and bottom (corners on ±x)."""
    a = np.arange(6) * math.pi / 3
    return side_m * np.stack([np.cos(a), np.sin(a)], axis=1)


def hexagon_normals() -> np.ndarray:
    """(6, 2) outward unit normals of the hexagon's sides (at 30° + k·60°)."""
    a = math.pi / 6 + np.arange(6) * math.pi / 3
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def hexagon_apothem(side_m: float) -> float:
    return side_m * math.sqrt(3) / 2
