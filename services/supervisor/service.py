"""The supervisor service: run lifecycle, schedules, evaluation, faults, watchdogs and run records.

Thin wiring around the pure parts (``lifecycle``, ``watchdog``, ``records``,
``schedules``/``curriculum``/``evaluation``). One thread does everything, in
this order every few milliseconds:

1. answer requests on the queryable ``softstewart/<rig>/supervisor/rpc``
   (JSON ``{"op": ...}``: start, status, pause, resume, stop, eval, fault,
   config, services), each with a reply ``{"ok": bool, ...}``; a learner's
   ``config`` with a Diffie-Hellman public (``dh``) agrees the run key its
   Commands are sealed with (``shared.runkey``), which ``run_key`` hands
   over to actuation by a Diffie-Hellman of its own;
2. turn liveliness changes of the watched services into pause/resume;
3. count one control step per learner Command (while training or
   evaluating) and apply what the schedule asks at that step: a new setpoint,
   a fault, an evaluation leg (with a puck release on the sim, an operator
   Alert on the lab rig), the end of training, the stop; every step is also a
   recorded transition;
4. publish Schedule and Setpoint on every change and at ``SCHEDULE_HZ``.

A run ends only by a stop request (or its protocol's end): SIGTERM pauses it
and records it as ``interrupted``, and a supervisor that starts continues the
newest unfinished run of its rig from the records, first counting the commands
the learner sent while no supervisor did (the learner keeps them). Records the
disk refuses wait in memory, in order, while the run is paused for ``disk``;
it resumes once they are all written.

Why count commands rather than keep a clock: a step is then exactly one
action the learner took, so a learner that dies, stalls or is paused adds no
steps, the schedule never runs ahead of the collected experience, and the
recorded transitions line up with the steps one for one.
"""

from __future__ import annotations

import json
import logging
import queue
import tempfile
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path
from typing import Any

import numpy as np

from services.supervisor.acceptance import StepGate, sealed_obs, traffic_alive
from services.supervisor.lifecycle import OPERATOR, Effect, Lifecycle, LifecycleError
from services.supervisor.records import (
    RunRecorder,
    TransitionAssembler,
    check_run_id,
    new_run_id,
    recorded_progress,
)
from services.supervisor.watchdog import Watchdog
from shared import rundir
from shared import schemas as s
from shared.config import ALGOS, TASKS, Config, ConfigError, load_config, preset_name, replace, to_toml
from shared.observation import observation, usable
from shared.schemas import OPERATOR_FAULTS

log = logging.getLogger("softstewart.supervisor")
#: Schedule and Setpoint are re-published this often (wall) besides on change: a learner that
#: (re)connects knows the run within 50 ms, well inside its schedule_max_age_s
SCHEDULE_HZ = 20.0

DISK = "disk"  # the pause reason of a run whose records cannot be written


class RequestError(ValueError):
    """A request the supervisor refuses; the message goes back to the caller."""


def run_config(base: Config, req: dict) -> Config:
    """The config of a new run from a start request (pure; raises RequestError).

    preset ← ``preset`` (``paper`` with the arbitrary task: ``paper-arbitrary``), else the
    ``task``'s, else the supervisor's own (its ``--preset``, by default ``DEFAULT_PRESET``);
    then the TOML text ``config_toml``; then ``overrides``; ``algo`` and ``task``
    win. Where the service keeps runs and which services it watches stay the
    service's own.
    """
    algo, task, preset = req.get("algo"), req.get("task"), req.get("preset")
    if algo is not None and algo not in ALGOS:
        raise RequestError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
    if task is not None and task not in TASKS:
        raise RequestError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")
    preset = preset_name(preset or (None if task else base.preset), task)
    over = dict(req.get("overrides") or {})
    if not isinstance(over, dict):
        raise RequestError("overrides must be an object of dotted keys")
    if algo is not None:
        over["learner.algo"] = algo
    path = None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            if req.get("config_toml"):
                path = Path(tmp) / "run.toml"
                path.write_text(str(req["config_toml"]))
            cfg = load_config(preset, path, over)
    except ConfigError as e:
        raise RequestError(str(e)) from None
    if task is not None and cfg.task.name != task:
        raise RequestError(f"task {task!r} contradicts preset {preset!r}, whose task is {cfg.task.name!r}")
    try:
        return replace(
            cfg,
            **{
                "bus.rig": base.bus.rig,
                "bus.connect": list(base.bus.connect),
                "supervisor.runs_dir": base.supervisor.runs_dir,
                "supervisor.watched": list(base.supervisor.watched),
            },
        )
    except ConfigError as e:
        raise RequestError(str(e)) from None


