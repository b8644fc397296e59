"""Pure safety decisions of the actuation service: track, hold level, or fault (torque off).

No I/O and no clock of its own: the service passes ``now_s`` (monotonic) and
what it observed. The rules, enforced whatever the sender:

- no fresh command for ``command_timeout_s`` → hold the plate level;
- state seen invalid (puck or tags lost) for ``state_timeout_s``, or state that
  stopped arriving after it had been seen → hold level (a rig without
  perception, never sending state, is not held);
- a hardware error on any servo → fault: torque off all six, latched until a
  ``clear`` (which reboots the servos in error);
- a command counts only if ``CommandGate`` admits it: during a run, only from
  that run's learner (run id, identity, rising sequence, and the MAC of the run
  key the supervisor hands over, ``shared.runkey``), computed from a State this
  service saw less than ``state_age_max_s`` ago, and no faster than the task's
  control rate allows; outside a run, only from operator tools.

The tilt and rate limits themselves live in the command chain; ``slew``
brings a held plate back to level within the same rate limit.
"""

from __future__ import annotations

import enum
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared import runkey
from shared.config import ActuationConfig
from shared.sequence import SeqTracker

HW_ERROR_NAMES = {
    0: "input voltage",
    2: "overheating",
    3: "motor encoder",
    4: "electrical shock",
    5: "overload",
}


class Mode(enum.Enum):
    TRACK = "track"
    HOLD = "hold"
    FAULT = "fault"


@dataclass(frozen=True)
class Decision:
    mode: Mode
    reason: str = ""


def describe_hw_error(bits: int) -> str:
    """Hardware-error status bits as words: ``0x24`` → ``"overheating, overload"``."""
    names = [name for bit, name in sorted(HW_ERROR_NAMES.items()) if bits & (1 << bit)]
    unknown = bits & ~sum(1 << b for b in HW_ERROR_NAMES)
    if unknown:
        names.append(f"unknown bits 0x{unknown:02x}")
    return ", ".join(names) or "none"


def hw_error_summary(ids: Sequence[int], hw_error: Sequence[int]) -> str:
    """``"servo 3: overload; servo 5: overheating"`` for the servos reporting an error ("" if none)."""
    return "; ".join(f"servo {i}: {describe_hw_error(e)}" for i, e in zip(ids, hw_error, strict=True) if e)


