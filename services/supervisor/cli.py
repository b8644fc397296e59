"""Commands of the supervisor area: the service, the run controls, faults, evaluation, status.

    softstewart supervisor                      the service (run lifecycle, watchdogs, records)
    softstewart run start --algo maxdiff --task arbitrary [--preset center|arbitrary|paper] [--set k=v]
    softstewart run status|pause|resume|stop [--run-id ID] [--json]
    softstewart fault buckle|break|clear
    softstewart eval                            evaluate now (training continues afterwards)
    softstewart status [--json]                 every service: alive, rate, last error

All of them take ``--connect tcp/HOST:PORT``; without a router they fail fast
with exit status 2, as they do for an unknown run id or algorithm.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Optional

import typer

from services import cliutil
from services.cliutil import (
    BUS_OPTIONS,
    ConfigOpt,
    ConnectOpt,
    Options,
    RigOpt,
    SetOpt,
    ZenohConfigOpt,
    common_options,
    fail,
)
from shared.topics import SERVICE_TOPICS


def _rpc(cfg, payload: dict, timeout_s: float = 3.0) -> dict:
    """One request to the supervisor; exit 2 with its error (or the bus's) on failure."""
    from shared.bus import BusError, request
    from shared.topics import query_key

    rig = cfg.bus.rig
    sess = cliutil.session(cfg)
    with sess:
        try:
            rep = request(sess, query_key(rig), payload, timeout_s=timeout_s)
        except BusError as e:
            fail(f"no supervisor answered on rig {rig!r}: {e}")
    if not rep.get("ok"):
        fail(rep.get("error", "the supervisor refused the request"))
    return rep


def _print(rep: dict, as_json: bool, keys=("run_id", "state", "step")) -> None:
    rep = {k: v for k, v in rep.items() if k != "ok"}
    if as_json:
        typer.echo(json.dumps(rep))
        return
    head = "  ".join(f"{k}={rep.get(k)}" for k in keys if k in rep)
    typer.echo(head)
    for k, v in rep.items():
        if k not in keys:
            typer.echo(f"  {k}: {json.dumps(v) if isinstance(v, (dict, list)) else v}")


def register(app: typer.Typer) -> None:
    @app.command()
    @common_options
    def supervisor(
        opts: Options = BUS_OPTIONS,
        runs_dir: Optional[Path] = typer.Option(None, help="where run directories go (supervisor.runs_dir)"),
        lab: bool = typer.Option(False, help="lab rig: ask the operator to place the puck (no sim releases)"),
        log_level: str = typer.Option("info", help="debug | info | warning | error"),
    ):
        """The supervisor service: run lifecycle, curriculum and α schedule, evaluation, faults, watchdogs."""
        from services.supervisor.service import SupervisorService
        from shared.bus import declare_alive

        cliutil.setup_logging(log_level)
        extra = {"supervisor.runs_dir": str(runs_dir)} if runs_dir is not None else None
        cfg = opts.load(extra)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        sess = cliutil.session(cfg, identity="supervisor")
        with sess:
            svc = SupervisorService(cfg, sess, stop=stop, is_sim=False if lab else None)
            token = declare_alive(sess, cfg.bus.rig, "supervisor")
            typer.echo(
                f"supervisor up on rig {cfg.bus.rig!r}; runs in {cfg.supervisor.runs_dir}/; "
                f"watching {', '.join(cfg.supervisor.watched)}",
                err=True,
            )
            try:
                svc.serve()
            finally:
                svc.close()
                token.undeclare()
        typer.echo("supervisor stopped", err=True)

    run_app = typer.Typer(help="Start, inspect and control the run on the supervisor.", no_args_is_help=True)
    app.add_typer(run_app, name="run")

    @run_app.command("start")
    def run_start(
        algo: Optional[str] = typer.Option(None, help="mppi | maxdiff | sac | pd (default: the preset's)"),
        task: Optional[str] = typer.Option(None, help="center | arbitrary"),
        preset: Optional[str] = typer.Option(None, help="center | arbitrary | paper | paper-arbitrary "
                                                        "(default: the task's preset, else the supervisor's)"),
        config: ConfigOpt = None,
        set_: SetOpt = None,
        run_id: Optional[str] = typer.Option(None, help="name of the run (default: time-task-algo)"),
        eval_steps: Optional[int] = typer.Option(None, help="evaluation steps per setpoint (default: the task's)"),
        resume: Optional[str] = typer.Option(None, help="continue run ID from its records (its supervisor died)"),
        connect: ConnectOpt = None,
        rig: RigOpt = None,
        zenoh_config: ZenohConfigOpt = None,
        as_json: bool = typer.Option(False, "--json", help="print the reply as one JSON object"),
    ):
        """Start a run: the supervisor publishes its schedule; the learner builds the agent and acts."""
        from services.cliutil import parse_sets
        from services.supervisor.controls import ControlError, start_request

        # the run's --preset/--config/--set go to the supervisor; the bus settings are the default preset's
        bus = cliutil.load(connect=connect, rig=rig, zenoh_config=zenoh_config)

        try:
            req = start_request(algo, task, preset, None, run_id, eval_steps)
        except ControlError as e:
            fail(str(e))
        if resume is not None:
            if any(x is not None for x in (algo, task, preset, config, run_id, eval_steps)) or set_:
                fail("--resume continues a run with its own config: give no other run options")
            _print(_rpc(bus, {"op": "start", "resume": True, "run_id": resume}), as_json,
                   keys=("run_id", "state", "step", "dir"))
            return
        req["overrides"] = parse_sets(set_)
        if config is not None:
            try:
                req["config_toml"] = config.read_text()
            except OSError as e:
                fail(f"cannot read {config}: {e.strerror}")
        _print(_rpc(bus, req), as_json, keys=("run_id", "state", "step", "dir"))

    def _control(op: str):
        @common_options
        def command(
            run_id: Optional[str] = typer.Option(None, help="the run (default: the current one)"),
            opts: Options = BUS_OPTIONS,
            as_json: bool = typer.Option(False, "--json", help="print the reply as one JSON object"),
        ):
            bus = opts.load()
            _print(_rpc(bus, {"op": op, "run_id": run_id}), as_json)

        command.__doc__ = {
            "status": "The run's state and step (with --json: one JSON object).",
            "pause": "Pause the run: the learner holds, the plate levels.",
            "resume": "Resume a paused run (a missing service keeps it paused).",
            "stop": "Stop the run; its records are closed.",
        }[op]
        return command

    for _op in ("status", "pause", "resume", "stop"):
        run_app.command(_op)(_control(_op))

    @app.command()
    @common_options
    def fault(
        kind: str = typer.Argument(..., help="buckle (→ actuation) | cut | wear (→ sim) | clear"),
        opts: Options = BUS_OPTIONS,
        as_json: bool = typer.Option(False, "--json"),
    ):
        """Inject a fault now (recorded in the run): buckle or cut three HSAs, or wear all six (sim)."""
        from services.supervisor.controls import ControlError, fault_request

        try:
            req = fault_request(kind)
        except ControlError as e:
            fail(str(e))
        bus = opts.load()
        _print(_rpc(bus, req), as_json, keys=("fault", "step"))

    @app.command("eval")
    @common_options
    def eval_(
        run_id: Optional[str] = typer.Option(None, help="the run (default: the current one)"),
        opts: Options = BUS_OPTIONS,
        as_json: bool = typer.Option(False, "--json"),
    ):
        """Run the task's evaluation protocol now (no learning, no exploration); training resumes after."""
        bus = opts.load()
        _print(_rpc(bus, {"op": "eval", "run_id": run_id}), as_json)

    @app.command()
    @common_options
    def status(
        seconds: float = typer.Option(1.0, help="how long to measure topic rates"),
        opts: Options = BUS_OPTIONS,
        as_json: bool = typer.Option(False, "--json", help="one JSON object, one entry per service"),
    ):
        """Every service: alive (liveliness), rate of its main topic, last error it reported."""
        from shared.bus import BusError, Subscriber, alive_services, request
        from shared.topics import query_key

        if seconds <= 0:
            fail("--seconds must be > 0")
        bus = opts.load()
        rig, connect = bus.bus.rig, list(bus.bus.connect)
        sess = cliutil.session(bus)
        with sess:
            subs = {name: Subscriber(sess, topic, rig) for name, topic in SERVICE_TOPICS.items()}
            t0 = time.monotonic()
            alive = alive_services(sess, rig, timeout_s=min(seconds, 1.0))
            time.sleep(max(0.0, seconds - (time.monotonic() - t0)))
            elapsed = time.monotonic() - t0
            counts = {name: sub.received for name, sub in subs.items()}
            for sub in subs.values():
                sub.close()
            errors, run = {}, None
            if "supervisor" in alive:
                try:
                    rep = request(sess, query_key(rig), {"op": "services"}, timeout_s=2.0)
                    errors = rep.get("last_error") or {}
                    run = rep.get("run")
                except BusError:
                    pass
        # the session opened, so the router answered
        out = {"router": {"alive": True, "topic": None, "rate_hz": None, "last_error": "", "endpoint": connect}}
        for name in sorted(set(SERVICE_TOPICS) | alive):
            topic = SERVICE_TOPICS.get(name)
            out[name] = {
                "alive": name in alive,
                "topic": topic,
                "rate_hz": round(counts[name] / elapsed, 2) if topic else None,
                "last_error": errors.get(name, ""),
            }
        if as_json:
            typer.echo(json.dumps(out))
            return
        for name, e in out.items():
            rate = f"{e['rate_hz']:7.1f} Hz on {e['topic']}" if e["topic"] else f"at {', '.join(connect)}"
            typer.echo(f"{name:11s} {'alive' if e['alive'] else 'DOWN ':5s} {rate}  {e['last_error']}")
        if run:
            typer.echo(f"run {run['run_id']}: {run['state']} at step {run['step']}")
