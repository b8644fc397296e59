"""HSA strut mechanics: rest length from servo angle, wear, buckling with hysteresis, cut struts.

Pure numpy functions on (…, 6) arrays (one column per strut, strut i on
servo i), used by ``services.sim.physics.Rig``:

- rest length L = nominal + stroke(angle): Table I's linear extension near
  neutral (with the *physical* HSA's values, which wear moves from 136 mm,
  12.3 mm/rad to 124 mm, 13.8 mm/rad while the command chain keeps its
  calibration), flattening toward the ends of travel (``stroke``), through
  a Prandtl-Ishlinskii hysteresis (``play``) and creep (in ``physics``);
- buckling: a strut extended far past its two neighbours (the paper's +240°
  neutral offset) snaps into a buckled state (``update_buckled``); while
  buckled it passes on only a small fraction of further extension (near
  singularity: rotating it further does little) and is much softer; it
  recovers only when retracted well below the snap point (hysteresis);
- weights: each strut's relative axial stiffness (wear, buckled, cut — with
  weaker tension than compression — and limp when its servo's torque is off),
  which the plate model uses to weight the struts' pull on the plate.
"""

from __future__ import annotations

import numpy as np

from shared.config import StrutConfig

_PREV = np.array([5, 0, 1, 2, 3, 4])  # ring neighbours: strut i sits between i-1 and i+1
_NEXT = np.array([1, 2, 3, 4, 5, 0])


def physical_len_rate(cfg: StrutConfig, wear: float) -> tuple[float, float]:
    """(nominal length m, extension rate m/rad) of a physical HSA at wear level 0 (new) .. 1 (worn)."""
    w = min(1.0, max(0.0, float(wear)))
    nom = (1 - w) * cfg.new_nominal_len_m + w * cfg.worn_nominal_len_m
    rate = (1 - w) * cfg.new_ext_rate_m_per_rad + w * cfg.worn_ext_rate_m_per_rad
    return nom, rate


def stroke(theta_rad: np.ndarray, rate_m_per_rad, end_ext_rad: float, end_con_rad: float) -> np.ndarray:
    """Extension (m) past the neutral length for a servo angle past neutral: the slope is the
    extension rate at neutral and falls as (1 - (θ/θ_end)²) toward the ends of travel, flat beyond them
    (the lattice's maximum extension, or its closed state); monotone, so a monotone servo path stays one.
    """
    th = np.asarray(theta_rad)
    end = np.where(th >= 0.0, end_ext_rad, end_con_rad)
    u = th / end
    np.minimum(u, 1.0, out=u)  # in place: the simulator calls this per chunk, and np.clip costs more
    np.maximum(u, -1.0, out=u)
    w = (1.0 / 3.0) * u
    w *= u
    np.subtract(1.0, w, out=w)
    w *= u
    w *= rate_m_per_rad * end
    return w


# Prandtl-Ishlinskii: play operators of radii R·(1/3, 2/3, 1), each weighted _PLAY_W; the rest of
# the input passes straight through, so the loop's slope is 1 - 3·_PLAY_W on reversal and 1 far from it
PLAY_FRACS = np.array([1.0 / 3.0, 2.0 / 3.0, 1.0])
PLAY_W = 0.2
# full loop width (ascending minus descending branch on a large loop) = 2·Σ w·r = PLAY_WIDTH_PER_R·R
PLAY_WIDTH_PER_R = 2.0 * PLAY_W * float(PLAY_FRACS.sum())


def play(x: np.ndarray, x_prev: np.ndarray, y0: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Play operators over a stretch of input that is monotone per column (from ``x_prev``).

    x (n, 6), x_prev (6,), y0 (k, 6) the operators' states, radii (k, 6) → y (n, k, 6). A monotone
    input makes each play's recursion closed-form: rising, y = max(y0, x - r); falling, min(y0, x + r).
    """
    # with s = ±1 the direction of each column, both cases are s·max(s·y0, s·x − r)
    s = np.where(x[-1] >= x_prev, 1.0, -1.0)
    return s * np.maximum(s * y0, (s * x)[:, None, :] - radii)


def play_mix(x: np.ndarray, x_prev: np.ndarray, y0: np.ndarray, radii: np.ndarray, w: float):
    """The Prandtl-Ishlinskii output (1 − k·w)·x + w·Σ plays over a monotone stretch, and the plays' end
    states: the same numbers as summing ``play``'s output, in fewer array passes (a sign flip is exact).

    ``radii`` (k, 6), or spelled out to (k, n, 6) (faster: numpy is slower on a broadcast operand).
    """
    s = np.where(x[-1] >= x_prev, 1.0, -1.0)
    sx = s * x
    z = sx - (radii[:, None, :] if radii.ndim == 2 else radii)  # (k, n, 6): z_k = s·y_k
    np.maximum(z, (s * y0)[:, None, :], out=z)
    acc = z[0] + z[1] if len(z) > 1 else z[0].copy()
    for k in range(2, len(z)):
        acc += z[k]
    acc *= w
    sx *= 1.0 - len(z) * w
    sx += acc
    sx *= s
    y_end = z[:, -1]
    y_end *= s
    return sx, y_end


def wear_stiffness(cfg: StrutConfig, wear: float) -> float:
    w = min(1.0, max(0.0, float(wear)))
    return (1 - w) + w * cfg.worn_stiffness


def neighbour_extension(lengths_m: np.ndarray) -> np.ndarray:
    """How far each strut is extended past the mean of its two ring neighbours (same shape)."""
    L = np.asarray(lengths_m)
    return L - 0.5 * (L[..., _PREV] + L[..., _NEXT])


def effective_lengths(rest_len_m: np.ndarray, buckled: np.ndarray, cfg: StrutConfig) -> np.ndarray:
    """Length each strut effectively pushes the plate to: a buckled strut passes on little extension."""
    if not buckled.any():
        return rest_len_m
    d = neighbour_extension(rest_len_m)
    excess = np.maximum(d - cfg.unbuckle_extension_m, 0.0) * buckled
    return rest_len_m - (1.0 - cfg.buckled_slope) * excess


def update_buckled(rest_len_m: np.ndarray, buckled: np.ndarray, cfg: StrutConfig) -> np.ndarray:
    """Latch (6,) bool: snap in above buckle_extension_m, recover below unbuckle_extension_m."""
    d = neighbour_extension(rest_len_m)
    return np.where(buckled, d > cfg.unbuckle_extension_m, d > cfg.buckle_extension_m)


def strut_weights(
    cfg: StrutConfig,
    wear: float,
    buckled: np.ndarray,
    cut_stiffness: np.ndarray,
    in_tension: np.ndarray,
    torque_on: np.ndarray,
) -> np.ndarray:
    """Relative axial stiffness (6,) of each strut; 1 is an intact, new HSA under a stiff servo.

    ``cut_stiffness`` is 1 for intact struts and the cut stiffness for cut ones;
    ``in_tension`` marks struts currently pulling the plate (a cut HSA pulls weaker).
    """
    w = np.full(6, wear_stiffness(cfg, wear))
    w = np.where(buckled, w * cfg.buckled_stiffness, w)
    cut = cut_stiffness < 1.0
    w = np.where(cut, w * cut_stiffness * np.where(in_tension, cfg.cut_tension_ratio, 1.0), w)
    w = np.where(torque_on, w, w * cfg.limp_stiffness)
    return w
