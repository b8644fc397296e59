"""The lab profile: zenoh user/password identities and the router's access control, built from the topic table.

A profile is a directory with one zenoh config per identity (``router.json5``,
``learner.json5``, ...) and the router's credentials file. Every process is
given the directory (``--zenoh-config DIR`` or ``$SOFTSTEWART_ZENOH_CONFIG``)
and picks its own file, so the router knows who is talking:

- only ``learner`` and ``teleop`` may publish commands;
- only ``supervisor`` may publish schedules, setpoints, faults, run events and
  puck releases, and only it may declare the supervisor's queryable;
- every other topic with one producer (state, telemetry, learner stats, the
  sim's frames, truth and clock) may be published by that producer only;
- only ``cli`` (the operator's commands, ``just up``), ``learner`` (which
  fetches its run's config there) and ``actuation`` (which fetches the run key
  its learner's commands are checked with) may query the supervisor;
- a session without a known user and password is refused at connection.

The rules are generated from ``shared.topics`` so they cannot drift from the
keys the services use. Passwords are random per profile and live only in the
generated directory (mode 0600), never in the repository. User/password
authentication identifies peers; it does not encrypt the traffic (zenoh's TLS
transport does, see docs/lab-setup.md).
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from pathlib import Path

from shared.topics import PREFIX, QUERY_LEARNER, QUERY_SUPERVISOR, topic

IDENTITIES = ("router", "sim", "perception", "actuation", "learner", "supervisor", "teleop", "cli")
CREDENTIALS_FILE = "credentials.txt"

# topic name → the identities that may publish it; topics not listed (alerts) are open to every identity.
# Every topic with one producer is locked to it: a forged state or clock moves the plate as surely as a command.
PUBLISHERS = {
    "command": ("learner", "teleop"),
    "schedule": ("supervisor",),
    "setpoint": ("supervisor",),
    "fault": ("supervisor",),
    "run_event": ("supervisor",),
    "release": ("supervisor",),
    "state": ("perception",),
    "telemetry": ("actuation",),
    "learner_stats": ("learner",),
    "frame": ("sim",),
    "truth": ("sim",),
    "clock": ("sim",),
}
QUERIERS = ("cli", "learner", "actuation")  # who may call the supervisor's queryable
QUERYABLE = ("supervisor",)  # who may answer it
LEARNER_QUERIERS = ("supervisor", "cli")  # who may ask the learner for the commands it sent

_ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def _key(suffix: str) -> str:
    return f"{PREFIX}/*/{suffix}"


def access_control(identities: Iterable[str] = IDENTITIES) -> dict:
    """The router's ``access_control`` section: deny by default, allow known users, deny the protected keys.

    Zenoh lets a deny rule win over an allow rule for the same subject, so each
    protected key is denied to every identity not in its list of writers.
    """
    ids = [i for i in identities if i != "router"]
    rules: list[dict] = [
        {
            "id": "known",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": _ALL_MESSAGES,
            "key_exprs": [f"{PREFIX}/**"],
        }
    ]
    subjects = [{"id": f"user-{i}", "usernames": [i]} for i in ids]
    policies = [{"rules": ["known"], "subjects": [f"user-{i}" for i in ids]}]

    def deny(rule_id: str, messages: list[str], keys: list[str], allowed: Iterable[str]) -> None:
        others = [i for i in ids if i not in set(allowed)]
        if not others:
            return
        rules.append(
            {"id": rule_id, "permission": "deny", "flows": ["ingress"], "messages": messages, "key_exprs": keys}
        )
        policies.append({"rules": [rule_id], "subjects": [f"user-{i}" for i in others]})

    by_writers: dict[tuple[str, ...], list[str]] = {}
    for name, writers in PUBLISHERS.items():
        by_writers.setdefault(tuple(writers), []).append(_key(topic(name).suffix))
    for writers, keys in by_writers.items():
        deny(f"publish-only-{'-'.join(writers)}", ["put", "delete"], keys, writers)
    rpc = [_key(QUERY_SUPERVISOR)]
    deny("query-supervisor", ["query"], rpc, QUERIERS)
    deny("answer-supervisor", ["declare_queryable", "reply"], rpc, QUERYABLE)
    lrpc = [_key(QUERY_LEARNER)]
    deny("query-learner", ["query"], lrpc, LEARNER_QUERIERS)
    deny("answer-learner", ["declare_queryable", "reply"], lrpc, ("learner",))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _usrpwd(user: str, password: str, dictionary: Path | None = None) -> dict:
    out = {"user": user, "password": password}
    if dictionary is not None:
        out["dictionary_file"] = str(dictionary)
    return {"transport": {"auth": {"usrpwd": out}}}


def write_profile(directory: Path, identities: Iterable[str] = IDENTITIES, force: bool = False) -> list[Path]:
    """Write a lab profile into ``directory``: one ``<identity>.json5`` each and the router's credentials.

    Refuses to overwrite an existing profile unless ``force`` (new passwords lock
    out every machine that still has the old files).
    """
    identities = tuple(identities)
    directory = Path(directory)
    if (directory / "router.json5").exists() and not force:
        raise FileExistsError(f"{directory} already holds a profile (pass --force to replace its passwords)")
    directory.mkdir(parents=True, exist_ok=True)
    passwords = {i: secrets.token_urlsafe(18) for i in identities}
    creds = directory / CREDENTIALS_FILE
    written = []

    def write(path: Path, text: str) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(path, 0o600)
        written.append(path)

    write(creds, "".join(f"{i}:{passwords[i]}\n" for i in identities if i != "router"))
    for ident in identities:
        conf = _usrpwd(ident, passwords[ident], Path(CREDENTIALS_FILE) if ident == "router" else None)
        if ident == "router":
            conf["access_control"] = access_control(identities)
        header = (
            f"// softstewart lab profile: the zenoh config of the {ident!r} identity.\n"
            "// Generated by `softstewart lab-profile`; copy the directory to every machine of the rig\n"
            "// (the router alone needs credentials.txt, found beside this file). Endpoints come from the project.\n"
        )
        write(directory / f"{ident}.json5", header + json.dumps(conf, indent=2) + "\n")
    return written
