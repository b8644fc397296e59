"""Typed, frozen configuration loaded from TOML, with presets for the paper's two tasks (Table II).

``load_config(preset, path, overrides)`` starts from the preset (files in
``shared/presets/``), merges a user TOML file on top, then dotted overrides
(``{"learner.samples": 512}``). Unknown keys, keys that were removed and
out-of-range values are errors that name the key (``ConfigError``).

The library defaults are the recommended settings; the presets ``center``
(``DEFAULT_PRESET``, what every command starts from) and ``arbitrary`` are the
two tasks of Table II with them, sized for a small CPU; ``paper`` and
``paper-arbitrary`` are Table II as written, for comparison.

Units are in field names (``_m``, ``_rad``, ``_hz``, ``_s``) or comments.
Sections are owned by the service named in their docstring.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import msgspec
from msgspec import Meta

PosFloat = Annotated[float, Meta(gt=0)]
NonNegFloat = Annotated[float, Meta(ge=0)]
UnitFloat = Annotated[float, Meta(ge=0, le=1)]
PosInt = Annotated[int, Meta(gt=0)]
NonNegInt = Annotated[int, Meta(ge=0)]

DEG = math.pi / 180.0

Algo = Literal["mppi", "maxdiff", "sac", "pd"]
TaskName = Literal["center", "arbitrary"]
ALGOS: tuple[str, ...] = get_args(Algo)
TASKS: tuple[str, ...] = get_args(TaskName)
#: the planners over a learned model (services/learner/mbrl.py): NN-MPPI and MaxDiff
MODEL_BASED_ALGOS: tuple[str, ...] = ("mppi", "maxdiff")
#: the preset every entry point starts from unless asked for another (just up, run start, train, services)
DEFAULT_PRESET = "center"
#: the observation dims of MaxDiff's log det: the puck's position and velocity, the part that should
#: diffuse (x, y, ẋ, ẏ); the planning horizon must exceed their number
MAXDIFF_EXPLORE_DIMS = (0, 1, 2, 3)


class ConfigError(ValueError):
    """A configuration problem, with the offending key in the message."""


class _Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    pass


class BusConfig(_Section):
    """Zenoh endpoints and the rig namespace (all services)."""

    rig: str = "sim"  # key-expression namespace: softstewart/<rig>/...
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)  # the router's
    # zenoh config file or lab profile directory (auth, access control) applied before the endpoints above
    zenoh_config: str = ""


class GeometryConfig(_Section):
    """Rigid Stewart model of the platform (the paper's geometric model) and the plate."""

    base_radius_m: PosFloat = 0.11  # strut attachment circle on the base
    top_radius_m: PosFloat = 0.10  # strut attachment circle under the top plate
    base_half_angle_rad: Annotated[float, Meta(gt=0, lt=1.0)] = 15 * DEG  # half the angle between a base pair
    top_half_angle_rad: Annotated[float, Meta(gt=0, lt=1.0)] = 15 * DEG
    plate_side_m: PosFloat = 0.24  # regular hexagon side (= circumradius)
    puck_radius_m: PosFloat = 0.025  # 5 cm ring


class ServoCalib(_Section):
    """One servo + HSA strut: linear extension assumption L = nominal + rate * angle."""

    id: Annotated[int, Meta(ge=0, le=252)] = 1
    neutral_ticks: Annotated[int, Meta(ge=-1_048_575, le=1_048_575)] = 2048
    nominal_len_m: PosFloat = 0.136  # Table I, new HSA
    ext_rate_m_per_rad: PosFloat = 0.0123  # Table I, new HSA (12.3 mm/rad)
    direction: Literal[-1, 1] = 1  # +1: positive rotation extends the strut


def _default_servos() -> tuple[ServoCalib, ...]:
    return tuple(ServoCalib(id=i + 1, direction=1 if i % 2 == 0 else -1) for i in range(6))


class ActuationConfig(_Section):
    """Command → tilt → IK → ticks chain and its safety limits (actuation; shared with the sim)."""

    tilt_max_rad: Annotated[float, Meta(gt=0, le=0.35)] = 8 * DEG  # |action| = 1 ↦ this tilt
    tilt_rate_max_rad_s: PosFloat = 2.0  # slew limit on commanded roll/pitch
    smoothing: UnitFloat = 0.3  # weight of the previous command (Table II: 0.3 centre, 0.7 arbitrary)
    command_timeout_s: PosFloat = 0.2  # no fresh command for this long → hold level
    state_timeout_s: PosFloat = 0.5  # invalid state for this long → hold level
    state_age_max_s: PosFloat = 0.3  # a command from a State that arrived longer ago is refused (learner: 0.2 + a plan)
    bus_watchdog_ms: Annotated[int, Meta(ge=0, le=2540)] = 100  # servos stop if actuation goes quiet this long; 0: off
    servos: tuple[ServoCalib, ...] = msgspec.field(default_factory=_default_servos)
    port: str = ""  # serial device; empty → must be given on the command line
    baud: PosInt = 1_000_000
    telemetry_hz: PosFloat = 10.0
    profile_velocity: NonNegInt = 0  # 0 = the servo's maximum
    buckle_servo_ids: tuple[int, ...] = (1, 3, 5)  # three of six
    buckle_offset_rad: float = 240 * DEG  # paper: neutral points extended by 240°
    tick_limit: Annotated[int, Meta(gt=0, le=1_048_575)] = 16_384  # |goal - neutral| cap, ticks
    status_timeout_ms: PosFloat = 50.0  # least wait for a servo's status packet (the SDK assumes a 16 ms USB latency)
    bus_failures_to_fault: PosInt = 10  # consecutive failed bus reads/writes before torque off and a fault


class RewardConfig(_Section):
    """How Eq. 4's action term is kept finite at the setpoint; the rest of the reward is the paper's
    (weights and normalisation are constants in shared/reward.py)."""

    # ε in Eq. 4, in normalised units: 0.5 is an L1 distance of 10 cm, where a full action's cost
    # meets the position cost across the plate
    eps: PosFloat = 0.5
    # "floor" divides Eq. 4 by max(|Δx|+|Δy|, ε), so the setpoint is the best place to rest; "add" (the
    # paper's) by |Δx|+|Δy|+ε, which pays a jittering planner to rest the puck off the setpoint
    eps_mode: Literal["add", "floor"] = "floor"


class TaskConfig(_Section):
    """The task and its step-indexed schedule, counted in control steps (Table II; supervisor)."""

    name: TaskName = "center"  # centre balancing (corner releases) or arbitrary setpoints (the 98-point grid)
    control_hz: PosFloat = 10.0  # Table II action frequency
    train_steps: PosInt = 10_000  # length of the single-shot run
    steps_per_setpoint: NonNegInt = 0  # Table II; 0: the fixed setpoint at the centre
    curriculum_steps: NonNegInt = 0  # Algorithm 1: the setpoint radius reaches curriculum_radius_m at this step
    curriculum_min_frac: UnitFloat = 0.1  # Algorithm 1's λ₀: the first setpoints' radius as a fraction of the full one
    curriculum_radius_m: PosFloat = 0.18  # R: setpoints stay this far from the centre (walls minus puck)
    eval_steps_per_setpoint: PosInt = 300  # Table II
    eval_skip_s: NonNegFloat = 0.0  # left out of the metrics at the start of each setpoint (the paper: 3 s, arbitrary)
    eval_grid_points: PosInt = 98  # setpoints of the grid evaluation (the paper's 98; fewer for smoke runs)
    # a burst of smooth random tilt, burst_steps long, every burst_every_steps training steps (0: none):
    # each throws the puck out and the planner brings it back, the reset-free stand-in for a corner release
    burst_every_steps: NonNegInt = 250
    burst_steps: NonNegInt = 20

class PuckConfig(_Section):
    """Puck on the plate (sim)."""

    mass_kg: PosFloat = 0.05
    k_accel: Annotated[float, Meta(gt=0, le=1.0)] = 0.8  # a = k g sin(tilt); 5/7 rolling .. 1 sliding
    mu_static: NonNegFloat = 0.035  # dead zone: tan(tilt) < mu_static → stays put (~2°)
    mu_kinetic: NonNegFloat = 0.025
    rolling_resistance: NonNegFloat = 0.004  # Crr (dimensionless)
    restitution: UnitFloat = 0.5  # wall normal restitution
    wall_friction: UnitFloat = 0.1  # tangential velocity loss at a wall impact
    com_height_m: NonNegFloat = 0.006  # centre of mass above the plate's pivot plane, m: the plate's angular acceleration pushes it (half a 12 mm puck)


class StrutConfig(_Section):
    """HSA struts and servos (sim)."""

    natural_hz: PosFloat = 12.0  # plate tilt mode
    damping_ratio: Annotated[float, Meta(gt=0, lt=1.0)] = 0.15  # lightly damped: fast commands ring
    servo_rate_rad_s: PosFloat = 46 * 2 * math.pi / 60  # XM430 no-load at 12 V
    servo_kp_per_s: PosFloat = 100.0  # servo position-loop bandwidth, 1/s
    tilt_gain: PosFloat = 0.88  # the struts' bending resistance alone (no ball joints): achieved/commanded tilt of a stiff-strut plate
    roll_pitch_coupling: float = 0.08  # pitch leaks into roll and back
    yaw_per_tilt: float = 0.05  # rad of yaw per rad of tilt magnitude
    tilt_offset_rad: tuple[float, float] = (0.003, -0.002)  # the plate is never quite level
    wear: UnitFloat = 0.0  # 0 new → 1 worn (Table I: 136 → 124 mm, 12.3 → 13.8 mm/rad)
    new_nominal_len_m: PosFloat = 0.136  # Table I, the physical HSA (the chain's calibration may differ)
    new_ext_rate_m_per_rad: PosFloat = 0.0123
    worn_nominal_len_m: PosFloat = 0.124  # Table I, after ~80 h
    worn_ext_rate_m_per_rad: PosFloat = 0.0138
    worn_stiffness: Annotated[float, Meta(gt=0, le=1.0)] = 0.8  # worn HSAs are softer
    # wear accumulates with servo travel: Table I's "worn" is ~80 h of use; a servo's mean speed in
    # that use (rad/s, measured on training-like commands, docs/sim-model.md) turns hours into travel
    worn_after_h: PosFloat = 80.0  # Table I
    use_speed_rad_s: PosFloat = 1.5  # mean |servo speed| in use, rad/s: the PID from a corner 0.9, exploration 2.4
    wear_time_scale: NonNegFloat = 1.0  # ages the struts this many times faster (0: wear stays put)
    # the HSA's extension per radian falls toward the ends of its travel (the auxetic lattice reaches
    # its maximum extension at a phase angle, Lipton et al. 2018): a cubic that flattens at these angles
    stroke_end_ext_rad: PosFloat = 4.5  # servo angle past neutral where extension saturates, rad
    stroke_end_con_rad: PosFloat = 3.5  # ...and where contraction does (the lattice closes), rad
    # rate-independent hysteresis (Prandtl-Ishlinskii: three play operators on the extension)
    hysteresis_m: NonNegFloat = 0.0008  # full loop width in strut length, m (~7 % of a rad's extension)
    # viscoelastic creep (standard linear solid): this fraction of a length change arrives late
    creep_frac: Annotated[float, Meta(ge=0, lt=1.0)] = 0.08
    creep_tau_s: PosFloat = 2.0  # ...with this time constant, s
    # the struts bend harder the further the plate tilts (clamped ends, no ball joints): the achieved
    # tilt falls by this fraction per rad² of tilt
    bend_stiffening_per_rad2: NonNegFloat = 3.0
    # buckling: a strut extended this far past the mean of its two neighbours snaps into a buckled
    # state and stays there until retracted below unbuckle_extension_m (hysteresis)
    buckle_extension_m: PosFloat = 0.02
    unbuckle_extension_m: PosFloat = 0.008
    buckled_slope: UnitFloat = 0.1  # fraction of further extension a buckled strut still passes on
    buckled_stiffness: Annotated[float, Meta(gt=0, le=1.0)] = 0.15  # relative axial stiffness
    buckle_noise_m: NonNegFloat = 0.002  # load-dependent jitter of a buckled strut (1 sigma, 0.2 s correlation)
    buckle_bias_m: NonNegFloat = 0.01  # how it buckled: a length bias drawn at each snap (1 sigma)
    # a buckled strut's two bowed shapes (± its bias): pressed shorter by more than this since it was
    # last drawn longer, it snaps to the shorter one, and the other way round (a hysteron), m
    snap_band_m: PosFloat = 0.002
    # and at random: rate = snap_rate_hz · exp(|load| / snap_load_n)
    snap_rate_hz: NonNegFloat = 0.01  # Hz at no load (a few snaps a minute among three loaded struts)
    snap_load_n: PosFloat = 2.0  # N: each 2 N of load makes a snap e times likelier
    cut_servo_ids: tuple[int, ...] = (2, 4, 6)  # which struts `break` cuts by default
    cut_stiffness: tuple[float, ...] = (0.45, 0.3, 0.2)  # relative stiffness of each cut strut
    cut_tension_ratio: UnitFloat = 0.5  # a cut strut pulls weaker than it pushes
    cut_sag_m: float = -0.003  # a cut strut's rest length changes
    # cut helices open up when pushed: a cut HSA passes on less of an extension than of a retraction,
    # so + and - tilts differ (the paper: "reduced and asymmetrical bending stiffness")
    cut_extension_transmission: UnitFloat = 0.3
    cut_contraction_transmission: UnitFloat = 0.8
    cut_bending: UnitFloat = 0.6  # a cut strut's share of the bending resistance, relative to intact
    limp_stiffness: Annotated[float, Meta(gt=0, le=1.0)] = 0.3  # torque off: the HSA back-drives
    limp_tau_s: PosFloat = 0.3  # torque off: relaxation toward the neutral angle
    axial_stiffness_n_per_m: PosFloat = 3000.0  # one intact HSA (for the servo current)
    plate_mass_kg: PosFloat = 0.6


class MeasurementConfig(_Section):
    """Webcam-like measurement of the sim state (sim's env; perception does the real thing)."""

    pos_noise_m: NonNegFloat = 0.001
    tilt_noise_rad: NonNegFloat = 0.004
    delay_s: NonNegFloat = 0.04
    vel_filter_hz: PosFloat = 8.0  # low-pass on finite-difference velocity
    rate_hz: PosFloat = 60.0  # camera frames per second


class SpreadConfig(_Section):
    """How far a randomised plant (sim.plant = "randomised") departs from the nominal one, per seed (sim).

    Each draw is uniform in ±the value (fractions of the nominal unless a unit is named); sources and
    reasoning in docs/sim-model.md.
    """

    stiffness_frac: UnitFloat = 0.2  # HSA axial stiffness (printing variation; mode frequency goes with its root)
    damping_frac: UnitFloat = 0.3  # damping ratio
    friction_frac: UnitFloat = 0.3  # puck μs, μk, rolling resistance (surface dust and wear)
    tilt_gain: NonNegFloat = 0.06  # kinematic residual: ± on the bending tilt gain
    coupling: NonNegFloat = 0.06  # ± on the roll/pitch coupling
    yaw_frac: UnitFloat = 0.5  # yaw per tilt
    level_offset_rad: NonNegFloat = 0.006  # ± level offset per axis, rad (~0.35°: an assembled plate)
    strut_len_m: NonNegFloat = 0.002  # ± per-strut nominal length, m (a print's tolerance)
    strut_rate_frac: UnitFloat = 0.05  # per-strut extension per radian
    hysteresis_frac: UnitFloat = 0.5  # loop width
    creep_frac: UnitFloat = 0.5  # creep fraction
    latency_s: NonNegFloat = 0.03  # camera delay: nominal + U(0, this), s
    cam_scale_frac: UnitFloat = 0.02  # tag-to-plate scale error
    cam_rotation_rad: NonNegFloat = 0.015  # ± rotation of the camera's plate frame, rad
    cam_offset_m: NonNegFloat = 0.002  # ± puck position offset per axis, m
    cam_tilt_bias_rad: NonNegFloat = 0.003  # ± plate roll/pitch bias per axis, rad


class SimConfig(_Section):
    """The simulated rig (sim)."""

    physics_hz: Annotated[float, Meta(ge=1000)] = 1000.0
    seed: int = 0
    # "randomised": each seed draws its own plant within sim.spread (training and evaluation);
    # "nominal": exactly the configured plant (tests, the PID's tuning)
    plant: Literal["randomised", "nominal"] = "randomised"
    spread: SpreadConfig = SpreadConfig()
    puck: PuckConfig = PuckConfig()
    strut: StrutConfig = StrutConfig()
    measurement: MeasurementConfig = MeasurementConfig()
    start_xy_m: tuple[float, float] = (0.0, 0.0)
    real_time_factor: NonNegFloat = 1.0  # sim serve: 1 = real time, 0 = as fast as possible


class CameraConfig(_Section):
    """Camera source and intrinsics (perception; the sim renders with the same model)."""

    source: str = "zenoh"  # zenoh | opencv:INDEX | opencv:PATH
    width: PosInt = 1280
    height: PosInt = 720
    fps: PosFloat = 60.0
    exposure: float = -1.0  # opencv CAP_PROP_EXPOSURE; -1 leaves auto
    fourcc: str = "MJPG"  # webcam pixel format (USB webcams reach 720p60 only compressed); "" = driver default
    fx: PosFloat = 900.0
    fy: PosFloat = 900.0
    cx: float = 640.0
    cy: float = 360.0
    calibration_file: str = ""  # OpenCV YAML/JSON with camera_matrix and dist_coeffs; empty: use fx..cy
    height_above_base_m: PosFloat = 0.75  # sim: camera above the base plate, looking down
    top_tag_id: NonNegInt = 0
    base_tag_id: NonNegInt = 1
    top_tag_size_m: PosFloat = 0.06  # black edge length
    base_tag_size_m: PosFloat = 0.06
    # Where the tags sit. The top tag is on a tab beyond the plate's +x corner, outside the walls,
    # so the puck never hides it; the base tag is beside the plate where the top plate cannot cover it.
    # keep the top tag well off the optical axis: seen head-on, a small tag's tilt is ambiguous (degrees of error)
    top_tag_xy_m: tuple[float, float] = (0.285, 0.0)  # tag centre in the plate frame (from the plate centre)
    top_tag_above_plate_m: float = 0.0  # tag surface above the plate surface (mount thickness)
    base_tag_xy_m: tuple[float, float] = (-0.40, 0.0)  # tag centre in the base frame
    puck_above_plate_m: NonNegFloat = 0.02  # the puck's visible rim circle above the plate surface
    noise_std: NonNegFloat = 2.0  # sim: sensor noise, grey levels (1 sigma)
    mount_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)  # sim: camera mount misalignment
    mount_xy_m: tuple[float, float] = (0.0, 0.0)  # sim: camera offset from above the base centre


