"""The puck on the plate: rolling/sliding with static and kinetic friction, and the hexagonal walls.

Pure, allocation-free scalar code: the simulator calls ``PuckModel.advance``
once per physics chunk (up to ~100 substeps) with the in-plane gravity and the
normal acceleration the plate's pose gives at every substep. Python float math
is much faster than numpy on two-element vectors, which is why this is
written out by hand.

Model, per unit mass, in the plate frame (x, y from the plate centre):
- drive  a = k·g_plane (k between 5/7, a rolling sphere, and 1, sliding);
- friction resolved at velocity level: the impulse per substep is clipped to
  μ·N·dt, so a puck at rest stays exactly at rest while |g_plane| ≤ μs·N
  (tan tilt ≤ μs: the dead zone), and a sliding one stops without chatter;
  kinetic friction and rolling resistance oppose the velocity;
- walls: the centre is kept inside the hexagon shrunk by the puck radius;
  a crossing is projected back and the normal velocity reflected with the
  restitution (slow contacts are inelastic, so a puck resting on a wall does
  not chatter); the tangential velocity loses ``wall_friction``. No step
  gains kinetic energy at a wall.
Fictitious forces from the plate's own angular motion are neglected (the
plate turns by a few degrees; the puck's dynamics are dominated by gravity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.kinematics import hexagon_apothem

_C30 = math.cos(math.pi / 6)
# below this normal speed a wall contact is treated as resting (no bounce)
_REST_SPEED_MPS = 0.01


@dataclass(frozen=True)
class PuckParams:
    """Physical parameters of the puck model (see ``shared.config.PuckConfig``)."""

    k_accel: float = 0.8
    mu_static: float = 0.035
    mu_kinetic: float = 0.025
    rolling_resistance: float = 0.004
    restitution: float = 0.5
    wall_friction: float = 0.1
    apothem_m: float = hexagon_apothem(0.24) - 0.025  # the centre's limit, walls minus radius


def inside(x: float, y: float, apothem_m: float, tol: float = 1e-12) -> bool:
    """True when (x, y) lies in the hexagon (corners on ±x) of the given apothem."""
    a = apothem_m + tol
    return abs(y) <= a and abs(_C30 * x + 0.5 * y) <= a and abs(_C30 * x - 0.5 * y) <= a


def corner_xy(apothem_m: float, k: int = 0) -> tuple[float, float]:
    """Corner k (0: +x, counter-clockwise) of the hexagon of the given apothem."""
    r = apothem_m / _C30
    ang = k * math.pi / 3
    return r * math.cos(ang), r * math.sin(ang)


class PuckModel:
    """State (x, y, vx, vy) in metres and m/s in the plate frame, advanced in fixed substeps."""

    def __init__(self, params: PuckParams, dt_s: float):
        self.p = params
        self.dt_s = dt_s
        self.x = self.y = self.vx = self.vy = 0.0
        self.wall_hits = 0
        self._coef: dict[int, np.ndarray] = {}

    def place(self, x: float, y: float, vx: float = 0.0, vy: float = 0.0) -> None:
        if not inside(x, y, self.p.apothem_m, tol=1e-9):
            raise ValueError(
                f"puck position ({x:.4f}, {y:.4f}) m is outside the plate "
                f"(centre must stay {self.p.apothem_m:.4f} m from the centre across flats)"
            )
        self.x, self.y, self.vx, self.vy = float(x), float(y), float(vx), float(vy)

    @property
    def at_rest(self) -> bool:
        return self.vx == 0.0 and self.vy == 0.0

    def can_skip(self, max_plane_over_normal: float) -> bool:
        """True when a puck at rest provably stays at rest for the coming chunk (static friction holds)."""
        return self.at_rest and max_plane_over_normal <= self.p.mu_static

    def advance(self, gx, gy, gn, xs: list | None = None, ys: list | None = None) -> None:
        """Advance len(gx) substeps; gx, gy: in-plane gravity, gn: normal acceleration (m/s², arrays).

        ``xs``/``ys``, when given, receive the position after every substep.
        """
        self.advance_stacked(np.array((gx, gy, gn, gn), dtype=float), xs, ys)

    def advance_stacked(self, g: np.ndarray, xs: list | None = None, ys: list | None = None) -> None:
        """``advance`` with its drive stacked as rows (4, n): gx, gy, gn, gn (what the simulator builds)."""
        p = self.p
        h = self.dt_s
        n = g.shape[1]
        # per-substep velocity increments and friction limits, computed vectorised up front (the
        # coefficients spelled out to the whole array: numpy is slower on a broadcast operand)
        coef = self._coef.get(n)
        if coef is None:
            kh = p.k_accel * h
            c = np.array([kh, kh, p.k_accel * p.mu_static * h, (p.k_accel * p.mu_kinetic + p.rolling_resistance) * h])
            coef = self._coef[n] = np.ascontiguousarray(np.broadcast_to(c[:, None], (4, n)))
        ax, ay, ls, lk = (coef * g).tolist()
        e1 = 1.0 + p.restitution
        keep_t = 1.0 - p.wall_friction
        A = p.apothem_m
        A2 = A * A  # inscribed circle: inside it no wall can be touched
        c30 = _C30
        rest = _REST_SPEED_MPS
        sqrt = math.sqrt
        x, y, vx, vy = self.x, self.y, self.vx, self.vy
        hits = 0
        rec = xs is not None
        if rec:
            xa, ya = xs.append, ys.append
        for dvx, dvy, lims, limk in zip(ax, ay, ls, lk, strict=False):  # rows of one array
            if vx or vy:  # moving (a puck at rest starts from the static limit)
                vx += dvx
                vy += dvy
                lim = limk
            else:
                vx, vy, lim = dvx, dvy, lims
            sp = sqrt(vx * vx + vy * vy)
            if sp <= lim:
                vx = vy = 0.0
            else:
                s = 1.0 - lim / sp
                vx *= s
                vy *= s
                x += vx * h
                y += vy * h
                if x * x + y * y > A2:
                    u = c30 * x
                    if y > A or y < -A or abs(u + 0.5 * y) > A or abs(u - 0.5 * y) > A:
                        x, y, vx, vy = _walls(x, y, vx, vy, A, e1, keep_t, rest)
                        hits += 1
            if rec:
                xa(x)
                ya(y)
        self.x, self.y, self.vx, self.vy = x, y, vx, vy
        self.wall_hits += hits


_PI6, _PI3 = math.pi / 6, math.pi / 3
_NORMALS = tuple(
    (math.cos(math.pi / 6 + k * math.pi / 3), math.sin(math.pi / 6 + k * math.pi / 3)) for k in range(6)
)


def _walls(x, y, vx, vy, A, e1, keep_t, rest):
    """Project onto every violated wall; only the wall facing the puck and its two neighbours can be.

    Adjacent normals are 60° apart, so projecting onto one never pushes the
    centre back out through the other: one pass suffices.
    """
    k = math.floor((math.atan2(y, x) - _PI6) / _PI3 + 0.5) % 6  # the wall whose normal is nearest the direction
    for j in (k, (k + 1) % 6, (k + 5) % 6):
        nx, ny = _NORMALS[j]
        d = x * nx + y * ny - A
        if d > 0.0:
            x -= d * nx
            y -= d * ny
            vn = vx * nx + vy * ny
            if vn > 0.0:
                tx, ty = vx - vn * nx, vy - vn * ny
                bounce = e1 if vn > rest else 1.0  # slow contact: inelastic, no chatter
                vx = keep_t * tx + (1.0 - bounce) * vn * nx
                vy = keep_t * ty + (1.0 - bounce) * vn * ny
    return x, y, vx, vy
