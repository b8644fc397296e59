"""The simulated rig: six servos, six HSA struts, the top plate and the puck, at >= 1 kHz substeps.

``Rig`` is the one physics object. The gymnasium env, the real-time
``sim serve`` process (Dynamixel emulator) and the frame renderer all build
on it; its public API is:

    rig = Rig(cfg, rng)
    rig.set_goal_ticks(ticks)         # what a sync write of Goal Position sets (6 ints)
    rig.set_torque(i, on)             # Torque Enable of servo index i (0..5); off: the servo goes limp
    rig.step(dt_s)                    # advance dt_s in 1/cfg.sim.physics_hz substeps
    rig.present_ticks()               # (6,) int64, Present Position
    rig.present_current_ma()          # (6,) float, signed, from the strut load
    rig.temperature_c()               # (6,) float
    rig.hw_error()                    # (6,) uint8, Hardware Error Status bits
    rig.torque_on()                   # (6,) bool
    rig.set_hw_error(i, bits)         # an error also turns that servo's torque off (shutdown)
    rig.clear_hw_error(i)             # reboot: clears the bits, torque stays off
    rig.inject("cut"|"wear"|"clear", servo_ids=None, level=None)
    rig.place_puck(xy, vel=(0, 0))
    rig.truth()                       # RigTruth: t_s, puck_xy_m, puck_vel_mps, plate_rpy_rad, ...
    rig.trace                         # RigTrace of the last step(): per-substep t, puck xy, plate rpy

Model (vectorised over a chunk of substeps in which the servo goals are constant;
no 6-DoF forward-kinematics solve per substep; sources in docs/sim-model.md):

- servos: position loop (bandwidth ``servo_kp_per_s``) behind the 46 rpm rate
  limit, solved in closed form over a chunk (the goal is constant between
  writes, so every servo moves monotonically); torque off: the HSA unwinds
  toward its neutral angle;
- struts (``services.sim.hsa``): extension from the servo angle, Table I's
  rate near neutral flattening toward the ends of travel; a rate-independent
  Prandtl-Ishlinskii hysteresis (play operators, exact over a monotone
  chunk); viscoelastic creep (a fraction of each change arrives with a time
  constant); wear that accumulates with servo travel (Table I's new → worn
  over ``worn_after_h`` of use, ``wear_time_scale`` to age faster);
  buckling (near-singular, much softer, latched until retracted well below
  the snap point, and load-dependent stochastic snap-through between bowed
  shapes); cut struts (lower axial and
  bending stiffness, weaker in tension, and passing on less of an extension
  than of a retraction, so + and − tilts differ);
- plate: roll, pitch and heave. The static target is the stiffness-weighted
  least-squares fit of the struts' lengths through the rigid Jacobian, against
  the struts' bending resistance (no ball joints: a tilt gain below 1 that
  falls when struts are cut or soften), with roll/pitch coupling, the rigid
  kinematics' second-order terms and a bending stiffening at large tilt (so
  the rigid IK's residual changes with pose), the puck's weight tilting the
  soft plate toward it (load), the plate's weight sagging each strut, and a
  level offset; yaw grows with tilt. Each DOF then follows a lightly damped
  second-order response (``natural_hz`` scaled by the square root of its
  stiffness, ``damping_ratio``), integrated exactly per substep through its
  complex mode, so fast commands make the plate ring;
- puck: ``services.sim.puck`` on the plate's achieved tilt, with the plate's
  angular and heave accelerations in its drive and its normal force, so
  ringing struts shake it.

Everything is seeded by the ``rng`` passed in. ``cfg.sim.plant``:
"nominal" is exactly the configured plant; "randomised" draws stiffness,
damping, friction, kinematic residual, level offset, strut lengths and
rates, hysteresis, creep and the camera's latency and calibration error
within ``cfg.sim.spread`` once at construction (``rig.params``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from services.sim import hsa
from services.sim.puck import PuckModel, PuckParams
from shared.config import Config
from shared.kinematics import G_MPS2, RAD_PER_TICK, StewartGeometry, hexagon_apothem

TICKS_PER_RAD = 1.0 / RAD_PER_TICK
_ALL_TRUE = np.ones(6, bool).tobytes()
_NONE_TRUE = np.zeros(6, bool).tobytes()

# XM430-W350-T: 4.1 N·m stall at 2.3 A; idle draw; thermal model of the motor housing
_KT_NM_PER_A = 4.1 / 2.3
_IDLE_MA = 40.0
_AMBIENT_C = 25.0
_THERMAL_TAU_S = 600.0
_THERMAL_C_PER_A2 = 25.0  # steady-state rise per A² of current
_OVERHEAT_C = 80.0
HW_OVERHEAT = 1 << 2
_TENSION_BAND_N = 0.3
_BUCKLE_NOISE_TAU_S = 0.2  # Hardware Error Status bit 2
# keep |a|^-n representable in the modal recursion: chunks with ζ·ω·dt·n <= this
_MAX_DECAY_PER_CHUNK = 20.0
_MAX_CHUNK = 200


@dataclass(frozen=True)
class CameraError:
    """What a randomised plant's camera gets wrong: the env's measurement applies it, sim serve renders it."""

    delay_s: float  # frame latency
    scale: float = 1.0  # puck position scale
    rotation_rad: float = 0.0  # rotation of the camera's plate frame
    offset_m: tuple[float, float] = (0.0, 0.0)  # puck position offset
    tilt_bias_rad: tuple[float, float] = (0.0, 0.0)  # roll, pitch bias


@dataclass(frozen=True)
class RigParams:
    """The physical parameters in effect (after randomisation)."""

    natural_hz: float
    damping_ratio: float
    tilt_gain: float
    roll_pitch_coupling: float
    yaw_per_tilt: float
    tilt_offset_rad: tuple[float, float]
    nominal_scale: np.ndarray  # (6,) per-strut factor on the physical nominal length
    rate_scale: np.ndarray  # (6,) per-strut factor on the physical extension rate
    puck: PuckParams
    stiffness_scale: float = 1.0  # on the HSAs' axial stiffness
    hysteresis_m: float = 0.0
    creep_frac: float = 0.0
    camera: CameraError | None = None  # None: the configured measurement, exactly


@dataclass(frozen=True)
class RigTruth:
    """Ground truth at one instant (plate frame for the puck, base frame for the plate)."""

    t_s: float
    puck_xy_m: np.ndarray
    puck_vel_mps: np.ndarray
    plate_rpy_rad: np.ndarray
    plate_rate_rps: np.ndarray  # d/dt of (roll, pitch)
    plate_z_m: float  # plate centre height above the base
    strut_len_m: np.ndarray  # (6,) actual distance between attachment points (linearised)
    strut_rest_len_m: np.ndarray  # (6,) from the servo angles
    servo_ticks: np.ndarray  # (6,) present position
    buckled: np.ndarray  # (6,) bool
    cut: np.ndarray  # (6,) bool
    wear: float
    puck_at_rest: bool
    wall_hits: int


@dataclass
class RigTrace:
    """Per-substep record of the last ``step``: what a camera could have seen."""

    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    puck_xy_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    plate_rpy_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


class _Full(NamedTuple):
    neutral: np.ndarray
    dir_rad: np.ndarray
    rate: np.ndarray
    rest0: np.ndarray
    play_r: np.ndarray | None  # (3, n, 6)
    creep_pw: np.ndarray  # (n, 1)
    creep_ipw: np.ndarray
    creep_bpw: np.ndarray


class _Modal(NamedTuple):
    M: np.ndarray  # (3, 6) strut lengths → static target (first order)
    Q: np.ndarray  # (9, 3) the first-order target's outer product → second-order correction
    sag: np.ndarray  # (6,) each strut's compression under the plate's weight
    compliance: np.ndarray  # (2,) roll, pitch per N·m of the puck's moment
    omega: np.ndarray  # (3,) natural frequencies
    lam: np.ndarray
    lam2: np.ndarray
    a: np.ndarray
    beta: np.ndarray
    pw_cache: dict
    omega2: np.ndarray  # (3,) ω²
    lam_sq: np.ndarray  # (3,) λ²
    MT: np.ndarray  # (6, 3) M transposed, contiguous
    len0: np.ndarray  # (6,) the lengths at which the static target is level: L0 + sag
    dlam: complex | np.ndarray  # λ̄ − λ


_JAC_CACHE: dict = {}


def _jacobians(geo: StewartGeometry) -> tuple[np.ndarray, np.ndarray]:
    """The rigid IK's Jacobian (6, 3) in (roll, pitch, heave) at neutral and its halved Hessians as
    (9 = 3 × 3, 6 struts), by central differences (cached per geometry)."""
    key = (geo.B.tobytes(), geo.P.tobytes(), geo.height_m)
    hit = _JAC_CACHE.get(key)
    if hit is not None:
        return hit
    h0 = geo.height_m

    def ik(v):
        return geo.ik(v[0], v[1], 0.0, (0.0, 0.0, h0 + v[2]))

    d = 1e-4
    E = np.eye(3) * d
    J = np.column_stack([(ik(E[i]) - ik(-E[i])) / (2 * d) for i in range(3)])
    f0 = ik(np.zeros(3))
    Hs = np.empty((3, 3, 6))
    for i in range(3):
        for j in range(3):
            Hs[i, j] = (ik(E[i] + E[j]) - ik(E[i] - E[j]) - ik(-E[i] + E[j]) + ik(-E[i] - E[j])) / (4 * d * d)
    for i in range(3):
        Hs[i, i] = (ik(2 * E[i]) - 2 * f0 + ik(-2 * E[i])) / (4 * d * d)
    H = 0.5 * Hs.reshape(9, 6)  # ½ qᵀ H q per strut = (q ⊗ q) @ H
    _JAC_CACHE[key] = (J, H)
    return J, H


def _max_neighbour_extension(L: list) -> float:
    """max over struts of hsa.neighbour_extension (six floats, ring neighbours)."""
    return max(L[i] - 0.5 * (L[i - 1] + L[(i + 1) % 6]) for i in range(6))


def rig_rng(seed: int) -> np.random.Generator:
    """The Rig's generator for a run's seed: the in-process env and ``sim serve`` both draw their plant
    (and the physics' noise) from it, so one seed is one rig on either path."""
    return np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(2)[0])