def slew(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Move ``current`` toward ``target`` by at most ``max_step`` per component."""
    current = np.asarray(current, float)
    return current + np.clip(np.asarray(target, float) - current, -max_step, max_step)


class Safety:
    """Tracks state validity and the latched fault; ``decide`` says what the servos should do now."""

    def __init__(self, cfg: ActuationConfig):
        self.command_timeout_s = cfg.command_timeout_s
        self.state_timeout_s = cfg.state_timeout_s
        self.fault_reason = ""
        self._invalid_since: float | None = None
        self._state_seen = False

    def observe_state(self, valid: bool | None, age_s: float, now_s: float) -> None:
        """``valid``: the newest state's validity, None if none ever arrived; ``age_s``: since it arrived."""
        if valid is None:
            return
        self._state_seen = True
        if valid and age_s <= self.state_timeout_s:
            self._invalid_since = None
        elif self._invalid_since is None:
            # a stale state counts from its arrival: perception went quiet then
            self._invalid_since = now_s - age_s if valid else now_s

    def observe_hw_error(self, ids: Sequence[int], hw_error: Sequence[int]) -> bool:
        """Latch a fault if any servo reports a hardware error; True when this call latched it."""
        summary = hw_error_summary(ids, hw_error)
        if summary and not self.fault_reason:
            self.fault_reason = f"hardware error: {summary}"
            return True
        return False

    def latch(self, reason: str) -> None:
        if not self.fault_reason:
            self.fault_reason = reason

    def clear(self) -> None:
        self.fault_reason = ""

    @property
    def faulted(self) -> bool:
        return bool(self.fault_reason)

    def decide(self, now_s: float, command_age_s: float) -> Decision:
        if self.fault_reason:
            return Decision(Mode.FAULT, self.fault_reason)
        if command_age_s > self.command_timeout_s:
            if command_age_s == float("inf"):
                return Decision(Mode.HOLD, "no command received yet")
            return Decision(Mode.HOLD, f"no fresh command for {command_age_s:.2f} s")
        if self._invalid_since is not None and now_s - self._invalid_since >= self.state_timeout_s:
            return Decision(Mode.HOLD, f"state invalid or stale for {now_s - self._invalid_since:.2f} s")
        return Decision(Mode.TRACK)


RUN_PHASES = ("train", "eval")  # a run's learner drives only in these
SCHEDULE_MAX_AGE_S = 1.0  # no Schedule for this long: no run is known to be current (the supervisor is gone)
RATE_SLACK = 2.0  # commands may come this much faster than the control rate on average (a loaded learner's jitter)
RATE_BURST = 3.0  # and three in a row (late ticks, then one on time)
KEY_RETRY_S = 1.0  # the supervisor is asked for a run's key at most this often
KEPT_KEYS = 8  # the keys of this many (run, learner) pairs are kept


class CommandGate:
    """Which commands may drive the servos (pure: the service passes its own clock's ``now_s``).

    A run is current while a fresh Schedule says train or eval; then only
    commands with source ``learner``, that run's id and the learner identity the
    Schedule names count, each with a higher ``seq`` than the last one admitted
    from that identity, computed from a State that arrived here at most
    ``state_age_max_s`` ago (and whose capture stamp it repeats), and at least
    half a control period after the previous admitted one. Outside a run only
    operator tools (any other source) drive; a ``learner`` command does not.
    ``admit`` returns "" or the reason for refusing, and counts refusals by kind.

    The run key: when the Schedule names the run's learner, its commands must carry the MAC of the key
    the learner agreed with the supervisor, which the service fetches from the supervisor
    (``key_wanted`` says for which run and learner, ``set_key`` hands it in; None when the
    supervisor offers none, an older one or an older learner's run). Until then the run's commands
    are refused and the plate is held level: a copied identity string must not drive it meanwhile.
    """

    def __init__(self, cfg: ActuationConfig, control_hz: float):
        self.state_age_max_s = cfg.state_age_max_s
        self.rate_hz = RATE_SLACK * control_hz
        self._tokens = RATE_BURST
        self._tokens_t: float | None = None
        self._sched = None
        self._sched_t = -1e18
        self._forget_before = -1e18
        self._states: OrderedDict[int, tuple[int, float]] = OrderedDict()
        self._seqs = SeqTracker()
        self.refused: dict[str, int] = {}
        self._keys: OrderedDict[tuple[str, str], bytes | None] = OrderedDict()  # (run, learner) → key
        self._asked: dict[tuple[str, str], float] = {}
        self._doubted: set[tuple[str, str]] = set()  # a command failed its key's MAC: ask again (a new key)

    def key_wanted(self, now_s: float) -> tuple[str, str] | None:
        """The (run id, learner) whose key to ask the supervisor for now, or None; at most every ``KEY_RETRY_S``
        per pair, and again after a command failed the key in hand (the learner may have agreed a new one)."""
        run = self.current_run(now_s)
        if run is None or not run.learner:
            return None
        pair = (run.run_id, run.learner)
        if pair in self._keys and pair not in self._doubted:
            return None
        if now_s - self._asked.get(pair, -1e18) < KEY_RETRY_S:
            return None
        self._asked[pair] = now_s
        return pair

    def set_key(self, run_id: str, learner: str, key: bytes | None) -> None:
        """The supervisor's answer for (run, learner): its key, or None when it offers none (unsealed commands)."""
        pair = (run_id, learner)
        self._keys[pair] = key
        self._keys.move_to_end(pair)
        self._doubted.discard(pair)
        while len(self._keys) > KEPT_KEYS:
            old, _ = self._keys.popitem(last=False)
            self._asked.pop(old, None)
            self._doubted.discard(old)

    def observe_schedule(self, sched, now_s: float) -> None:
        if sched is not self._sched and now_s > self._forget_before:
            self._sched, self._sched_t = sched, now_s

    def forget_schedules(self, now_s: float) -> None:
        """The supervisor is gone: no Schedule received up to ``now_s`` names a current run."""
        self._forget_before = now_s
        self._sched, self._sched_t = None, -1e18

    def observe_state(self, seq: int, capture_ns: int, now_s: float) -> None:
        self._states[seq] = (capture_ns, now_s)
        self._states.move_to_end(seq)
        while len(self._states) > 64:
            self._states.popitem(last=False)

    def current_run(self, now_s: float):
        """The fresh Schedule of a run in train or eval, or None."""
        sc = self._sched
        if sc is None or now_s - self._sched_t > SCHEDULE_MAX_AGE_S or not sc.run_id or sc.phase not in RUN_PHASES:
            return None
        return sc

    def _refuse(self, kind: str, why: str) -> str:
        self.refused[kind] = self.refused.get(kind, 0) + 1
        return why

    def admit(self, cmd, now_s: float) -> str:
        run = self.current_run(now_s)
        if cmd.source != "learner":
            if run is not None:
                return self._refuse("source", f"a {cmd.source!r} command during run {run.run_id}: only its learner drives")
            return ""
        if run is None:
            return self._refuse("no_run", "a learner command with no run in train or eval")
        if cmd.run_id != run.run_id:
            return self._refuse("run", f"a command for run {cmd.run_id!r}, not the current {run.run_id!r}")
        if run.learner and cmd.sender != run.learner:
            return self._refuse("sender", f"a command from {cmd.sender!r}, not run {run.run_id}'s learner")
        if run.learner:
            pair = (run.run_id, run.learner)
            if pair not in self._keys:
                return self._refuse("key", f"no word from the supervisor yet on run {run.run_id}'s key, holding level "
                                           "(asked every second; a lab profile made before run keys denies the "
                                           "question: make it again with `softstewart lab-profile DIR --force`)")
            key = self._keys[pair]
            if key is not None and not runkey.verify(key, cmd):
                self._doubted.add(pair)
                return self._refuse("mac", f"a command without run {run.run_id}'s key MAC: not from its learner")
        if why := self._seqs.problem(cmd.sender, cmd.seq, now_s):
            return self._refuse("seq", why)
        st = self._states.get(cmd.state_seq)
        if st is None or st[0] != cmd.state_capture_ns:
            return self._refuse("state", f"a command from state {cmd.state_seq}, which this service never saw")
        age = now_s - st[1]
        if age > self.state_age_max_s:
            return self._refuse("stale", f"a command from a state {age:.2f} s old")
        if self._tokens_t is not None:
            self._tokens = min(RATE_BURST, self._tokens + max(0.0, now_s - self._tokens_t) * self.rate_hz)
        self._tokens_t = now_s
        if self._tokens < 1.0:
            return self._refuse("rate", "commands faster than the task's control rate")
        self._tokens -= 1.0
        self._seqs.accept(cmd.sender, cmd.seq, now_s)
        return ""
