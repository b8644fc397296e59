"""Which Commands count as steps of the run, and which liveliness counts as alive (pure).

A step is one action of the run's own learner, so the supervisor counts a
Command only if it carries the current run's id, the identity of the learner
that fetched the run's config (``Command.sender``; the first sender with the
right run id when no learner has fetched it since this supervisor started),
a ``seq`` above the last one counted from that learner (and not further above
it than the learner could have counted since: ``shared.sequence``), and a finite action
inside [-1, 1]². Once the learner has agreed a run key with the supervisor
(``shared.runkey``, when it fetched the config), a Command must also carry
that key's MAC: a copy of the learner's identity and run id by anyone else
fails there (kind ``mac``) and uses up none of the learner's sequence.
Everything else is rejected, counted by kind, and reported.

A liveliness token proves only that some session declared it; a service whose
traffic (the learner's LearnerStats and Commands) has been silent for
``window_s`` is not alive, whatever its token says. (The rig's services are
watched by their tokens alone: a dead actuation is the servos' bus watchdog's
to catch, and their own traffic is checked by the services that consume it.)
"""

from __future__ import annotations

import math
import time

import numpy as np

from shared import runkey
from shared.observation import OBS_DIM
from shared.sequence import SeqTracker

TRAFFIC_BACKED = ("learner",)  # services whose liveliness must be backed by their messages




class StepGate:
    def __init__(self, run_id: str, learner: str = "", key: bytes | None = None):
        self.run_id = run_id
        self.learner = learner  # "" until a learner fetches the config or (first use) sends a command
        self.key = key  # the run key agreed with that learner; None: an older learner, its commands unsealed
        self._seqs = SeqTracker()
        self.rejected: dict[str, int] = {}
        self.counted = 0

    def bind(self, learner: str, key: bytes | None = None) -> str:
        """The learner that fetched the run's config (with the key agreed with it, None when it offered
        none) drives it from now on; returns the previous one."""
        prev, self.learner, self.key = self.learner, learner, key
        return prev

    def _reject(self, kind: str, why: str) -> str:
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        return why

    def admit(self, cmd, now_s: float | None = None) -> str:
        """"" if ``cmd`` is a step of this run; otherwise why not (and counted). ``now_s``: monotonic seconds."""
        if cmd.source != "learner":
            return self._reject("source", f"a {cmd.source!r} command is not a step of the run")
        if cmd.run_id != self.run_id:
            return self._reject("run", f"a command for run {cmd.run_id!r}, not {self.run_id!r}")
        if not self.learner and cmd.sender:
            self.learner = cmd.sender  # trust on first use: nobody fetched the config since this supervisor began
        if cmd.sender != self.learner:
            return self._reject("sender", f"a command from {cmd.sender!r}, not the run's learner")
        a = cmd.action
        if len(a) != 2 or not all(math.isfinite(v) for v in a):
            return self._reject("nan", f"a non-finite action {tuple(a)}")
        if any(abs(v) > 1.0 for v in a):
            return self._reject("range", f"an action {tuple(a)} outside [-1, 1]²")
        if self.key is not None and not runkey.verify(self.key, cmd):
            return self._reject("mac", "a command without the run key's MAC: not from the run's learner")
        now = time.monotonic() if now_s is None else now_s
        if why := self._seqs.problem(cmd.sender, cmd.seq, now):
            return self._reject("seq", why)
        self._seqs.accept(cmd.sender, cmd.seq, now)
        self.counted += 1
        return ""


def traffic_alive(alive: set[str], token_since: dict[str, float], traffic_t: dict[str, float], now_s: float,
                  window_s: float) -> set[str]:
    """The services alive by token *and*, for ``TRAFFIC_BACKED`` ones, by a message within ``window_s``.

    A token that just appeared gets ``window_s`` for its first message.
    """
    out = set()
    for name in alive:
        if name in TRAFFIC_BACKED:
            seen = max(token_since.get(name, -math.inf), traffic_t.get(name, -math.inf))
            if now_s - seen > window_s:
                continue
        out.add(name)
    return out


def sealed_obs(cmd) -> np.ndarray | None:
    """The observation a sealed command carries (9 finite values), or None when it carries none."""
    if len(cmd.obs) != OBS_DIM:
        return None
    obs = np.asarray(cmd.obs, dtype=np.float64)
    return obs if np.all(np.isfinite(obs)) else None