class PerceptionConfig(_Section):
    """Tag and puck detection (perception)."""

    quad_decimate: PosFloat = 2.0
    # the whole-frame search's decimation (its hits are then refined in a window at quad_decimate):
    # a lost tag is found again within one frame period on a slow core, the tags still large enough to decode
    search_decimate: PosFloat = 5.0
    nthreads: PosInt = 1
    quad_sigma: NonNegFloat = 0.0  # Gaussian blur before quad detection (apriltag)
    decode_sharpening: NonNegFloat = 0.25
    max_hamming: NonNegInt = 1  # reject tag decodes with more corrected bits
    min_decision_margin: NonNegFloat = 20.0  # reject weak tag decodes
    tag_roi_margin_px: PosInt = 40  # search a tag this far around its last corners first (it moves < 10 px a frame)
    tag_hold_s: NonNegFloat = 0.1  # a lost tag's last pose stands in for this long (then plate invalid)
    base_tag_every_n: PosInt = 3  # the base is fixed under the camera: re-measure its tag every n-th frame
    puck_search_px: PosInt = 80  # search window half-size around the last puck
    puck_radius_tol: Annotated[float, Meta(gt=0, lt=1)] = 0.2  # accepted rim radius: expected ± this fraction
    hough_edge_threshold: PosFloat = 120.0  # Canny high threshold (HoughCircles param1)
    hough_min_score: Annotated[float, Meta(gt=0, le=1)] = 0.75  # HOUGH_GRADIENT_ALT circle perfectness (param2)
    vel_filter_hz: PosFloat = 8.0  # low-pass cutoff on the finite-difference puck velocity
    tag_residual_max_px: PosFloat = 1.0  # a tag whose corners miss its fitted pose by more (RMS) is not trusted
    reach_tol_m: PosFloat = 0.010  # measured pose's strut lengths vs the commanded tilt's, m: twice a clean frame's deviation
    puck_contrast_min: PosFloat = 40.0  # grey levels the puck's bright ball must stand above its dark rim


