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
    add_completion=False,
    pretty_exceptions_enable=False,
)

# (module, what it adds). A module listed here that is not there yet is skipped,
# so areas can land one at a time.
_AREAS = (
    "services.sim.cli",  # sim run, sim serve
    "services.learner.cli",  # bench planner, learner
    "services.learner.service_cli",  # learner (the service)
    "services.trainer_cli",  # train, report
    "services.bustools",  # router, topics, echo, hz, pub
    "services.perception.cli",  # perception
    "services.actuation.cli",  # actuation, teleop
    "services.supervisor.cli",  # supervisor, run, fault, eval, status
)

for _mod in _AREAS:
    try:
        _m = importlib.import_module(_mod)
    except ModuleNotFoundError as e:
        if e.name != _mod:
            raise
        continue
    _m.register(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
