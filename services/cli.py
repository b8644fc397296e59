"""The `softstewart` command line: the composition root, the one place that knows every service.

Each area registers its commands from its own small module (``register(app)``);
those modules import the heavy parts (torch, zenoh, OpenCV) inside the command
bodies, so ``softstewart --help`` stays fast.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="softstewart",
    help="Single-shot RL for a soft HSA Stewart platform balancing a puck: sim, rig services, training, runs.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
)

# (module, what it adds); an area that fails to import fails the CLI loudly.
_AREAS = (
    "services.router.cli",  # router, lab-profile, topics, echo, hz, pub
    "services.sim.cli",  # sim run, sim serve
    "services.perception.cli",  # perception, calibrate camera|plate
    "services.actuation.cli",  # actuation, teleop, servo scan|read|torque off|set-id|set-baud|neutral
    "services.learner.cli",  # learner
    "services.supervisor.cli",  # supervisor, run, fault, eval, status
    "services.runs.cli",  # train, reproduce, report
    "services.doctor.cli",  # doctor
    "services.dashboard.cli",  # dashboard
    "services.recorder.cli",  # record, replay
    "services.launcher.cli",  # logs
    "bench.cli",  # bench planner
)

for _mod in _AREAS:
    importlib.import_module(_mod).register(app)


def main() -> None:
    from shared.priority import follow_nice

    follow_nice()  # a niced service or sweep in a session of its own: its nice must hold against the others
    app()


if __name__ == "__main__":
    main()
