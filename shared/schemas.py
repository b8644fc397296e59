"""Wire messages: every message on the bus is one of these versioned msgspec Structs.

Each Struct is array-like (compact msgpack arrays) and tagged with its name and
version, so a payload of the wrong type fails to decode instead of being
misread. Every message carries ``seq`` (per-publisher counter) and ``stamp_ns``
(publish time, wall clock or sim clock) as its first two fields. Nothing is
pickled on the wire.
"""

from __future__ import annotations

from typing import Literal, get_args

import msgspec


class Msg(msgspec.Struct, array_like=True, tag=True, kw_only=True, omit_defaults=False):
    """Base of every message: ``seq`` then ``stamp_ns``."""

    seq: int = 0
    stamp_ns: int = 0


class State(Msg, tag="state.v1"):
    """Estimated puck and plate state (perception → learner, supervisor, actuation)."""

    capture_stamp_ns: int = 0  # when the camera frame behind this state was captured
    puck_xy_m: tuple[float, float] = (0.0, 0.0)  # relative to the plate centre, plate frame
    puck_vel_mps: tuple[float, float] = (0.0, 0.0)
    plate_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)  # top plate relative to base
    puck_valid: bool = False
    plate_valid: bool = False

    @property
    def valid(self) -> bool:
        return self.puck_valid and self.plate_valid


class Detections(Msg, tag="detections.v1"):
    """What perception saw in one frame, in its (undistorted) pixels (perception → dashboard, bring-up)."""

    capture_stamp_ns: int = 0  # the frame's capture stamp, as in the State made from it
    width: int = 0
    height: int = 0
    tag_ids: tuple[int, ...] = ()  # tags whose pose was used (seen now, or held)
    tag_corners_px: tuple[float, ...] = ()  # 8 per tag, in tag_ids order: (u, v) of its 4 corners
    puck_found: bool = False
    puck_uv_px: tuple[float, float] = (0.0, 0.0)
    puck_radius_px: float = 0.0
    # plate-plane (x, y) in metres at the puck's height → pixel, a 3x3 row-major homography; () without a plate
    plate_to_px: tuple[float, ...] = ()


class _CommandFields(Msg, tag="command.v1"):
    """Roll/pitch command in [-1, 1]^2 (learner or teleop → actuation)."""

    action: tuple[float, float] = (0.0, 0.0)  # [Phi, Theta], normalised roll and pitch
    source: str = "learner"
    state_seq: int = -1  # seq of the State the action was computed from (-1: none)
    state_capture_ns: int = 0  # capture stamp of that state, for end-to-end latency
    run_id: str = ""  # the run the learner acts for ("" from teleop and other operator tools)
    sender: str = ""  # the learner's session identity (its zenoh session id), fixed for its life


class Command(_CommandFields, tag="command.v1", kw_only=True):
    """Roll/pitch command in [-1, 1]^2 (learner or teleop → actuation).

    ``mac`` and ``obs`` came after the first version, so (as in Schedule) they sit after ``seq`` and
    ``stamp_ns`` at the end of the wire array: an older peer's Command decodes with ``mac=""`` and
    ``obs=()``, and an older peer reads ours as before.
    """

    mac: str = ""  # HMAC of every field but stamp_ns under the run's key (shared.runkey); "" when unsealed
    # the observation the action was computed from (9 values, shared.observation), sealed with it: the
    # supervisor records the learner's own view of the step, which no other publisher's State can replace
    obs: tuple[float, ...] = ()


class Setpoint(Msg, tag="setpoint.v1"):
    """Where the puck should be (supervisor → learner)."""

    xy_m: tuple[float, float] = (0.0, 0.0)
    phase: Literal["train", "eval"] = "train"
    index: int = 0  # setpoint number within the phase


class _ScheduleFields(Msg, tag="schedule.v1"):
    """The run's schedule position (supervisor → learner): what the learner should be doing now."""

    run_id: str = ""
    step: int = 0  # control steps since the run started
    phase: Literal["idle", "train", "eval", "paused", "stopped"] = "idle"
    learning: bool = True  # False during evaluation: no updates
    alpha: float = 0.0  # MaxDiff temperature for this step (0 in evaluation)
    curriculum_radius_m: float = 0.0


class Schedule(_ScheduleFields, tag="schedule.v1", kw_only=True):
    """The run's schedule position (supervisor → learner): what the learner should be doing now.

    Fields added after the first version are keyword-only, which puts them after ``seq`` and
    ``stamp_ns`` at the end of the wire array: an older peer reads the message as before, and a
    message from one decodes with their defaults.
    """

    random_tilt: bool = False  # a burst step: the random-tilt actor acts, not the planner
    learner: str = ""  # identity (Command.sender) of the run's learner: the one that fetched its config


FaultKind = Literal["buckle", "cut", "wear", "servo_error", "clear"]
FAULT_KINDS: tuple[str, ...] = get_args(FaultKind)  # the one spelling: CLI, schema, sim and records
# what an operator injects by name (`softstewart fault KIND`); servo_error needs servo ids (`pub fault`)
OPERATOR_FAULTS: tuple[str, ...] = ("buckle", "cut", "wear", "clear")


