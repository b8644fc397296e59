"""Every command that talks to the bus takes the same common options, with the same environment variables."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer
import typer.main
from typer.testing import CliRunner

from services.cli import app
from services.cliutil import BUS_OPTIONS, Options, common_options
from shared.bus import ENV_CONNECT, ENV_RIG, ENV_ZENOH_CONFIG, ENV_ZENOH_CONFIG_NATIVE

ENVS = (ENV_CONNECT, ENV_RIG, ENV_ZENOH_CONFIG, ENV_ZENOH_CONFIG_NATIVE)
COMMON = {"preset", "config", "set_", "connect", "rig", "zenoh_config"}


def _commands(cmd, path: str = ""):
    if hasattr(cmd, "commands"):  # a group (typer's click)
        for name, sub in cmd.commands.items():
            yield from _commands(sub, f"{path} {name}".strip())
    else:
        yield path, cmd


def _env(p) -> tuple[str, ...]:
    e = p.envvar
    return tuple(e) if isinstance(e, (list, tuple)) else ((e,) if e else ())


def test_bus_commands_share_the_common_options_and_environment_variables():
    on_bus = []
    for path, cmd in _commands(typer.main.get_command(app)):
        params = {p.name: p for p in cmd.params}
        if "connect" not in params and "zenoh_config" not in params:
            assert "set_" in params or "config" not in params, f"`{path}` takes --config but not --set"
            continue
        on_bus.append(path)
        want = COMMON - ({"connect", "rig"} if path == "router" else set())  # the router listens, has no rig
        assert want <= set(params), f"`{path}` lacks {sorted(want - set(params))}"
        if "connect" in params:
            assert _env(params["connect"]) == (ENV_CONNECT,) and params["connect"].opts == ["--connect"], path
            assert _env(params["rig"]) == (ENV_RIG,), path
        assert _env(params["zenoh_config"]) == (ENV_ZENOH_CONFIG, ENV_ZENOH_CONFIG_NATIVE), path
        assert params["set_"].opts == ["--set"] and params["preset"].default is None, path
    assert {"router", "actuation", "teleop", "perception", "learner", "supervisor", "sim serve", "run start",
            "status", "echo", "pub", "doctor", "calibrate plate"} <= set(on_bus)


def test_common_options_stand_in_place_of_the_marked_parameter_and_reach_the_command_as_one(tmp_path):
    got = {}
    demo = typer.Typer(add_completion=False)

    @demo.command()
    @common_options
    def show(
        name: str = typer.Argument(...),
        opts: Options = BUS_OPTIONS,
        as_json: bool = typer.Option(False, "--json"),
    ):
        got.update(name=name, opts=opts, as_json=as_json)

    cfg = tmp_path / "over.toml"
    cfg.write_text("[bus]\nrig = \"from-file\"\n")
    res = CliRunner().invoke(demo, ["x", "--set", "bus.rig=\"r\"", "--connect", "tcp/a:1 tcp/b:2", "--config",
                                    str(cfg), "--json"], env=dict.fromkeys(ENVS))
    assert res.exit_code == 0, res.output
    assert got["name"] == "x" and got["as_json"] is True
    assert got["opts"] == Options(None, Path(cfg), ['bus.rig="r"'], ["tcp/a:1 tcp/b:2"], None, None)
    loaded = got["opts"].load()
    assert loaded.bus.rig == "r" and list(loaded.bus.connect) == ["tcp/a:1", "tcp/b:2"]  # --set over --config
    params = [p.name for p in typer.main.get_command(demo).params]
    assert params == ["name", "preset", "config", "set_", "connect", "rig", "zenoh_config", "as_json"]

    with pytest.raises(TypeError, match="CONFIG_OPTIONS or BUS_OPTIONS"):
        common_options(lambda preset=None: None)
