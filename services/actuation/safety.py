"""Pure safety decisions of the actuation service: track, hold level, or fault (torque off).

No I/O and no clock of its own: the service passes ``now_s`` (monotonic) and
what it observed. The rules, enforced whatever the sender:

- no fresh command for ``command_timeout_s`` → hold the plate level;
- state seen invalid (puck or tags lost) for ``state_timeout_s``, or state that
  stopped arriving after it had been seen → hold level (a rig without
  perception, never sending state, is not held);
- a hardware error on any servo → fault: torque off all six, latched until a
  ``clear`` (which reboots the servos in error).

The tilt and rate limits themselves live in the command chain; ``slew``
brings a held plate back to level within the same rate limit.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.config import ActuationConfig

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