class LearnerConfig(_Section):
    """The agent (learner): Table II's sizes for NN-MPPI, MaxDiff and SAC; their fixed constants
    live beside the algorithms (services/learner/)."""

    algo: Algo = "maxdiff"
    seed: int = 0  # seeds the agent, the sim and the curriculum
    lr: PosFloat = 3e-4  # Table II, every algorithm
    batch_size: PosInt = 128  # Table II; learning starts once the buffer holds one batch
    updates_per_step: PosInt = 5  # NN-MPPI / MaxDiff: model gradient steps per control step
    # NN-MPPI / MaxDiff
    samples: NonNegInt = 4096  # Table II's K; 0: the largest K that holds the control period here (services/learner/budget.py)
    horizon: PosInt = 20  # Table II
    temperature: PosFloat = 0.1  # Table II's MPPI λ
    # the planner's noise (not in Table II; the MaxDiff authors' code uses 0.3-0.5): at 0.5 the puck
    # goes far now and then in training, so the model learns to damp fast motion there
    noise_std: PosFloat = 0.5
    model_hidden: tuple[int, ...] = (200, 200)  # Table II's model layers
    alpha: NonNegFloat = 0.1  # Table II's MaxDiff α (held for the first half of training, then decays)
    # α per unit of each plan's score spread ("std"), so the entropy bonus weighs the same whatever the
    # scores' scale, or per score unit as the paper's ("score") (services/learner/maxdiff.py)
    alpha_units: Literal["score", "std"] = "std"
    # SAC
    sac_hidden: tuple[int, ...] = (256, 256)  # Table II's policy layers
    checkpoint_every_steps: PosInt = 1000  # control steps between checkpoints


