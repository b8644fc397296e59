"""The lab profile's access control, generated from the topic table, and the files it writes."""

from __future__ import annotations

import json
import stat

import pytest

from services.router.profile import IDENTITIES, access_control, write_profile
from shared.bus import BusError, make_config, zenoh_config_path


def _denied_to(acl: dict, key_suffix: str, message: str) -> set[str]:
    rules = {r["id"]: r for r in acl["rules"] if r["permission"] == "deny"}
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    out: set[str] = set()
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            r = rules.get(rid)
            if r and message in r["messages"] and any(k.endswith(key_suffix) for k in r["key_exprs"]):
                out |= {u for s in pol["subjects"] for u in subjects[s]}
    return out


def test_only_learner_and_teleop_may_command_only_the_supervisor_may_schedule():
    acl = access_control()
    users = set(IDENTITIES) - {"router"}
    assert acl["default_permission"] == "deny"
    assert users - _denied_to(acl, "learner/command", "put") == {"learner", "teleop"}
    for suffix in ("supervisor/schedule", "supervisor/setpoint", "supervisor/fault"):
        assert users - _denied_to(acl, suffix, "put") == {"supervisor"}
    # actuation asks it for the run key its learner's commands are checked with
    assert users - _denied_to(acl, "supervisor/rpc", "query") == {"cli", "learner", "actuation"}
    assert users - _denied_to(acl, "supervisor/rpc", "declare_queryable") == {"supervisor"}
    assert users - _denied_to(acl, "perception/state", "put") == {"perception"}
    assert users - _denied_to(acl, "sim/clock", "put") == {"sim"}
    assert _denied_to(acl, "alert", "put") == set()  # every service raises alerts


def test_profile_files_are_private_and_each_identity_loads(tmp_path):
    files = write_profile(tmp_path / "lab")
    assert {f.name for f in files} == {f"{i}.json5" for i in IDENTITIES} | {"credentials.txt"}
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600
    creds = (tmp_path / "lab" / "credentials.txt").read_text().split()
    assert len(creds) == len(IDENTITIES) - 1 and len({c.split(":")[1] for c in creds}) == len(creds)
    conf = make_config("router", (), ("tcp/127.0.0.1:0",), tmp_path / "lab", identity="router")
    dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
    assert dictionary == str((tmp_path / "lab" / "credentials.txt").resolve())  # beside the file, not the cwd
    with pytest.raises(FileExistsError):
        write_profile(tmp_path / "lab")


def test_a_profile_without_the_identity_or_a_missing_file_is_a_clear_error(tmp_path, monkeypatch):
    write_profile(tmp_path / "lab", identities=("router", "cli"))
    with pytest.raises(BusError, match="no learner.json5"):
        zenoh_config_path(tmp_path / "lab", "learner")
    with pytest.raises(BusError, match="does not exist"):
        zenoh_config_path(tmp_path / "nope.json5")
    monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "lab" / "cli.json5"))
    assert zenoh_config_path(None) == tmp_path / "lab" / "cli.json5"
    monkeypatch.setenv("SOFTSTEWART_ZENOH_CONFIG", str(tmp_path / "lab"))
    assert zenoh_config_path(None, "router") == tmp_path / "lab" / "router.json5"
