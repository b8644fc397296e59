"""The per-run key and the MAC on Commands (issue 18): a copied identity string is not enough to forge a step."""

from __future__ import annotations

import msgspec
import pytest

from shared import rundir, runkey
from shared import schemas as s


def _cmd(**kw):
    fields = {"seq": 7, "action": (0.25, -0.5), "source": "learner", "state_seq": 41, "state_capture_ns": 123,
              "run_id": "r", "sender": "L", "stamp_ns": 99}
    return s.Command(**{**fields, **kw})


def test_both_ends_derive_the_same_key_and_a_third_party_does_not():
    learner, supervisor, sniffer = runkey.KeyPair(), runkey.KeyPair(), runkey.KeyPair()
    k1 = runkey.derive(learner, supervisor.public, "r", "L")
    k2 = runkey.derive(supervisor, learner.public, "r", "L")
    assert k1 == k2 and len(k1) == runkey.KEY_BYTES
    # someone who saw both publics but holds neither private exponent gets another key
    assert runkey.derive(sniffer, learner.public, "r", "L") != k1
    assert runkey.derive(sniffer, supervisor.public, "r", "L") != k1
    # the key is bound to the run and the learner it was agreed for
    assert runkey.derive(learner, supervisor.public, "other", "L") != k1
    assert runkey.derive(learner, supervisor.public, "r", "M") != k1
    # a fresh exchange gives a fresh key
    assert runkey.derive(runkey.KeyPair(), supervisor.public, "r", "L") != k1


@pytest.mark.parametrize("bad", ["0", "1", format(runkey.P - 1, "x"), format(runkey.P, "x"), "zz", "", "ff" * 300])
def test_a_peer_public_outside_the_group_is_refused(bad):
    with pytest.raises(ValueError):
        runkey.derive(runkey.KeyPair(), bad, "r", "L")


def test_a_sealed_command_verifies_only_unchanged_and_under_its_key():
    key = runkey.derive(runkey.KeyPair(), runkey.KeyPair().public, "r", "L")
    sealed = runkey.seal(key, _cmd())
    assert len(sealed.mac) == 2 * runkey.MAC_BYTES and runkey.verify(key, sealed)
    # over the wire and back (the held-commands RPC goes through JSON-ready builtins)
    assert runkey.verify(key, msgspec.msgpack.decode(msgspec.msgpack.encode(sealed), type=s.Command))
    assert runkey.verify(key, msgspec.convert(msgspec.to_builtins(sealed), s.Command))
    assert runkey.verify(key, msgspec.structs.replace(sealed, stamp_ns=5))  # the stamp is not covered
    for change in ({"seq": 8}, {"action": (0.25, -0.5000001)}, {"run_id": "r2"}, {"sender": "X"},
                   {"source": "teleop"}, {"state_seq": 42}, {"state_capture_ns": 124}):
        assert not runkey.verify(key, msgspec.structs.replace(sealed, **change)), change
    assert not runkey.verify(key, _cmd())  # unsealed
    other = runkey.derive(runkey.KeyPair(), runkey.KeyPair().public, "r", "L")
    assert not runkey.verify(other, sealed)
    assert not runkey.verify(key, runkey.seal(other, _cmd()))


def test_the_kept_key_is_for_the_owner_only_and_reads_back(tmp_path):
    key = bytes(range(32))
    path = rundir.write_run_key(tmp_path, "L", key)
    assert path.stat().st_mode & 0o777 == 0o600
    assert rundir.read_run_key(tmp_path) == ("L", key)
    rundir.write_run_key(tmp_path, "M", key[::-1])  # replaced whole
    assert rundir.read_run_key(tmp_path) == ("M", key[::-1]) and not list(tmp_path.glob("*.tmp"))
    rundir.remove_run_key(tmp_path)
    assert rundir.read_run_key(tmp_path) is None
    (tmp_path / rundir.RUN_KEY).write_text("{")
    with pytest.raises(rundir.RunDirError):
        rundir.read_run_key(tmp_path)


def test_an_older_command_without_a_mac_still_decodes():
    old = msgspec.msgpack.encode(s._CommandFields(seq=3, action=(0.1, 0.2), run_id="r", sender="L"))
    cmd = msgspec.msgpack.decode(old, type=s.Command)
    assert cmd.mac == "" and cmd.seq == 3 and cmd.sender == "L"
    # and an older peer reads a sealed one as before
    new = msgspec.msgpack.encode(s.Command(seq=3, action=(0.1, 0.2), run_id="r", sender="L", mac="ab"))
    assert msgspec.msgpack.decode(new, type=s._CommandFields).seq == 3