class ComputeConfig(_Section):
    """Where and how the learner computes (machine-side: a run's results should not depend on it)."""

    device: str = "cpu"  # cpu | cuda | cuda:N
    threads: NonNegInt = 0  # torch intra-op threads; 0 leaves torch's default (one per core)
    plan_workers: PosInt = 1  # CPU: threads the planner splits its samples over (>1: each single-threaded)
    plan_chunk_rows: NonNegInt = 0  # CPU: rows per chunk the workers pull (0: one chunk per worker)
    # the planner's arithmetic; "auto" times fp32 and bf16 on the model's shapes at start and
    # keeps the faster one that agrees with fp32 (services/learner/precision.py)
    precision: Literal["auto", "fp32", "bf16"] = "auto"


class SupervisorConfig(_Section):
    """Run lifecycle and watchdogs (supervisor)."""

    fault_at_step: NonNegInt = 0  # 0: no scheduled fault
    fault_kind: Literal["buckle", "cut", "wear"] = "buckle"  # what fault_at_step injects
    watched: tuple[str, ...] = ("sim", "perception", "actuation", "learner")  # services whose loss pauses the run
    runs_dir: str = "runs"  # where run directories go
    eval_after_train: bool = True  # run the task's evaluation protocol when training ends, then stop

class LearnerServiceConfig(_Section):
    """The learner service's control and training loops (learner service)."""

    state_max_age_s: PosFloat = 0.2  # a State older than this (wall clock) is stale: the learner holds
    schedule_max_age_s: PosFloat = 1.0  # no Schedule for this long: the supervisor is gone, hold
    stats_period_s: PosFloat = 1.0  # LearnerStats publication period (wall clock)
    checkpoint_dir: str = ""  # empty: <supervisor.runs_dir>/<run_id>/learner
    max_update_debt: PosInt = 2  # the training thread never owes more update() calls than this


