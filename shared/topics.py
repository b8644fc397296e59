"""The one topic table: topic name → key expression suffix and message type.

Key expressions are namespaced by rig (``softstewart/<rig>/<suffix>``) so two
rigs, or a sim and the lab rig, can share a router without crosstalk.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared import schemas as s

PREFIX = "softstewart"


@dataclass(frozen=True)
class Topic:
    name: str
    suffix: str
    type: type[s.Msg]
    doc: str

    def key(self, rig: str) -> str:
        if not rig or "/" in rig or "*" in rig:
            raise ValueError(f"rig name must be a non-empty word without '/' or '*', got {rig!r}")
        return f"{PREFIX}/{rig}/{self.suffix}"


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic("state", "perception/state", s.State, "puck and plate state estimate, ~60 Hz"),
        Topic("detections", "perception/detections", s.Detections, "tags and puck in pixels, per frame (dashboard)"),
        Topic("command", "learner/command", s.Command, "roll/pitch commands, task rate (10/15 Hz)"),
        Topic("setpoint", "supervisor/setpoint", s.Setpoint, "current puck setpoint"),
        Topic("schedule", "supervisor/schedule", s.Schedule, "run phase, step, alpha, curriculum radius"),
        Topic("fault", "supervisor/fault", s.Fault, "faults to inject (buckle, cut, wear, servo_error, clear)"),
        Topic("telemetry", "actuation/telemetry", s.ServoTelemetry, "servo positions, currents, errors"),
        Topic("frame", "sim/frame", s.Frame, "camera frames rendered by the sim"),
        Topic("truth", "sim/truth", s.SimTruth, "simulator ground truth (tests, benchmarks)"),
        Topic("clock", "sim/clock", s.Clock, "simulator clock"),
        Topic("learner_stats", "learner/stats", s.LearnerStats, "plan latency, deadline misses, losses"),
        Topic("run_event", "supervisor/event", s.RunEvent, "run lifecycle events"),
        Topic("release", "supervisor/release", s.Release, "evaluation: put the puck down at rest here (sim only)"),
        Topic("alert", "alert", s.Alert, "alerts from any service"),
    )
}

# the topic that shows each service is doing its job, and so its rate (status, dashboard)
SERVICE_TOPICS = {
    "sim": "clock",
    "perception": "state",
    "actuation": "telemetry",
    "learner": "command",
    "supervisor": "schedule",
}

# topics that one process publishes on a rig, so that a gap in their ``seq`` is a message lost on the way
# (the bus drops rather than blocks a congested publisher); faults, alerts and the like have several
ONE_PUBLISHER = frozenset({"frame", "state", "detections", "clock", "truth", "telemetry", "command"})

# Queryables (request/reply) and liveliness tokens, also namespaced by rig.
QUERY_SUPERVISOR = "supervisor/rpc"  # run start/pause/resume/stop/status/eval
QUERY_LEARNER = "learner/rpc"  # the commands a learner sent, for a supervisor that missed them
LIVELINESS = "alive"  # softstewart/<rig>/alive/<service>


def topic(name: str) -> Topic:
    try:
        return TOPICS[name]
    except KeyError:
        raise KeyError(f"unknown topic {name!r}; known: {', '.join(sorted(TOPICS))}") from None


def query_key(rig: str, what: str = QUERY_SUPERVISOR) -> str:
    return f"{PREFIX}/{rig}/{what}"


def liveliness_key(rig: str, service: str = "*") -> str:
    return f"{PREFIX}/{rig}/{LIVELINESS}/{service}"