class Rig:
    """Six servos + HSAs, the plate and the puck; see the module docstring for the API and model."""

    def __init__(self, cfg: Config, rng: np.random.Generator, plant_rng: np.random.Generator | None = None):
        """``plant_rng`` draws a randomised plant (default: ``rng``, before any noise is drawn from it)."""
        self.cfg = cfg
        self.rng = rng
        sc = cfg.sim.strut
        self.h = 1.0 / cfg.sim.physics_hz
        servos = cfg.actuation.servos
        self.ids = [s.id for s in servos]
        self.neutral = np.array([s.neutral_ticks for s in servos], float)
        self.direction = np.array([s.direction for s in servos], float)
        self._dir_rad = self.direction * RAD_PER_TICK

        self.params = self._draw_params(rng if plant_rng is None else plant_rng)
        p = self.params
        self.geometry = StewartGeometry(cfg.geometry, sc.new_nominal_len_m)
        self.L0 = self.geometry.ik(0.0, 0.0)
        self.J, self._H = _jacobians(self.geometry)  # (6, 3) and the halved Hessians (9, 6)
        self.K0 = np.diag(self.J.T @ self.J).copy()
        c = p.roll_pitch_coupling
        self.C = np.array([[1.0, c, 0.0], [c, 1.0, 0.0], [0.0, 0.0, 1.0]])  # roll/pitch coupling
        self.offset3 = np.array([p.tilt_offset_rad[0], p.tilt_offset_rad[1], 0.0])
        self._k_axial = sc.axial_stiffness_n_per_m * p.stiffness_scale

        # state
        self._k = 0  # substeps done
        self._debt_s = 0.0
        self.wear = sc.wear
        self.pos_ticks = self.neutral.copy()
        self.goal_ticks = self.neutral.astype(np.int64)
        self._goal_f = self.goal_ticks.astype(float)
        self._torque = np.ones(6, bool)
        self._hw_error = np.zeros(6, np.uint8)
        self._temp_c = np.full(6, _AMBIENT_C)
        self._current_ma = np.zeros(6)
        self.buckled = np.zeros(6, bool)
        self._buckle_noise_m = np.zeros(6)
        self._buckle_bias_m = np.zeros(6)
        self.snaps = 0  # snap-through events so far
        # a buckled strut has two bowed shapes, ±its bow (m of effective length): which one it is in
        # follows its length along a hysteron around where it buckled, and flips at random under load
        self._bow = np.zeros(6)  # +1 / -1
        self._bow_ref_m = np.zeros(6)
        self.cut_stiffness = np.ones(6)
        self._cut_sag_m = np.zeros(6)
        self._in_tension = np.zeros(6, bool)
        self.q = np.zeros(3)  # roll, pitch (achieved), heave (m from the neutral height)
        self.qd = np.zeros(3)
        self._x_last = np.zeros(6)  # extension (stroke) at the end of the last chunk
        radius = p.hysteresis_m / hsa.PLAY_WIDTH_PER_R
        self._play_r = hsa.PLAY_FRACS[:, None] * np.full(6, radius) if radius > 0 else None
        self._play_y = np.zeros((3, 6))
        self._creep_z = np.zeros(6)
        self._creep_a = math.exp(-self.h / sc.creep_tau_s)
        self._full_cache: dict[int, _Full] = {}
        self._modal_key = None
        self._times_cache: dict[int, np.ndarray] = {}
        self._decay_cache: dict[int, np.ndarray] = {}
        self._weights_key = None
        self._thermal_dt_s = 0.0
        self.puck = PuckModel(p.puck, self.h)
        self._puck_mg = cfg.sim.puck.mass_kg * G_MPS2
        self._com_h = cfg.sim.puck.com_height_m
        self._wear_per_rad = (
            sc.wear_time_scale / (sc.worn_after_h * 3600.0 * sc.use_speed_rad_s) / 6.0
        )  # wear per radian of servo travel (summed over the six)
        self._update_rest_coef()
        self._rest_len = self._rest0.copy()
        self._weights = self._strut_weights()
        self._loads_fresh = True
        self.trace = RigTrace()
        self._chunk_n = self._chunk_limit()
        # start at rest in the static equilibrium of the neutral servos (sag and wear included)
        self._buckled_any = False
        self.q = self._targets(self._rest0[None, :], self._modal(self._weights))[0]

    # ----- parameters -------------------------------------------------------------------------

    def _draw_params(self, rng: np.random.Generator) -> RigParams:
        sim = self.cfg.sim
        sc, pc, sp = sim.strut, sim.puck, sim.spread
        apothem = hexagon_apothem(self.cfg.geometry.plate_side_m) - self.cfg.geometry.puck_radius_m
        if sim.plant == "nominal":
            return RigParams(
                natural_hz=sc.natural_hz,
                damping_ratio=sc.damping_ratio,
                tilt_gain=sc.tilt_gain,
                roll_pitch_coupling=sc.roll_pitch_coupling,
                yaw_per_tilt=sc.yaw_per_tilt,
                tilt_offset_rad=tuple(sc.tilt_offset_rad),
                nominal_scale=np.ones(6),
                rate_scale=np.ones(6),
                puck=PuckParams(
                    k_accel=pc.k_accel,
                    mu_static=pc.mu_static,
                    mu_kinetic=pc.mu_kinetic,
                    rolling_resistance=pc.rolling_resistance,
                    restitution=pc.restitution,
                    wall_friction=pc.wall_friction,
                    apothem_m=apothem,
                ),
                hysteresis_m=sc.hysteresis_m,
                creep_frac=sc.creep_frac,
            )

        def frac(f, n=None):
            return rng.uniform(1 - f, 1 + f, n)

        def pm(a, n=None):
            return rng.uniform(-a, a, n)

        stiff = float(frac(sp.stiffness_frac))
        mu = frac(sp.friction_frac, 3)
        puck = PuckParams(
            k_accel=pc.k_accel,
            mu_static=pc.mu_static * mu[0],
            mu_kinetic=min(pc.mu_kinetic * mu[1], pc.mu_static * mu[0]),
            rolling_resistance=pc.rolling_resistance * mu[2],
            restitution=pc.restitution,
            wall_friction=pc.wall_friction,
            apothem_m=apothem,
        )
        mc = sim.measurement
        cam = CameraError(
            delay_s=mc.delay_s + float(rng.uniform(0.0, sp.latency_s)),
            scale=float(frac(sp.cam_scale_frac)),
            rotation_rad=float(pm(sp.cam_rotation_rad)),
            offset_m=tuple(float(v) for v in pm(sp.cam_offset_m, 2)),
            tilt_bias_rad=tuple(float(v) for v in pm(sp.cam_tilt_bias_rad, 2)),
        )
        return RigParams(
            natural_hz=sc.natural_hz * math.sqrt(stiff),
            damping_ratio=min(0.95, sc.damping_ratio * float(frac(sp.damping_frac))),
            tilt_gain=max(0.3, min(1.0, sc.tilt_gain + float(pm(sp.tilt_gain)))),
            roll_pitch_coupling=sc.roll_pitch_coupling + float(pm(sp.coupling)),
            yaw_per_tilt=sc.yaw_per_tilt * float(frac(sp.yaw_frac)),
            tilt_offset_rad=tuple(float(o + d) for o, d in zip(sc.tilt_offset_rad, pm(sp.level_offset_rad, 2), strict=True)),
            nominal_scale=1.0 + pm(sp.strut_len_m, 6) / sc.new_nominal_len_m,
            rate_scale=frac(sp.strut_rate_frac, 6),
            puck=puck,
            stiffness_scale=stiff,
            hysteresis_m=sc.hysteresis_m * float(frac(sp.hysteresis_frac)),
            creep_frac=min(0.9, sc.creep_frac * float(frac(sp.creep_frac))),
            camera=cam,
        )

    # ----- servo interface (what the Dynamixel emulator needs) --------------------------------

    def set_goal_ticks(self, ticks) -> None:
        t = np.asarray(ticks)
        if t.shape != (6,):
            raise ValueError(f"goal ticks must have 6 values, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("goal ticks must be finite")
        self.goal_ticks = np.rint(t).astype(np.int64)
        self._goal_f = self.goal_ticks.astype(float)  # the physics' copy (int64 − float arrays is slower)

    def set_torque(self, servo_index: int, on: bool) -> None:
        self._check_index(servo_index)
        if on and self._hw_error[servo_index]:
            return  # a servo in error refuses torque until rebooted, like the real one
        self._torque[servo_index] = bool(on)

    def torque_on(self) -> np.ndarray:
        return self._torque.copy()

    def present_ticks(self) -> np.ndarray:
        return np.rint(self.pos_ticks).astype(np.int64)

    def present_current_ma(self) -> np.ndarray:
        self._update_loads()
        return self._current_ma.copy()

    def temperature_c(self) -> np.ndarray:
        self._update_loads()
        return self._temp_c.copy()

    def hw_error(self) -> np.ndarray:
        return self._hw_error.copy()

    def set_hw_error(self, servo_index: int, bits: int) -> None:
        self._check_index(servo_index)
        self._hw_error[servo_index] |= np.uint8(bits & 0xFF)
        if self._hw_error[servo_index]:
            self._torque[servo_index] = False

    def clear_hw_error(self, servo_index: int) -> None:
        self._check_index(servo_index)
        self._hw_error[servo_index] = 0
        self._torque[servo_index] = False

    def _check_index(self, i: int) -> None:
        if not 0 <= int(i) < 6:
            raise ValueError(f"servo index must be 0..5, got {i}")

    # ----- faults -----------------------------------------------------------------------------

    FAULTS = ("cut", "wear", "clear")

    def inject(self, kind: str, servo_ids=None, level: float | None = None) -> None:
        """Physics-side faults: ``break`` cuts struts, ``wear`` ages all HSAs, ``clear`` restores them.

        Buckling is not injected here: it emerges when the command side extends
        struts far past their neighbours (the chain's +240° neutral offsets).
        """
        sc = self.cfg.sim.strut
        if kind == "cut":
            ids = sc.cut_servo_ids if servo_ids is None else tuple(servo_ids)
            for j, sid in enumerate(ids):
                if sid not in self.ids:
                    raise ValueError(f"no servo with id {sid}; servos are {self.ids}")
                i = self.ids.index(sid)
                stiff = sc.cut_stiffness[j % len(sc.cut_stiffness)] if sc.cut_stiffness else 0.3
                self.cut_stiffness[i] = min(float(stiff), 0.999)
                self._cut_sag_m[i] = sc.cut_sag_m
        elif kind == "wear":
            lvl = 1.0 if level is None else float(level)
            if not (0.0 <= lvl <= 1.0) or not math.isfinite(lvl):
                raise ValueError(f"wear level must be in [0, 1] (0 new, 1 worn), got {level}")
            self.wear = lvl
        elif kind == "clear":
            self.cut_stiffness[:] = 1.0
            self._cut_sag_m[:] = 0.0
            self.wear = sc.wear
        else:
            raise ValueError(f"unknown rig fault {kind!r}; choose one of {', '.join(self.FAULTS)}")
        self._update_rest_coef()

    # ----- puck -------------------------------------------------------------------------------

    def place_puck(self, xy, vel=(0.0, 0.0)) -> None:
        x, y = (float(v) for v in xy)
        vx, vy = (float(v) for v in vel)
        if not all(math.isfinite(v) for v in (x, y, vx, vy)):
            raise ValueError("puck position and velocity must be finite")
        self.puck.place(x, y, vx, vy)

    # ----- stepping ---------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self._k * self.h

    def step(self, dt_s: float) -> None:
        """Advance ``dt_s`` seconds (accumulated, so any dt works) in physics substeps."""
        if not (dt_s >= 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be a finite non-negative number, got {dt_s}")
        self._debt_s += dt_s
        n = int(math.floor(self._debt_s / self.h + 1e-6))
        self._debt_s = max(0.0, self._debt_s - n * self.h)
        traces = []
        limit = self._chunk_n
        while n > 0:
            m = min(n, limit)
            traces.append(self._chunk(m))
            n -= m
        if len(traces) == 1:
            self.trace = traces[0]
        elif traces:
            self.trace = RigTrace(
                np.concatenate([t.t_s for t in traces]),
                np.concatenate([t.puck_xy_m for t in traces]),
                np.concatenate([t.plate_rpy_rad for t in traces]),
            )
        else:
            self.trace = RigTrace()

    def _chunk_limit(self) -> int:
        w = 2 * math.pi * self.params.natural_hz * 1.5  # weights never raise a mode by more than this
        n = int(_MAX_DECAY_PER_CHUNK / (self.params.damping_ratio * w * self.h))
        return max(1, min(_MAX_CHUNK, n))

    def _update_rest_coef(self) -> None:
        """Neutral rest lengths (6,) and extension rates (6,) at neutral (change with wear and cuts)."""
        self._cut_any = bool((self.cut_stiffness < 1.0).any())
        nom, rate = hsa.physical_len_rate(self.cfg.sim.strut, self.wear)
        self._wear_coef = self.wear
        p = self.params
        self._rate = rate * p.rate_scale
        self._rest0 = nom * p.nominal_scale + self._cut_sag_m
        self._full_cache = {}  # rate and rest0 spelled out per chunk length

    def _strut_weights(self) -> np.ndarray:
        sc = self.cfg.sim.strut
        wear_q = round(self.wear, 3)  # accumulating wear re-solves the plate every 0.001 of it, not every chunk
        return hsa.strut_weights(sc, wear_q, self.buckled, self.cut_stiffness, self._in_tension, self._torque)

    def _servo_trajectory(self, n: int) -> np.ndarray:
        """Servo positions (n, 6) in ticks at the end of each substep, goal held constant."""
        sc = self.cfg.sim.strut
        kp = sc.servo_kp_per_s
        rate = sc.servo_rate_rad_s * TICKS_PER_RAD
        all_on = self._torque.tobytes() == _ALL_TRUE
        target = self._goal_f if all_on else np.where(self._torque, self._goal_f, self.neutral)
        e0 = target - self.pos_ticks
        ae = np.abs(e0)
        elin = rate / kp
        decay = self._decay(n)
        if all_on and ae.max() <= elin:  # the common case: every servo within its linear band
            return target - e0 * decay
        # ramp at the rate limit until the error is within the linear band (at t1), then decay
        # exponentially: e = sgn·(max(ramp − elin, 0) + min(|e0|, elin)·min(1, exp(−kp·(t − t1))))
        t1 = np.maximum(0.0, (ae - elin) / rate)
        ramp = (ae - elin) - self._ramp(n, rate)
        np.maximum(ramp, 0.0, out=ramp)
        tail = decay * np.exp(np.minimum(kp * t1, 600.0))
        np.minimum(tail, 1.0, out=tail)
        tail *= np.minimum(ae, elin)
        ramp += tail
        ramp *= np.sign(e0)  # driven
        if all_on:
            return target - ramp
        driven = ramp
        limp = e0 * np.exp(-self._times(n)[:, None] / sc.limp_tau_s)
        return target - np.where(self._torque, driven, limp)

    def _decay(self, n: int) -> np.ndarray:
        """exp(-kp t) at the substep end times, for every servo (n, 6)."""
        d = self._decay_cache.get(n)
        if d is None:
            d = np.exp(-self.cfg.sim.strut.servo_kp_per_s * self._times(n))[:, None]
            d = self._decay_cache[n] = np.ascontiguousarray(np.broadcast_to(d, (n, 6)))
        return d

    def _ramp(self, n: int, rate: float) -> np.ndarray:
        """rate · t at the substep end times, for every servo (n, 6)."""
        key = (n, rate)
        r = self._decay_cache.get(key)
        if r is None:
            r = np.ascontiguousarray(np.broadcast_to(rate * self._times(n)[:, None], (n, 6)))
            self._decay_cache[key] = r
        return r

    def _times(self, n: int) -> np.ndarray:
        """Substep end times (n,) relative to the chunk start."""
        t = self._times_cache.get(n)
        if t is None:
            t = self._times_cache[n] = np.arange(1, n + 1) * self.h
        return t

    def _modal(self, weights: np.ndarray):
        """Maps from strut lengths to the plate's static target, and the DOF modes, for these weights."""
        key = weights.tobytes()
        if key == self._modal_key:
            return self._modal_cache
        sc = self.cfg.sim.strut
        J = self.J
        JW = J.T * weights  # (3, 6)
        K = JW @ J
        # the struts' bending resistance (no ball joints) opposes tilt: alone it sets the intact gain
        # K0 / (K0 + B) = tilt_gain; cut, buckled and worn struts bend more easily (their share)
        cut = self.cut_stiffness < 1.0
        bend = np.full(6, hsa.wear_stiffness(sc, round(self.wear, 3)))
        bend = np.where(cut, bend * sc.cut_bending, bend)
        bend = np.where(self.buckled, bend * sc.buckled_stiffness, bend)
        Jt = J[:, :2]
        B = np.zeros((3, 3))
        B[:2, :2] = (1.0 / self.params.tilt_gain - 1.0) * (Jt.T * bend) @ Jt
        KB = K + B
        M = self.C @ np.linalg.solve(KB, JW)
        # second order of the rigid kinematics: q ≈ q1 − M·½ q1ᵀ H q1, as (q1 ⊗ q1) (9,) → pose (3,)
        Q = (-self._H @ M.T).reshape(3, 3, 3)  # (a, b, pose), symmetric in a, b
        # the plate's weight compresses every strut by its share over its stiffness
        sag = sc.plate_mass_kg * G_MPS2 / 6.0 / (self._k_axial * weights)
        # the puck's weight tilts the plate: rad per N·m about roll and pitch
        compliance = 1.0 / (self._k_axial * np.diag(KB)[:2])
        w0 = 2 * math.pi * self.params.natural_hz
        omega = w0 * np.sqrt(np.diag(K) / self.K0)
        z = self.params.damping_ratio
        lam = -z * omega + 1j * omega * math.sqrt(1 - z * z)
        lam2 = np.conj(lam)
        a = np.exp(lam * self.h)
        b1 = -(omega**2) / (lam2 - lam)
        beta = b1 * (a - 1.0) / lam
        self._modal_key = key
        self._modal_cache = _Modal(
            M, Q.reshape(9, 3), sag, compliance, omega, lam, lam2, a, beta, {}, omega**2, lam * lam,
            np.ascontiguousarray(M.T), self.L0 + sag, lam2 - lam,
        )
        return self._modal_cache

    def _extension(self, pos: np.ndarray) -> np.ndarray:
        """Rest lengths (n, 6) along a monotone servo path: stroke, hysteresis, creep, cut transmission."""
        sc = self.cfg.sim.strut
        p = self.params
        f = self._full(len(pos))
        theta = pos - f.neutral
        theta *= f.dir_rad
        x = hsa.stroke(theta, f.rate, sc.stroke_end_ext_rad, sc.stroke_end_con_rad)
        if self._play_r is not None:
            x_h, self._play_y = hsa.play_mix(x, self._x_last, self._play_y, f.play_r, hsa.PLAY_W)
        else:
            x_h = x
        self._x_last = x[-1]
        beta = p.creep_frac
        if beta > 0:
            # z_k = a z_{k-1} + (1 - a) h_k over the chunk: z = a^k (z0 + (1 - a) Σ_j a^-j h_j)
            s = x_h * f.creep_ipw
            np.add.accumulate(s, axis=0, out=s)  # np.cumsum, without its wrapper
            s += self._creep_z
            self._creep_z = f.creep_pw[-1] * s[-1]
            s *= f.creep_bpw
            ext = (1.0 - beta) * x_h
            ext += s
        else:
            ext = x_h
        if self._cut_any:
            tx = np.where(ext > 0.0, sc.cut_extension_transmission, sc.cut_contraction_transmission)
            ext = np.where(self.cut_stiffness < 1.0, ext * tx, ext)
        ext += f.rest0
        return ext

    def _full(self, n: int) -> _Full:
        """The chunk's per-strut constants spelled out to (n, 6): numpy is several times slower on a
        broadcast operand than on a whole array of these sizes (same numbers)."""
        f = self._full_cache.get(n)
        if f is None:
            def full(row):
                return np.ascontiguousarray(np.broadcast_to(row, (n, 6)), dtype=float)

            pw = (self._creep_a ** np.arange(1, n + 1))[:, None]
            beta = self.params.creep_frac
            f = self._full_cache[n] = _Full(
                neutral=full(self.neutral),
                dir_rad=full(self._dir_rad),
                rate=full(self._rate),
                rest0=full(self._rest0),
                play_r=None if self._play_r is None else np.stack([full(r) for r in self._play_r]),
                creep_pw=pw,
                creep_ipw=full((1.0 - self._creep_a) / pw),
                creep_bpw=full(beta * pw),
            )
        return f

    def _targets(self, rest: np.ndarray, md: _Modal) -> np.ndarray:
        """The plate's static target (n, 3) for rest lengths (n, 6)."""
        sc = self.cfg.sim.strut
        eff = rest
        if self._buckled_any:
            eff = (
                hsa.effective_lengths(rest, self.buckled, sc)
                + self._buckle_noise_m
                + self._buckle_bias_m
            )
        n = len(eff)
        len0 = md.pw_cache.get(("len0", n))
        if len0 is None:
            len0 = md.pw_cache[("len0", n)] = np.ascontiguousarray(np.broadcast_to(md.len0, (n, 6)))
        q1 = (eff - len0) @ md.MT
        # q1 ⊗ q1 per substep, built as (3, 3, n): numpy is much faster along the long axis
        q1t = np.ascontiguousarray(q1.T)
        qq = q1t[:, None, :] * q1t[None, :, :]
        t = qq.reshape(9, n).T @ md.Q
        t += q1
        f = qq[0, 0] + qq[1, 1]  # roll² + pitch²
        f *= sc.bend_stiffening_per_rad2
        np.subtract(1.0, f, out=f)
        t[:, 0] *= f
        t[:, 1] *= f
        pk = self.puck
        t[:, 0] += self.offset3[0] - self._puck_mg * pk.y * md.compliance[0]
        t[:, 1] += self.offset3[1] + self._puck_mg * pk.x * md.compliance[1]
        return t

    def _chunk(self, n: int) -> RigTrace:
        sc = self.cfg.sim.strut
        pos = self._servo_trajectory(n)
        key = (
            round(self.wear, 3),
            self.buckled.tobytes(),
            self.cut_stiffness.tobytes(),
            # only a cut strut cares which way it is loaded
            (self._in_tension & (self.cut_stiffness < 1.0)).tobytes() if self._cut_any else None,
            self._torque.tobytes(),
        )
        if key != self._weights_key:
            self._weights = self._strut_weights()
            self._weights_key = key
        weights = self._weights
        md = self._modal(weights)
        buckled_any = self._buckled_any = self.buckled.tobytes() != _NONE_TRUE
        if buckled_any:
            # a buckled HSA's shape depends on how it buckled (a bias drawn at the snap) and wanders
            # with the load (an AR(1) jitter with a 0.2 s correlation time, whatever the chunk length)
            rho = math.exp(-n * self.h / _BUCKLE_NOISE_TAU_S)
            jitter = sc.buckle_noise_m * math.sqrt(1 - rho * rho) * self.rng.standard_normal(6)
            self._buckle_noise_m = np.where(self.buckled, rho * self._buckle_noise_m + jitter, 0.0)
        rest = self._extension(pos)
        target = self._targets(rest, md)

        # each DOF's damped mode, exactly per substep
        pw = md.pw_cache.get(n)
        if pw is None:
            pw = md.pw_cache[n] = md.a[None, :] ** np.arange(1, n + 1)[:, None]
            md.pw_cache[("beta", n)] = np.ascontiguousarray(np.broadcast_to(md.beta, (n, 3)))
            md.pw_cache[("omega2", n)] = np.ascontiguousarray(np.broadcast_to(md.omega2, (n, 3)))
            md.pw_cache[("lam_sq", n)] = np.ascontiguousarray(np.broadcast_to(md.lam_sq, (n, 3)))
        # the modes' constants spelled out to (n, 3), as for the struts (``_full``)
        beta_n, omega2_n = md.pw_cache[("beta", n)], md.pw_cache[("omega2", n)]
        m0 = (md.lam2 * self.q - self.qd) / md.dlam
        m = pw * (m0 + beta_n * np.add.accumulate(target / pw, axis=0))
        q = 2.0 * m.real
        # q'' = ω²(u − q) − 2ζω q' = ω² u + 2 Re(λ² m), since λ² = −2ζωλ − ω²
        qdd = 2.0 * (md.pw_cache[("lam_sq", n)] * m).real
        qdd += omega2_n * target
        roll, pitch = q[:, 0], q[:, 1]
        yaw = np.hypot(roll, pitch)
        yaw *= self.params.yaw_per_tilt

        # puck: gravity in the plate frame, R^T [0, 0, -g] with R = Rz Ry Rx, plus the plate's own
        # accelerations: its angular acceleration pushes the puck's raised centre of mass sideways,
        # and the surface's vertical acceleration under the puck (heave and rotation) loads it
        sin = np.sin(q[:, :2])
        cos = np.cos(q[:, :2])
        gcp = G_MPS2 * cos[:, 1]
        puck = self.puck
        hc = self._com_h
        a_roll, a_pitch = qdd[:, 0], qdd[:, 1]
        g = np.empty((4, n))  # the puck's drive: in-plane gravity x, y and the normal acceleration (twice)
        gx, gy, gn = g[0], g[1], g[2]
        np.multiply(G_MPS2, sin[:, 1], out=gx)
        gx -= a_pitch * hc
        np.multiply(a_roll, hc, out=gy)
        gy -= gcp * sin[:, 0]
        np.multiply(gcp, cos[:, 0], out=gn)
        gn += qdd[:, 2]
        gn += a_roll * puck.y
        gn -= a_pitch * puck.x
        np.maximum(gn, 0.0, out=gn)
        if puck.at_rest and float(np.max(gx * gx + gy * gy - (puck.p.mu_static * gn) ** 2)) <= 0.0:
            # static friction holds all chunk long: nothing moves
            xy = np.broadcast_to(np.array([puck.x, puck.y]), (n, 2))
        else:
            g[3] = gn
            xs: list[float] = []
            ys: list[float] = []
            puck.advance_stacked(g, xs, ys)
            xy = np.empty((n, 2))
            xy[:, 0] = xs
            xy[:, 1] = ys

        # commit state
        # monotone: |end − start| (six floats: plain Python is cheaper than numpy, and sums in the same order)
        travel = sum(abs(a - b) for a, b in zip(pos[-1].tolist(), self.pos_ticks.tolist(), strict=True)) * RAD_PER_TICK
        self.pos_ticks = pos[-1]
        rest_end = rest[-1]
        self._rest_len = rest_end
        self.q, self.qd = q[-1].copy(), 2.0 * (md.lam * m[-1]).real
        t0 = self.t_s
        self._k += n
        if self._wear_per_rad > 0 and travel > 0 and self.wear < 1.0:
            self.wear = min(1.0, self.wear + travel * self._wear_per_rad)
            if abs(self.wear - self._wear_coef) > 1e-4:  # ~1 µm of nominal length: not every chunk
                self._update_rest_coef()
        was = self.buckled
        # neighbour_extension(rest_end).max() > buckle_extension_m, in plain Python (conservatively: the
        # exact latch decides)
        if buckled_any or _max_neighbour_extension(rest_end.tolist()) > sc.buckle_extension_m - 1e-9:
            self.buckled = hsa.update_buckled(rest_end, was, sc)
        if self.buckled is not was and (self.buckled != was).any():
            snapped = self.buckled & ~was
            # how it buckled: a bow of random size and side; a retraction (unbuckled) forgets it
            self._buckle_bias_m = np.where(
                snapped,
                sc.buckle_bias_m * self.rng.standard_normal(6),
                np.where(self.buckled, self._buckle_bias_m, 0.0),
            )
            self._bow = np.where(self.buckled, np.sign(self._buckle_bias_m), 0.0)
            self._bow_ref_m = np.where(snapped, self._actual_lengths(), self._bow_ref_m)
        if self.buckled.tobytes() != _NONE_TRUE:
            self._buckle_step(n * self.h, rest_end, weights)
        # loads (servo currents, heating) are computed when asked for, when a cut strut needs to
        # know which way it is loaded, and about once a sim second for the thermal model
        self._load_args = (rest_end, weights)
        self._loads_fresh = False
        self._thermal_dt_s += n * self.h
        if self._thermal_dt_s >= 1.0 or self._cut_any:
            self._update_loads()
        q[:, 2] = yaw  # the trace's roll, pitch, yaw (the heave is in self.q)
        return RigTrace(t0 + self._times(n), xy, q)

    def _buckle_step(self, dt_s: float, rest_end: np.ndarray, weights: np.ndarray) -> None:
        """Buckled struts snap between their two bowed shapes: with the way the plate moves them (pressed
        shorter, one bows further; drawn longer, less; a reversal within ``snap_band_m`` changes
        nothing), and at random, likelier the harder the strut is loaded."""
        sc = self.cfg.sim.strut
        b = self.buckled
        actual = self._actual_lengths()
        # the hysteron's memory is a play on the strut's length: pressed shorter past its band it snaps
        # to the shorter shape, drawn longer past it to the longer one; in between it keeps its shape
        ref = np.clip(self._bow_ref_m, actual - sc.snap_band_m, actual + sc.snap_band_m)
        bow = np.where(ref < self._bow_ref_m, -1.0, np.where(ref > self._bow_ref_m, 1.0, self._bow))
        self._bow_ref_m = np.where(b, ref, self._bow_ref_m)
        load = self._k_axial * weights * (hsa.effective_lengths(rest_end, b, sc) - actual)
        rate = sc.snap_rate_hz * np.exp(np.minimum(np.abs(load) / sc.snap_load_n, 20.0))
        snap = b & (self.rng.random(6) < 1.0 - np.exp(-rate * dt_s))
        bow = np.where(snap, -bow, bow)
        flipped = b & (bow != self._bow)
        if flipped.any():
            self.snaps += int(flipped.sum())
        self._bow = np.where(b, bow, 0.0)
        self._buckle_bias_m = self._bow * np.abs(self._buckle_bias_m)

    def _actual_lengths(self) -> np.ndarray:
        return self.L0 + self.J @ self.q

    def _update_loads(self) -> None:
        if self._loads_fresh:
            return
        self._loads_fresh = True
        rest_len, weights = self._load_args
        sc = self.cfg.sim.strut
        # compression positive: the strut wants to be longer than the plate lets it be
        force_n = self._k_axial * weights * (rest_len - self._actual_lengths())
        force_n += sc.plate_mass_kg * G_MPS2 / 6.0
        # a cut strut's weaker pull switches with the load's sign; the band keeps it from chattering
        self._in_tension = np.where(self._in_tension, force_n < _TENSION_BAND_N, force_n < -_TENSION_BAND_N)
        torque_nm = force_n * self._rate
        amps = np.where(self._torque, torque_nm / _KT_NM_PER_A, 0.0)
        self._current_ma = self.direction * (
            amps * 1000.0 + np.where(self._torque, _IDLE_MA, 0.0) * np.sign(amps)
        )
        # the housing's time constant is minutes: integrate it about once a sim second
        if self._thermal_dt_s >= 1.0:
            t_ss = _AMBIENT_C + _THERMAL_C_PER_A2 * amps**2
            self._temp_c += (t_ss - self._temp_c) * (1.0 - math.exp(-self._thermal_dt_s / _THERMAL_TAU_S))
            self._thermal_dt_s = 0.0
            hot = self._temp_c > _OVERHEAT_C
            if hot.any():
                self._hw_error[hot] |= HW_OVERHEAT
                self._torque[hot] = False

    # ----- truth ------------------------------------------------------------------------------

    def truth(self) -> RigTruth:
        roll, pitch, heave = (float(v) for v in self.q)
        yaw = self.params.yaw_per_tilt * math.hypot(roll, pitch)
        pk = self.puck
        return RigTruth(
            t_s=self.t_s,
            puck_xy_m=np.array([pk.x, pk.y]),
            puck_vel_mps=np.array([pk.vx, pk.vy]),
            plate_rpy_rad=np.array([roll, pitch, yaw]),
            plate_rate_rps=self.qd[:2].copy(),
            plate_z_m=self.geometry.height_m + heave,
            strut_len_m=self._actual_lengths(),
            strut_rest_len_m=self._rest_len.copy(),
            servo_ticks=self.present_ticks(),
            buckled=self.buckled.copy(),
            cut=self.cut_stiffness < 1.0,
            wear=self.wear,
            puck_at_rest=pk.at_rest,
            wall_hits=pk.wall_hits,
        )