class PIDConfig(_Section):
    """The PID baseline's gains (shared.controllers.PIDController), tuned once on the nominal intact plant.

    bench/tune_pid.py measures the puck's response to tilt commands and prints these; the controller
    reads nothing from the simulator.
    """

    accel_per_rad: PosFloat = 6.312  # measured puck acceleration per rad of commanded tilt, m/s² (tune_pid)
    stiction_mps2: NonNegFloat = 0.245  # measured acceleration friction takes (the fit's intercept), m/s²
    kp_per_s2: NonNegFloat = 3.5  # commanded acceleration per m of error, 1/s² (tune_pid's grid)
    kd_per_s: NonNegFloat = 3.08  # commanded deceleration per m/s of puck velocity, 1/s (tune_pid's grid)
    ki_per_s3: NonNegFloat = 1.5  # acceleration per m·s of accumulated error, 1/s³ (beats static friction)
    i_limit_m_s: NonNegFloat = 0.02  # clamp on the accumulated error, m·s
    i_zone_m: NonNegFloat = 0.04  # the integral accumulates only this close to the setpoint, m
    stiction_band_m: PosFloat = 0.01  # the friction compensation ramps in over this distance, m
    vel_blend: UnitFloat = 0.5  # weight of the observation's velocity against the controller's own difference