class Fault(Msg, tag="fault.v1"):
    """A fault to apply (supervisor/CLI → actuation for buckle, → sim for cut, wear and servo errors)."""

    kind: FaultKind = "buckle"
    servo_ids: tuple[int, ...] = ()  # empty: the default three of six
    level: float = 1.0  # for wear: 0 new .. 1 worn (Table I's 80 h)
    error_bits: int = 0  # for servo_error: Dynamixel hardware-error bits (5 = overload)


class ServoTelemetry(Msg, tag="servo_telemetry.v1"):
    """Periodic sync-read of the six servos (actuation → supervisor)."""

    ids: tuple[int, ...] = ()
    position_ticks: tuple[int, ...] = ()
    goal_ticks: tuple[int, ...] = ()
    current_ma: tuple[float, ...] = ()
    temperature_c: tuple[int, ...] = ()
    hw_error: tuple[int, ...] = ()
    torque_on: bool = False
    holding_level: bool = False  # True when safety is holding the plate level


class Frame(Msg, tag="frame.v1"):
    """A grayscale camera frame (sim → perception)."""

    capture_stamp_ns: int = 0
    width: int = 0
    height: int = 0
    encoding: Literal["mono8"] = "mono8"
    data: bytes = b""  # row-major uint8, width*height bytes


class SimTruth(Msg, tag="sim_truth.v1"):
    """Ground truth from the simulator, for tests and benchmarks only (sim → anyone)."""

    sim_time_ns: int = 0
    puck_xy_m: tuple[float, float] = (0.0, 0.0)
    puck_vel_mps: tuple[float, float] = (0.0, 0.0)
    plate_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_on: tuple[bool, ...] = ()


class Clock(Msg, tag="clock.v1"):
    """The simulator's clock, for services that follow sim time (like ROS's use_sim_time)."""

    sim_time_ns: int = 0


class LearnerStats(Msg, tag="learner_stats.v2"):
    """Learner health and learning progress (learner → supervisor, CLI)."""

    step: int = 0
    mode: Literal["train", "eval", "hold"] = "train"
    plan_ms_p50: float = 0.0
    plan_ms_p99: float = 0.0
    deadline_misses: int = 0
    updates: int = 0
    reward: float = 0.0
    losses: dict[str, float] = {}
    run_id: str = ""  # the run whose agent the learner holds ("" before one)
    sender: str = ""  # the learner's session identity, as in its Commands
    # v2: precision and samples (an array-like message cannot grow compatibly: a v1 peer gets a clear tag error)
    precision: str = ""  # the planner's arithmetic (compute.precision resolved): fp32 or bf16; "" for sac/pd
    samples: int = 0  # the K plans sample now (budget-sized runs: sized at start, smaller if deadlines slip)


class RunEvent(Msg, tag="run_event.v1"):
    """Run lifecycle events (supervisor → recorders, CLI)."""

    run_id: str = ""
    kind: str = ""  # start, pause, resume, stop, eval_start, eval_end, fault, setpoint, service_lost, ...
    step: int = 0
    detail: str = ""


class Release(Msg, tag="release.v1"):
    """Put the puck down at rest at ``xy_m`` (supervisor → sim; evaluation releases).

    Only a simulator can honour this; on the lab rig the supervisor asks the
    operator with an Alert instead.
    """

    run_id: str = ""
    xy_m: tuple[float, float] = (0.0, 0.0)  # plate frame, relative to the plate centre


class Alert(Msg, tag="alert.v1"):
    """Something a human should know: hardware errors, safety holds, dropped services."""

    source: str = ""
    level: Literal["info", "warning", "error"] = "warning"
    message: str = ""


ALL_MESSAGES: tuple[type[Msg], ...] = (
    State,
    Detections,
    Command,
    Setpoint,
    Schedule,
    Fault,
    ServoTelemetry,
    Frame,
    SimTruth,
    Clock,
    LearnerStats,
    RunEvent,
    Release,
    Alert,
)


def to_dict(msg: Msg) -> dict:
    """A message as a JSON-ready dict with field names (the wire form is a compact array)."""
    out = msgspec.to_builtins({f: getattr(msg, f) for f in msg.__struct_fields__})
    if "data" in out and isinstance(getattr(msg, "data", None), bytes):
        out["data"] = f"<{len(msg.data)} bytes>"
    return out


def from_dict(tp: type[Msg], fields: dict) -> Msg:
    """Build and validate a message from named fields (JSON input of `softstewart pub`).

    Raises ``ValueError`` naming the problem (unknown field, wrong type, bad value).
    """
    try:
        msg = tp(**fields)
        # the constructor does not check types; a msgpack round trip through the typed decoder does
        return msgspec.msgpack.decode(msgspec.msgpack.encode(msg), type=tp)
    except TypeError as e:
        raise ValueError(str(e)) from None
    except msgspec.ValidationError as e:
        names = tp.__struct_fields__
        text = str(e)
        import re

        m = re.search(r"\$\[(\d+)\]", text)
        if m and 1 <= int(m.group(1)) <= len(names):  # element 0 of the wire array is the tag
            text = text.replace(f"`{m.group(0)}`", f"`{names[int(m.group(1)) - 1]}`")
        raise ValueError(text) from None