class SupervisorService:
    def __init__(self, cfg: Config, session, *, stop: threading.Event | None = None, is_sim: bool | None = None):
        from shared.bus import Publisher, Subscriber
        from shared.topics import liveliness_key, query_key

        self.cfg = cfg
        self.session = session
        self.stop = stop or threading.Event()
        rig = cfg.bus.rig
        self.rig = rig
        # on the sim the puck can be put down by software; on the lab rig only by a person
        self.is_sim = is_sim
        self.queryable = session.declare_queryable(query_key(rig))
        self._commands: queue.Queue = queue.Queue(maxsize=100_000)
        self._states: OrderedDict[int, s.State] = OrderedDict()
        self._states_lock = threading.Lock()
        self.sub_cmd = Subscriber(session, "command", rig, on_msg=self._on_command)
        self.sub_state = Subscriber(session, "state", rig, on_msg=self._on_state)
        self.step_gate: StepGate | None = None
        self._traffic_t: dict[str, float] = {}  # when each traffic-backed service last said something
        self._token_since: dict[str, float] = {}
        self._effective: set[str] = set()
        self._reject_alert_t = -1e9
        self.sub_stats = Subscriber(session, "learner_stats", rig, on_msg=self._on_stats)
        self.sub_telemetry = Subscriber(session, "telemetry", rig)
        self._alerts: dict[str, dict] = {}
        self._alerts_lock = threading.Lock()
        self.sub_alert = Subscriber(session, "alert", rig, on_msg=self._on_alert)
        self.pub_schedule = Publisher(session, "schedule", rig)
        self.pub_setpoint = Publisher(session, "setpoint", rig)
        self.pub_fault = Publisher(session, "fault", rig)
        self.pub_event = Publisher(session, "run_event", rig)
        self.pub_release = Publisher(session, "release", rig)
        self.pub_alert = Publisher(session, "alert", rig)
        self._live: queue.Queue = queue.Queue()
        self.alive: set[str] = set()
        self._live_sub = session.liveliness().declare_subscriber(
            liveliness_key(rig, "*"), self._on_liveliness, history=True
        )
        self.watchdog = Watchdog(cfg.supervisor.watched, time.monotonic())
        self.run: Lifecycle | None = None
        self.recorder: RunRecorder | None = None
        self.assembler: TransitionAssembler | None = None
        self._next_publish = 0.0
        self._last_stats_seq = -1
        self._pending_fault_step: dict[int, str] = {}
        self.lost_log: deque[dict] = deque(maxlen=100)
        self._disk_held = False  # the run is paused because its records cannot be written
        self._disk_retry_at = 0.0

    # -- zenoh callbacks: hand over only --------------------------------------------------------
    def _is_learner(self, sender: str) -> bool:
        gate = self.step_gate
        return gate is None or not gate.learner or sender == gate.learner

    def _on_stats(self, msg: s.LearnerStats) -> None:
        if self._is_learner(msg.sender):
            self._traffic_t["learner"] = time.monotonic()

    def _on_command(self, msg: s.Command) -> None:
        if msg.source == "learner" and self._is_learner(msg.sender):
            self._traffic_t["learner"] = time.monotonic()
        try:
            self._commands.put_nowait(msg)
        except queue.Full:
            pass

    def _on_state(self, msg: s.State) -> None:
        with self._states_lock:
            self._states[msg.seq] = msg
            while len(self._states) > 256:
                self._states.popitem(last=False)

    def _on_alert(self, msg: s.Alert) -> None:
        if msg.level in ("warning", "error"):
            with self._alerts_lock:
                self._alerts[msg.source] = {"level": msg.level, "message": msg.message, "stamp_ns": msg.stamp_ns}

    def _on_liveliness(self, sample) -> None:
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        self._live.put((name, sample.kind == zenoh.SampleKind.PUT))

    # -- the loop --------------------------------------------------------------------------------
    def serve(self) -> None:
        try:
            self.continue_unfinished()
            while not self.stop.is_set():
                self._handle_queries()
                self._handle_liveliness()
                n = self._handle_commands(wait_s=0.005)
                self._record_stats()
                self._check_disk()
                now = time.monotonic()
                if n or now >= self._next_publish:
                    self._publish_schedule()
                    self._next_publish = now + 1.0 / SCHEDULE_HZ
        finally:
            if self.run is not None and self.run.phase not in ("stopped", "idle"):
                self._interrupt("supervisor shut down")
            self._close_recorder()

    def _interrupt(self, why: str) -> None:
        """This supervisor ends, the run does not: it is paused at once (the learner holds, so no command
        goes unrecorded) and recorded as interrupted; the next supervisor continues it."""
        run = self.run
        self._apply(run.pause("supervisor"))
        self._publish_schedule()
        self._event("interrupted", {"reason": why})
        if self.recorder is not None:
            self.recorder.close(status="interrupted")
            self.recorder = None
        log.info("run %s interrupted at step %d (%s); a supervisor that starts continues it", run.run_id,
                 run.step, why)

    def continue_unfinished(self) -> dict | None:
        """On start: continue the newest run of this rig whose records say it never stopped (a supervisor
        that was killed, or shut down with it running); a run ends only by `run stop`."""
        root = Path(self.cfg.supervisor.runs_dir)
        found = []
        for meta_path in root.glob(f"*/{rundir.RUN_META}") if root.is_dir() else ():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, ValueError):
                continue
            if (isinstance(meta, dict) and meta.get("status") in ("running", "interrupted")
                    and meta.get("rig", self.rig) == self.rig):
                found.append((str(meta.get("created_utc", "")), meta_path.parent.name))
        if not found:
            return None
        run_id = max(found)[1]
        try:
            return self._continue({"run_id": run_id})
        except (RequestError, LifecycleError, ValueError, OSError) as e:
            log.warning("run %s was not stopped but cannot be continued: %s", run_id, e)
            self.pub_alert.put(s.Alert(source="supervisor", level="warning",
                                       message=f"run {run_id} was not stopped but cannot be continued: {e}"))
            return None

    def _check_disk(self) -> None:
        """Records that cannot be written (full disk) pause the run with an alert; it resumes when they can."""
        rec, run = self.recorder, self.run
        if rec is None or run is None:
            return
        now = time.monotonic()
        if rec.error is not None and not self._disk_held:
            self._disk_held = True
            self._disk_retry_at = now + 1.0
            msg = (f"run {run.run_id}: its records cannot be written to {rec.dir} ({rec.error}); the run is "
                   "paused with the plate held level until there is space again, and nothing recorded is lost")
            log.error("%s", msg)
            self.pub_alert.put(s.Alert(source="supervisor", level="error", message=msg))
            if run.phase not in ("stopped", "idle"):
                self._apply(run.pause(DISK))
        elif self._disk_held and now >= self._disk_retry_at:
            waited = rec.pending
            if not rec.retry():
                self._disk_retry_at = now + 1.0
                return
            self._disk_held = False
            msg = f"run {run.run_id}: its records are written again ({waited} writes had waited); the run continues"
            log.info("%s", msg)
            self.pub_alert.put(s.Alert(source="supervisor", level="info", message=msg))
            self._event("disk_back", {"waited": waited})
            if run.phase not in ("stopped", "idle"):
                self._apply(run.resume(DISK))

    def close(self) -> None:
        for x in (self.sub_cmd, self.sub_state, self.sub_stats, self.sub_telemetry, self.sub_alert):
            x.close()
        for p in (self.pub_schedule, self.pub_setpoint, self.pub_fault, self.pub_event, self.pub_release,
                  self.pub_alert):
            p.close()
        for h in (self.queryable, self._live_sub):
            try:
                h.undeclare()
            except Exception:
                pass

    # -- liveliness ------------------------------------------------------------------------------
    def _handle_liveliness(self) -> None:
        now = time.monotonic()
        while True:
            try:
                name, up = self._live.get_nowait()
            except queue.Empty:
                break
            (self.alive.add if up else self.alive.discard)(name)
            if up:
                self._token_since[name] = now
        # a token alone is not alive: the learner must also be heard from
        window = 1.5 * self.cfg.learner_service.stats_period_s + 0.25
        effective = traffic_alive(self.alive, self._token_since, self._traffic_t, now, window)
        changed = effective != self._effective
        self._effective = effective
        due = self.watchdog.next_deadline_s()
        if not changed and (due is None or now < due):
            return
        for v in self.watchdog.observe(effective, now):
            reason = f"service:{v.service}"
            self.lost_log.append({"kind": v.kind, "service": v.service, "t_unix_s": time.time()})
            if v.kind == "lost":
                if self.run is not None and self.run.phase not in ("stopped",):
                    self.pub_alert.put(s.Alert(source="supervisor", level="warning",
                                               message=f"{v.service} is gone; the run pauses until it returns"))
                    self._event("service_lost", {"service": v.service})
                    self._apply(self.run.pause(reason))
            else:
                if self.run is not None and self.run.phase not in ("stopped",):
                    self._event("service_back", {"service": v.service, "absent_s": round(v.absent_s, 3)})
                    self._apply(self.run.resume(reason))

    # -- steps -----------------------------------------------------------------------------------
    def _state_for(self, cmd: s.Command) -> s.State | None:
        with self._states_lock:
            st = self._states.get(cmd.state_seq)
        return st if st is not None else self.sub_state.latest()

    def _handle_commands(self, wait_s: float) -> int:
        n = 0
        try:
            cmd = self._commands.get(timeout=wait_s)
        except queue.Empty:
            return 0
        while cmd is not None:
            try:
                self._on_step(cmd)
            except Exception as e:  # one bad step must not take the run's supervisor down
                log.exception("step failed")
                self.pub_alert.put(s.Alert(source="supervisor", level="error", message=f"step failed: {e!r}"))
            n += 1
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                cmd = None
        return n

    def _on_step(self, cmd: s.Command, obs: np.ndarray | None = None) -> bool:
        """Count ``cmd`` as the run's next step (True) or reject it. ``obs``: the observation it was computed
        from, for a command the learner held while this supervisor was away (else from the State it names)."""
        run = self.run
        if run is None or run.phase not in ("train", "eval") or self.step_gate is None:
            return False
        why = self.step_gate.admit(cmd)
        if why:
            self._rejected(why)
            return False
        if obs is None and self.step_gate.key is not None:
            obs = sealed_obs(cmd)  # the learner's own view, under the run key: a forged State cannot replace it
        if obs is None:
            st = self._state_for(cmd)
            sp, _, _ = run.setpoint()
            obs = observation(st, sp) if usable(st) else None
        step, train_step, phase = run.step, run.train_step, run.phase
        alpha = run.schedule_fields()["alpha"]
        puck = (float(obs[0]), float(obs[1])) if obs is not None else None
        if obs is not None:
            extra = {"train_step": train_step, "alpha": alpha}
            row = self.assembler.add(
                step, phase, obs, cmd.action, state_seq=cmd.state_seq,
                capture_ns=cmd.state_capture_ns, command_stamp_ns=cmd.stamp_ns, extra=extra,
            )
            self._record_transition(row)
        else:
            self._record_transition(self.assembler.cut())
        self._apply(run.on_step(puck, cmd.action))
        return True

    def _recover_commands(self, run_id: str, after_stamp_ns: int) -> dict:
        """Count and record the commands the run's learner sent after the last recorded one (while no
        supervisor was there to count them), in order, as the steps they were; what came back says how many."""
        import msgspec

        from shared.bus import BusError, request
        from shared.topics import QUERY_LEARNER, query_key

        try:
            rep = request(self.session, query_key(self.rig, QUERY_LEARNER),
                          {"op": "commands", "run_id": run_id, "after_stamp_ns": int(after_stamp_ns)})
        except BusError as e:
            return {"recovered": 0, "learner": f"no answer: {e}"}
        if not isinstance(rep, dict) or not rep.get("ok"):
            return {"recovered": 0, "learner": f"refused: {rep.get('error') if isinstance(rep, dict) else rep}"}
        held, bad = [], 0
        for item in rep.get("commands") or []:
            try:
                cmd = msgspec.convert(item["command"], s.Command)
                obs = np.asarray(item["obs"], dtype=np.float64).reshape(9)
                if not np.all(np.isfinite(obs)):
                    raise ValueError("non-finite observation")
            except (KeyError, TypeError, ValueError, msgspec.ValidationError):
                bad += 1
                continue
            held.append((cmd, obs))
        sender = rep.get("sender")
        if (self.step_gate.key is None and isinstance(sender, str) and sender
                and all(c.sender == sender and c.run_id == run_id for c, _ in held)):
            # the learner that answers for the run (and whose held commands are its own) drives it: bound now,
            # before a command of any other sender could be trusted on first use by this restarted supervisor.
            # A keyed run's learner is the one its kept key names, and its held commands must carry that MAC.
            self.step_gate.bind(sender[:64])
        n = sum(self._on_step(cmd, obs=obs) for cmd, obs in held)
        return {"recovered": n, "malformed": bad, "complete": bool(rep.get("complete"))}

    def _rejected(self, why: str) -> None:
        """Alert (at most once a second) on commands that were not counted as steps."""
        now = time.monotonic()
        if now - self._reject_alert_t < 1.0:
            return
        self._reject_alert_t = now
        counts = dict(self.step_gate.rejected)
        msg = f"run {self.run.run_id}: {sum(counts.values())} command(s) not counted as steps so far {counts}; last: {why}"
        log.warning("%s", msg)
        self.pub_alert.put(s.Alert(source="supervisor", level="warning", message=msg))
        self._event("rejected", {"counts": counts, "last": why})

    def _record_transition(self, row: dict | None) -> None:
        if row is None or self.recorder is None:
            return
        self.recorder.transition(row)
        if row["phase"] == "train" and row["reward"] is not None:
            ts = row["train_step"]
            line = {
                "step": ts,
                "reward": row["reward"],
                "puck_xy_m": row["next_obs"][0:2],
                "setpoint_xy_m": row["setpoint_xy_m"],
                "action": row["action"],
                "alpha": row["alpha"],
            }
            if self.run is not None and self.run.schedule.random_tilt(ts):
                line["random_tilt"] = True  # as the trainer marks the schedule's burst steps
            kind = self._pending_fault_step.pop(ts, None)
            if kind is not None:
                line["fault"] = kind
            self.recorder.metrics(line)

    def _record_stats(self) -> None:
        st = self.sub_stats.latest()
        if st is None or st.seq == self._last_stats_seq or self.recorder is None:
            return
        self._last_stats_seq = st.seq
        self.recorder.learner(s.to_dict(st))

    # -- effects ---------------------------------------------------------------------------------
    def _event(self, kind: str, data: dict | None = None) -> None:
        run = self.run
        step = run.step if run is not None else 0
        data = data or {}
        if self.recorder is not None:
            self.recorder.event(kind, step, data)
        self.pub_event.put(
            s.RunEvent(run_id=run.run_id if run else "", kind=kind, step=step,
                       detail=json.dumps(data, default=str)[:2000])
        )

    def _sim_present(self) -> bool:
        return self.is_sim if self.is_sim is not None else "sim" in self.alive

    def _apply(self, effects: list[Effect]) -> None:
        for e in effects:
            data = dict(e.data)
            if e.kind == "eval_end":
                summary = data.pop("summary")
                if self.recorder is not None:
                    path = self.recorder.evaluation(summary)
                    data["file"] = path.name
                data.update({k: summary.get(k) for k in ("mean_error_m", "std_error_m", "mse_m2", "n_segments")})
            if self.recorder is not None:
                self.recorder.event(e.kind, e.step, data)
            self.pub_event.put(s.RunEvent(run_id=self.run.run_id, kind=e.kind, step=e.step,
                                          detail=json.dumps(data, default=str)[:2000]))
            if e.kind == "setpoint":
                self._publish_setpoint()
            elif e.kind == "fault":
                self.pub_fault.put(s.Fault(kind=data["fault"]))
                self._pending_fault_step[self.run.train_step] = data["fault"]
                log.info("fault %s injected at step %d", data["fault"], e.step)
            elif e.kind == "eval_segment":
                rel = data.get("release_xy_m")
                if rel is not None:
                    if self._sim_present():
                        self.pub_release.put(s.Release(run_id=self.run.run_id, xy_m=(rel[0], rel[1])))
                    else:
                        self.pub_alert.put(s.Alert(
                            source="supervisor", level="info",
                            message=f"evaluation leg {data['index']}: please put the puck at rest at "
                                    f"({100 * rel[0]:.1f}, {100 * rel[1]:.1f}) cm; evaluating from where it is",
                        ))
                self._publish_setpoint()
            elif e.kind in ("pause", "resume"):
                if self.assembler is not None:
                    self._record_transition(self.assembler.cut())
            elif e.kind == "stop":
                if self.assembler is not None:
                    self._record_transition(self.assembler.cut())
                self._publish_schedule()
                self._close_recorder()
            self._next_publish = 0.0  # publish the new schedule at once

    def _publish_setpoint(self) -> None:
        if self.run is None:
            return
        xy, phase, index = self.run.setpoint()
        self.pub_setpoint.put(s.Setpoint(xy_m=(xy[0], xy[1]), phase=phase, index=index))

    def _publish_schedule(self) -> None:
        if self.run is None:
            self.pub_schedule.put(s.Schedule(phase="idle", learning=False))
            return
        learner = self.step_gate.learner if self.step_gate is not None else ""
        self.pub_schedule.put(s.Schedule(**self.run.schedule_fields(), learner=learner))
        if self.run.phase != "stopped":
            self._publish_setpoint()

    def _close_recorder(self) -> None:
        if self.recorder is not None:
            self.recorder.close(status=self.run.phase if self.run else "stopped")
            self.recorder = None

    # -- requests --------------------------------------------------------------------------------
    def _handle_queries(self) -> None:
        from shared.bus import answer_requests

        answer_requests(self.queryable, self._handle_request, log, refused=(ValueError, FileExistsError))

    def _handle_request(self, req: dict) -> dict[str, Any]:
        try:
            return self.handle(req)
        except FileExistsError:
            raise
        except OSError as e:  # a full disk, say, while making a run directory
            raise RequestError(f"cannot write the run's records: {e}") from e

    def _check_run_id(self, req: dict) -> Lifecycle:
        rid = req.get("run_id")
        if self.run is None:
            if rid:
                raise RequestError(f"unknown run id {rid!r}: no run has been started on this supervisor")
            raise RequestError("no run: start one with `softstewart run start`")
        if rid and rid != self.run.run_id:
            raise RequestError(f"unknown run id {rid!r}; the current run is {self.run.run_id!r}")
        return self.run

    def handle(self, req: dict) -> dict[str, Any]:
        op = req.get("op")
        if op == "start":
            return self._start(req)
        if op == "status":
            if self.run is None and not req.get("run_id"):
                return {"state": "idle", "step": 0, "run_id": None, "alive": sorted(self.alive)}
            run = self._check_run_id(req)
            rejected = dict(self.step_gate.rejected) if self.step_gate is not None else {}
            return {**run.status(), "alive": sorted(self.alive), "dir": str(self.run_dir(run.run_id)),
                    "rejected": rejected}
        if op == "pause":
            self._apply(self._check_run_id(req).pause(OPERATOR))
            return self.run.status()
        if op == "resume":
            self._apply(self._check_run_id(req).resume(OPERATOR))
            return self.run.status()
        if op == "stop":
            self._apply(self._check_run_id(req).stop(OPERATOR))
            return self.run.status()
        if op == "eval":
            self._apply(self._check_run_id(req).begin_eval())
            return self.run.status()
        if op == "fault":
            kind = req.get("kind")
            if kind not in OPERATOR_FAULTS:
                raise RequestError(f"unknown fault {kind!r}; choose one of {', '.join(OPERATOR_FAULTS)}")
            if self.run is not None and self.run.phase not in ("stopped", "idle"):
                self._apply(self.run.fault(kind))
            else:
                self.pub_fault.put(s.Fault(kind=kind))
            return {"fault": kind, "step": self.run.step if self.run else 0}
        if op == "config":
            rid = req.get("run_id")
            if self.run is not None and rid in (None, self.run.run_id):
                current = self.run.phase not in ("stopped", "idle")
                learner = req.get("learner")
                rep = {"run_id": self.run.run_id, "toml": to_toml(self.run.cfg), "current": current}
                if current and isinstance(learner, str) and learner and self.step_gate is not None:
                    rep.update(self._bind_learner(learner[:64], req.get("dh")))
                return rep
            if rid:
                check_run_id(rid)
                p = self.run_dir(rid) / "config.toml"
                if p.is_file():
                    return {"run_id": rid, "toml": p.read_text()}
            raise RequestError(f"unknown run id {rid!r}")
        if op == "run_key":
            return self._hand_over_key(req)
        if op == "services":
            with self._alerts_lock:
                alerts = dict(self._alerts)
            st = self.sub_stats.latest()
            tel = self.sub_telemetry.latest()
            return {
                "alive": sorted(self.alive),
                "watched": list(self.cfg.supervisor.watched),
                "lost": sorted(self.watchdog.lost),
                "last_error": {k: v["message"] for k, v in alerts.items()},
                "learner_stats": s.to_dict(st) if st is not None else None,
                "telemetry": s.to_dict(tel) if tel is not None else None,
                "run": self.run.status() if self.run is not None else None,
            }
        raise RequestError(f"unknown op {op!r}; one of start, status, pause, resume, stop, eval, fault, config, "
                           "run_key, services")

    def _bind_learner(self, learner: str, dh) -> dict:
        """The learner that fetched the config drives the run from now on; with a Diffie-Hellman public
        (``dh``) from it, under a fresh run key (kept in the run directory for a supervisor that continues
        the run), and the answer carries this side's public. An older learner sends none: unsealed."""
        from shared import runkey

        run = self.run
        key = None
        out: dict[str, Any] = {}
        if dh is not None:
            pair = runkey.KeyPair()
            try:
                key = runkey.derive(pair, dh, run.run_id, learner)
            except ValueError as e:
                raise RequestError(f"bad dh: {e}") from None
            out["dh"] = pair.public
        # kept before it counts: a key that a restarted supervisor could not find would leave the run unchecked
        if key is not None:
            rundir.write_run_key(self.run_dir(run.run_id), learner, key)
        else:
            rundir.remove_run_key(self.run_dir(run.run_id))
        prev = self.step_gate.bind(learner, key)
        if prev and prev != learner:
            self.pub_alert.put(s.Alert(source="supervisor", level="warning",
                                       message=f"run {run.run_id}: its learner is now {learner} "
                                               f"(was {prev}); commands from {prev} no longer count"))
        self._next_publish = 0.0  # actuation learns the new identity from the next Schedule
        return out

    def _hand_over_key(self, req: dict) -> dict:
        """``{"op": "run_key", "run_id", "dh"}`` (actuation): the current run's learner and its run key, wrapped
        (XOR) with a sha256 of a Diffie-Hellman shared secret with the asker; ``key`` None when the learner
        agreed none. As with the learner's exchange, a listener cannot unwrap it; an identity that may not
        ask is the router's access control's to refuse."""
        from shared import runkey

        run = self._check_run_id(req)
        if run.phase in ("stopped", "idle") or self.step_gate is None:
            raise RequestError(f"run {run.run_id} is {run.phase}: it has no learner to check")
        gate = self.step_gate
        out: dict[str, Any] = {"run_id": run.run_id, "learner": gate.learner, "key": None}
        if gate.key is not None:
            pair = runkey.KeyPair()
            try:
                wrapping = runkey.derive(pair, req.get("dh"), run.run_id, "actuation:" + gate.learner)
            except ValueError as e:
                raise RequestError(f"bad dh: {e}") from None
            out.update(dh=pair.public, key=runkey.wrap(gate.key, wrapping))
        return out

    def _continue(self, req: dict) -> dict:
        """Continue a recorded run (its supervisor died): same config, step counts from its records."""
        run_id = req.get("run_id") or ""
        try:
            check_run_id(run_id)
            prog = recorded_progress(self.run_dir(run_id))
        except ValueError as e:
            raise RequestError(f"cannot continue run {run_id!r}: {e}") from None
        if prog["meta"].get("status") == "stopped":
            raise RequestError(f"run {run_id} was stopped; start a new run instead")
        try:
            base = load_config(path=self.run_dir(run_id) / "config.toml")
        except ConfigError as e:
            raise RequestError(str(e)) from None
        cfg = run_config(self.cfg, {"config_toml": to_toml(base), "preset": base.preset})
        eval_steps = prog["meta"].get("eval_steps_per_setpoint")
        run = Lifecycle(run_id, cfg, eval_after_train=cfg.supervisor.eval_after_train,
                        eval_steps_per_setpoint=eval_steps)
        run.restore(prog["step"], prog["train_step"], prog["faults"])
        recorder = RunRecorder(cfg.supervisor.runs_dir, run_id, cfg, prog["meta"], resume=True)
        recorder.update_meta(status="running", continued_utc=time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime()))
        self._adopt(run, recorder, cfg)
        self._event("continue", {"step": prog["step"], "train_step": prog["train_step"]})
        self._apply(run.start())
        # the learner acted on until it saw no fresh Schedule: those steps are recorded now, not skipped
        got = self._recover_commands(run_id, prog["last_command_ns"])
        self._event("recovered", got)
        if got["recovered"] or not got.get("complete", False):
            log.info("run %s: %s", run_id, got)
        self._publish_schedule()
        log.info("run %s continued at step %d (training step %d)", run_id, run.step, run.train_step)
        return {"run_id": run_id, "dir": str(recorder.dir), "state": run.phase, "step": run.step,
                "train_step": run.train_step}

    def _adopt(self, run: Lifecycle, recorder: RunRecorder, cfg) -> None:
        """Make ``run`` (its records in ``recorder``) the current run, with fresh step and transition state."""
        self._close_recorder()
        self.run, self.recorder = run, recorder
        self._disk_held = False
        # a run continued after this supervisor's predecessor died keeps checking its learner's key
        try:
            kept = rundir.read_run_key(self.run_dir(run.run_id))
        except rundir.RunDirError as e:
            log.warning("run %s: %s; its learner is bound again when it fetches the config", run.run_id, e)
            kept = None
        self.step_gate = StepGate(run.run_id, *(kept or ()))
        self.assembler = TransitionAssembler(cfg.reward)
        self._pending_fault_step = {}
        # services already missing pause the run from its first step
        for name in self.watchdog.lost:
            run.pause(f"service:{name}")

    def run_dir(self, run_id: str) -> Path:
        return Path(self.cfg.supervisor.runs_dir) / run_id

    def _start(self, req: dict) -> dict:
        run = self.run
        if req.get("resume") and run is not None and run.phase not in ("stopped", "idle") \
                and req.get("run_id") in (None, "", run.run_id):
            # continued already (on this supervisor's start): say where it is
            return {"run_id": run.run_id, "dir": str(self.run_dir(run.run_id)), "state": run.phase,
                    "step": run.step, "train_step": run.train_step}
        if self.run is not None and self.run.phase not in ("stopped", "idle"):
            raise RequestError(f"run {self.run.run_id} is {self.run.phase}; stop it before starting another")
        if req.get("resume"):
            return self._continue(req)
        cfg = run_config(self.cfg, req)
        run_id = req.get("run_id") or new_run_id(cfg.learner.algo, cfg.task.name)
        try:
            check_run_id(run_id)
        except ValueError as e:
            raise RequestError(str(e)) from None
        eval_steps = req.get("eval_steps") or None  # None: task.eval_steps_per_setpoint
        try:
            run = Lifecycle(run_id, cfg, eval_after_train=cfg.supervisor.eval_after_train,
                            eval_steps_per_setpoint=eval_steps)
        except ValueError as e:
            raise RequestError(str(e)) from None
        recorder = RunRecorder(cfg.supervisor.runs_dir, run_id, cfg, {
            "algo": cfg.learner.algo, "task": cfg.task.name, "preset": cfg.preset, "rig": self.rig,
            "eval_steps_per_setpoint": eval_steps, "request": {k: v for k, v in req.items() if k != "op"},
        })
        self._adopt(run, recorder, cfg)
        self._apply(run.start())
        self._publish_schedule()
        log.info("run %s started (%s, %s) in %s", run_id, cfg.learner.algo, cfg.task.name, recorder.dir)
        return {"run_id": run_id, "dir": str(recorder.dir), "state": run.phase, "step": run.step}