class Config(_Section):
    """Everything a run needs; one TOML file with one table per section."""

    preset: str = DEFAULT_PRESET  # the preset it was loaded from (written into every run's config.toml)
    bus: BusConfig = BusConfig()
    geometry: GeometryConfig = GeometryConfig()
    actuation: ActuationConfig = ActuationConfig()
    reward: RewardConfig = RewardConfig()
    task: TaskConfig = TaskConfig()
    sim: SimConfig = SimConfig()
    camera: CameraConfig = CameraConfig()
    perception: PerceptionConfig = PerceptionConfig()
    learner: LearnerConfig = LearnerConfig()
    compute: ComputeConfig = ComputeConfig()
    pid: PIDConfig = PIDConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    learner_service: LearnerServiceConfig = LearnerServiceConfig()


PRESETS = ("center", "arbitrary", "paper", "paper-arbitrary")

#: keys that were removed, and what took their place: an old config naming one fails with this
REMOVED_KEYS = {
    "learner.warmup_steps": "deleted: the warm-up phase is gone (task.burst_every_steps keeps random tilt)",
    "learner.warmup_std": "deleted: the random tilt's std is a constant (services/learner/random_tilt.py)",
    "learner.warmup_beta": "deleted: the random tilt's correlation is a constant (services/learner/random_tilt.py)",
    "learner.burst_every_steps": "moved to task.burst_every_steps",
    "learner.burst_steps": "moved to task.burst_steps",
    "learner.train_nice": "deleted: the training thread runs at the normal priority",
    "learner.weight_decay": "deleted: a constant of the model's optimiser (services/learner/mbrl.py)",
    "learner.buffer_capacity": "deleted: the replay buffer holds the whole run (task.train_steps)",
    "learner.learning_starts": "deleted: learning starts once the buffer holds learner.batch_size",
    "learner.noise_beta": "deleted: the planner noise's AR(1) correlation is MPPI's constant",
    "learner.value_gamma": "deleted: Table II's γ = 0.95 is a constant (services/learner/mbrl.py)",
    "learner.explore_dims": "deleted: MaxDiff's exploration dims are a constant (services/learner/mbrl.py)",
    "learner.sac_reward_scale": "deleted: Table II's constant (services/learner/sac.py)",
    "learner.sac_tau": "deleted: Table II's constant (services/learner/sac.py)",
    "learner.sac_gamma": "deleted: Table II's constant (services/learner/sac.py)",
    "learner.sac_updates_per_step": "deleted: SAC takes one gradient step per control step (services/learner/sac.py)",
    "reward.a": "deleted: Eq. 1's weights are constants (shared/reward.py)",
    "reward.b": "deleted: Eq. 1's weights are constants (shared/reward.py)",
    "reward.c": "deleted: Eq. 1's weights are constants (shared/reward.py)",
    "reward.pos_scale": "deleted: Eq. 2's factor 5 is a constant (shared/reward.py)",
    "reward.vel_scale": "deleted: the velocity normalisation is a constant (shared/reward.py)",
    "task.lambda0": "renamed task.curriculum_min_frac",
    "task.eval_protocol": "deleted: the task decides it (center: corners, arbitrary: grid)",
    "task.eval_settled_s": "deleted: a constant, the paper's last 10 s (services/supervisor/evaluation.py)",
    "task.eval_wall_margin_m": "deleted: a constant (services/supervisor/evaluation.py)",
    "task.eval_level_s": "deleted: a constant (services/supervisor/evaluation.py)",
    "supervisor.eval_steps_per_setpoint": "deleted: task.eval_steps_per_setpoint (or run start --eval-steps)",
    "supervisor.alpha_hold_frac": "deleted: α holds for the paper's first half (services/supervisor/schedules.py)",
    "supervisor.alpha_decay": "deleted: α decays along a half cosine (services/supervisor/schedules.py)",
    "supervisor.liveness_grace_s": "deleted: a constant of the watchdog (services/supervisor/watchdog.py)",
    "supervisor.rpc_timeout_s": "deleted: a constant of the bus requests (shared/bus.py)",
    "supervisor.schedule_hz": "deleted: a constant of the supervisor (services/supervisor/service.py)",
    "learner.device": "moved to compute.device",
    "learner.threads": "moved to compute.threads",
    "learner.plan_workers": "moved to compute.plan_workers",
    "learner.plan_chunk_rows": "moved to compute.plan_chunk_rows",
    "learner.temperature_units": "deleted: λ is in score units, the paper's",
    "learner.objective": "deleted: rollouts score the value head over the horizon (the MaxDiff authors' code)",
    "learner.keep_nominal": "deleted: every sample is perturbed",
    "learner.obs_std_floor": "deleted: the model standardises by the replay buffer's running std alone",
}


def preset_name(preset: str | None = None, task: str | None = None) -> str:
    """The preset a command starts from: the one asked for, else the task's, else DEFAULT_PRESET.

    ``paper`` with the arbitrary task is the paper's arbitrary column (``paper-arbitrary``).
    """
    if not preset:
        return task or DEFAULT_PRESET
    if preset == "paper" and task == "arbitrary":
        return "paper-arbitrary"
    return preset


def _removed(data: dict, where: str) -> None:
    for key, why in REMOVED_KEYS.items():
        section, _, leaf = key.partition(".")
        if isinstance(data.get(section), dict) and leaf in data[section]:
            raise ConfigError(f"{where}: `{key}` is no longer a setting ({why})")


def _merge(base: dict, over: dict, path: str = "") -> dict:
    out = dict(base)
    for k, v in over.items():
        here = f"{path}.{k}" if path else k
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v, here)
        else:
            out[k] = v
    return out


def _convert(data: dict, where: str) -> Config:
    _removed(data, where)
    try:
        return msgspec.convert(data, Config, strict=False)
    except msgspec.ValidationError as e:
        # msgspec says "... - at `$.sim.puck.mu_static`": turn $ into a TOML-ish key
        msg = str(e).replace("`$.", "`").replace("`$`", "`(top level)`")
        raise ConfigError(f"{where}: {msg}") from None


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def preset_dict(name: str) -> dict:
    """The preset's TOML as a dict (presets may include others with ``base = "name"``)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    text = resources.files("shared.presets").joinpath(f"{name}.toml").read_text()
    data = tomllib.loads(text)
    base = data.pop("base", None)
    data["preset"] = name
    out: dict = {}
    for b in [base] if isinstance(base, str) else base or []:  # bases merge in order, then this file
        out = _merge(out, preset_dict(b))
    return _merge(out, data)


def _dotted(overrides: dict[str, Any]) -> dict:
    out: dict = {}
    for key, value in overrides.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def load_config(
    preset: str = DEFAULT_PRESET,
    path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> Config:
    """Preset, then a TOML file, then dotted overrides; validated as a whole."""
    data = _merge(msgspec.to_builtins(Config()), preset_dict(preset))
    where = f"preset {preset!r}"
    if path is not None:
        user = _read_toml(Path(path))
        if "preset" in user:
            preset_name = user.pop("preset")
            data = _merge(msgspec.to_builtins(Config()), preset_dict(preset_name))
        data = _merge(data, user)
        where = str(path)
    if overrides:
        data = _merge(data, _dotted(overrides))
        where += " + overrides"
    cfg = _convert(data, where)
    _check(cfg, where)
    return cfg


def _check(cfg: Config, where: str) -> None:
    """Cross-field checks msgspec constraints cannot express."""
    servos = cfg.actuation.servos
    if len(servos) != 6:
        raise ConfigError(f"{where}: `actuation.servos` must list 6 servos, got {len(servos)}")
    if len({s.id for s in servos}) != 6:
        raise ConfigError(f"{where}: `actuation.servos` ids must be distinct")
    if cfg.task.name == "arbitrary" and cfg.task.steps_per_setpoint == 0:
        raise ConfigError(f"{where}: `task.steps_per_setpoint` must be > 0 for the arbitrary task")
    t = cfg.task
    if t.burst_every_steps and not 0 < t.burst_steps < t.burst_every_steps:
        raise ConfigError(
            f"{where}: `task.burst_steps` ({t.burst_steps}) must be > 0 and below "
            f"`task.burst_every_steps` ({t.burst_every_steps})"
        )
    if cfg.learner.algo == "maxdiff" and cfg.learner.horizon <= len(MAXDIFF_EXPLORE_DIMS):
        raise ConfigError(
            f"{where}: `learner.horizon` ({cfg.learner.horizon}) must exceed MaxDiff's "
            f"{len(MAXDIFF_EXPLORE_DIMS)} exploration dims for its covariance"
        )


def replace(cfg: Config, **overrides: Any) -> Config:
    """Dotted overrides on an existing config (``replace(cfg, **{"learner.samples": 64})``)."""
    data = _merge(msgspec.to_builtins(cfg), _dotted(overrides))
    out = _convert(data, "overrides")
    _check(out, "overrides")
    return out


def to_toml(cfg: Config) -> str:
    """The resolved config as TOML (written into every run directory)."""
    return _toml_dump(msgspec.to_builtins(cfg))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_dump(data: dict, prefix: str = "") -> str:
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    arrays: list[tuple[str, list]] = []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, (list, tuple)) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in tables:
        name = f"{prefix}{k}"
        lines.append(f"\n[{name}]")
        lines.append(_toml_dump(v, name + ".").strip("\n"))
    for k, items in arrays:
        name = f"{prefix}{k}"
        for item in items:
            lines.append(f"\n[[{name}]]")
            lines.append(_toml_dump(item, name + ".").strip("\n"))
    return "\n".join(x for x in lines if x != "") + "\n"
