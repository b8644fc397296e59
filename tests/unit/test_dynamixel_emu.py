"""The Dynamixel emulator: wire format, control-table rules, and the real dynamixel-sdk as its client."""

from __future__ import annotations

import random
import time

import pytest

from services.sim import dynamixel_emu as dx


def _status(raw: bytes) -> list[dx.Packet]:
    pkts = dx.PacketParser().feed(raw, 0.0)
    assert all(p.inst == dx.INST_STATUS and p.crc_ok for p in pkts)
    return pkts


def _emu(**kw):
    return dx.ServoBusEmulator(dx.IdealServos(), **kw)


# --- wire format ------------------------------------------------------------------------------------


def test_crc_matches_the_robotis_manual_example():
    # the e-Manual's ping to ID 1: FF FF FD 00 01 03 00 01 19 4E
    assert dx.crc16(bytes.fromhex("FFFFFD00010300 01".replace(" ", ""))) == 0x4E19
    assert dx.build_packet(1, dx.INST_PING) == bytes.fromhex("FFFFFD0001030001194E")


def test_byte_stuffing_round_trips_and_hides_false_headers():
    body = bytes([0x03, 0x74, 0x00, 0xFF, 0xFF, 0xFD, 0x00, 0xFF, 0xFF, 0xFD])
    stuffed = dx.stuff(body)
    assert stuffed.count(b"\xff\xff\xfd\xfd") == 2 and len(stuffed) == len(body) + 2
    assert dx.unstuff(stuffed) == body
    pkt = dx.build_packet(2, dx.INST_WRITE, body[1:])
    (parsed,) = dx.PacketParser().feed(pkt, 0.0)
    assert parsed.crc_ok and parsed.params == body[1:]


def test_parser_skips_garbage_and_finds_packets_split_across_reads():
    p = dx.PacketParser()
    pkt = dx.build_packet(3, dx.INST_READ, bytes([132, 0, 4, 0]))
    stream = b"\x00\x13garbage\xff\xff" + pkt + pkt
    got = []
    for i in range(0, len(stream), 5):
        got += p.feed(stream[i : i + 5], 0.0)
    assert [(x.dxl_id, x.inst, x.crc_ok) for x in got] == [(3, dx.INST_READ, True)] * 2
    assert p.garbage_bytes == len(b"\x00\x13garbage\xff\xff")


def test_parser_resyncs_after_a_bad_crc_or_a_corrupt_length():
    p = dx.PacketParser()
    good = dx.build_packet(1, dx.INST_PING)
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    corrupt_len = dx.HEADER + bytes([1, 0xF0, 0x00, 0x01])  # claims 240 bytes, then real packets follow
    got = p.feed(bytes(bad) + corrupt_len + good * 30, 0.0)
    assert got[0].crc_ok is False and got[0].dxl_id == 1
    assert sum(x.crc_ok for x in got) == 30
    # a partial packet that never completes is dropped after the stall time
    p2 = dx.PacketParser(stall_s=0.05)
    assert p2.feed(good[:6], 0.0) == [] and p2.feed(b"", 0.01) == []
    assert p2.feed(b"", 0.2) == [] and p2.stalled == 1 and len(p2.buf) < 6
    assert p2.feed(good, 0.3)[0].crc_ok


# --- protocol logic without a pty -------------------------------------------------------------------


def test_ping_read_write_and_unsigned_readback():
    emu = _emu()
    (st,) = _status(emu.receive(dx.build_packet(4, dx.INST_PING)))
    assert st.dxl_id == 4 and st.params[0] == 0 and int.from_bytes(st.params[1:3], "little") == 1020
    # extended mode needs torque off, then a negative goal reads back as its unsigned 32-bit form
    emu.receive(dx.build_packet(4, dx.INST_WRITE, bytes([11, 0, 4])))
    emu.receive(
        dx.build_packet(4, dx.INST_WRITE, bytes([116, 0]) + (-3000).to_bytes(4, "little", signed=True))
    )
    (st,) = _status(emu.receive(dx.build_packet(4, dx.INST_READ, bytes([116, 0, 4, 0]))))
    assert st.params[0] == 0 and int.from_bytes(st.params[1:], "little") == (-3000) & 0xFFFFFFFF
    assert emu.goal_ticks()[3] == -3000


def test_access_rules_are_enforced_like_a_servo():
    emu = _emu()

    def w(addr, data):
        return _status(emu.receive(dx.build_packet(1, dx.INST_WRITE, bytes([addr, 0]) + data)))[0]

    assert w(dx.ADDR_PRESENT_POSITION, bytes(4)).params[0] == dx.ERR_ACCESS  # read-only
    assert w(dx.ADDR_OPERATING_MODE, bytes([7])).params[0] == dx.ERR_DATA_RANGE  # no mode 7
    assert w(dx.ADDR_TORQUE_ENABLE, bytes([1])).params[0] == 0
    assert w(dx.ADDR_OPERATING_MODE, bytes([4])).params[0] == dx.ERR_ACCESS  # EEPROM with torque on
    assert (
        w(dx.ADDR_GOAL_POSITION, (5000).to_bytes(4, "little")).params[0] == dx.ERR_DATA_LIMIT
    )  # mode 3: 0..4095
    (st,) = _status(emu.receive(dx.build_packet(1, dx.INST_READ, bytes([200, 0, 100, 0]))))
    assert st.params[0] == dx.ERR_ACCESS
    (st,) = _status(emu.receive(dx.build_packet(1, 0x42)))  # unknown instruction
    assert st.params[0] == dx.ERR_INSTRUCTION


def test_bad_crc_addressed_to_a_servo_gets_a_crc_error_and_broadcast_gets_silence():
    emu = _emu()
    pkt = bytearray(dx.build_packet(2, dx.INST_PING))
    pkt[-2] ^= 1
    (st,) = _status(emu.receive(bytes(pkt)))
    assert st.dxl_id == 2 and st.params[0] == dx.ERR_CRC
    bc = bytearray(dx.build_packet(dx.BROADCAST_ID, dx.INST_WRITE, bytes([64, 0, 1])))
    bc[-1] ^= 1
    assert emu.receive(bytes(bc)) == b""
    assert emu.torque_on() == (False,) * 6
    noise = bytes(random.Random(7).randrange(256) for _ in range(5000))
    replies = dx.PacketParser().feed(emu.receive(noise + dx.build_packet(1, dx.INST_PING)), 0.0)
    assert [(p.dxl_id, p.params[0]) for p in replies][-1] == (
        1,
        0,
    )  # noise never raises; the ping after it works


def test_sync_write_and_sync_read_cover_all_six_in_order():
    emu = _emu()
    params = bytes([116, 0, 4, 0]) + b"".join(
        bytes([i]) + (2000 + i).to_bytes(4, "little") for i in range(1, 7)
    )
    assert emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_SYNC_WRITE, params)) == b""
    assert emu.goal_ticks() == tuple(2000 + i for i in range(1, 7))
    out = _status(
        emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_SYNC_READ, bytes([116, 0, 4, 0, 6, 2, 9, 1])))
    )
    assert [p.dxl_id for p in out] == [6, 2, 1]  # in request order; the absent ID 9 stays silent
    assert [int.from_bytes(p.params[1:], "little") for p in out] == [2006, 2002, 2001]


def test_hardware_error_latches_turns_torque_off_and_needs_a_reboot():
    emu = _emu()
    emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_WRITE, bytes([64, 0, 1])))
    assert emu.torque_on() == (True,) * 6
    emu.inject_hw_error(3, dx.HW_OVERLOAD)
    assert emu.torque_on() == (True, True, False, True, True, True)
    (st,) = _status(emu.receive(dx.build_packet(3, dx.INST_READ, bytes([70, 0, 1, 0]))))
    assert st.params[0] & dx.ERR_ALERT and st.params[1] == dx.HW_OVERLOAD
    (st,) = _status(emu.receive(dx.build_packet(3, dx.INST_WRITE, bytes([64, 0, 1]))))
    assert st.params[0] == dx.ERR_ALERT | dx.ERR_RESULT_FAIL and not emu.torque_on()[2]
    _status(emu.receive(dx.build_packet(3, dx.INST_REBOOT)))
    (st,) = _status(emu.receive(dx.build_packet(3, dx.INST_READ, bytes([70, 0, 1, 0]))))
    assert st.params == bytes([0, 0])
    (st,) = _status(emu.receive(dx.build_packet(3, dx.INST_WRITE, bytes([64, 0, 1]))))
    assert st.params[0] == 0 and emu.torque_on()[2]


def test_status_return_level_zero_silences_everything_but_ping():
    emu = _emu()
    _status(
        emu.receive(dx.build_packet(5, dx.INST_WRITE, bytes([68, 0, 0])))
    )  # the reply to this still comes
    assert emu.receive(dx.build_packet(5, dx.INST_READ, bytes([132, 0, 4, 0]))) == b""
    assert len(_status(emu.receive(dx.build_packet(5, dx.INST_PING)))) == 1


# --- the real dynamixel-sdk over a pseudo-terminal --------------------------------------------------


@pytest.fixture
def sdk(tmp_path, monkeypatch):
    from dynamixel_sdk import PacketHandler, PortHandler, port_handler

    # the SDK's reply timeout assumes a dedicated host (2 x 16 ms); a shared 2-core box needs slack
    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 50)

    emu = _emu()
    link = dx.PtyLink(emu, link=tmp_path / "ttyDXL")
    port = PortHandler(str(tmp_path / "ttyDXL"))
    try:
        assert port.openPort() and port.setBaudRate(1_000_000)
        yield emu, port, PacketHandler(2.0)
    finally:
        if port.is_open:
            port.closePort()
        link.close()
    assert not (tmp_path / "ttyDXL").exists()  # the link goes with the emulator


def test_sdk_ping_read_write_reboot(sdk):
    from dynamixel_sdk import COMM_RX_TIMEOUT, COMM_SUCCESS

    emu, port, ph = sdk
    for i in range(1, 7):
        assert ph.ping(port, i) == (1020, COMM_SUCCESS, 0)
    assert ph.ping(port, 7)[1] == COMM_RX_TIMEOUT
    assert ph.write1ByteTxRx(port, 2, dx.ADDR_OPERATING_MODE, 4) == (COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, dx.ADDR_OPERATING_MODE) == (4, COMM_SUCCESS, 0)
    assert ph.write2ByteTxRx(port, 2, dx.ADDR_POSITION_P_GAIN, 640) == (COMM_SUCCESS, 0)
    assert ph.read2ByteTxRx(port, 2, dx.ADDR_POSITION_P_GAIN) == (640, COMM_SUCCESS, 0)
    assert ph.write4ByteTxRx(port, 2, dx.ADDR_PROFILE_VELOCITY, 123456) == (COMM_SUCCESS, 0)
    assert ph.read4ByteTxRx(port, 2, dx.ADDR_PROFILE_VELOCITY) == (123456, COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 2, dx.ADDR_TORQUE_ENABLE, 1) == (COMM_SUCCESS, 0)
    emu.inject_hw_error(2, dx.HW_OVERHEATING)
    value, res, err = ph.read1ByteTxRx(port, 2, dx.ADDR_HW_ERROR)
    assert (value, res) == (dx.HW_OVERHEATING, COMM_SUCCESS) and err & dx.ERR_ALERT
    assert ph.reboot(port, 2)[0] == COMM_SUCCESS
    assert ph.read1ByteTxRx(port, 2, dx.ADDR_HW_ERROR) == (0, COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 2, dx.ADDR_OPERATING_MODE)[0] == 4  # EEPROM survives a reboot


def test_sdk_sync_write_goals_and_sync_read_positions(sdk):
    from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite

    emu, port, ph = sdk
    for i in range(1, 7):
        ph.write1ByteTxRx(port, i, dx.ADDR_OPERATING_MODE, 4)
        ph.write1ByteTxRx(port, i, dx.ADDR_TORQUE_ENABLE, 1)
    goals = {i: 2048 + (-1) ** i * 100 * i for i in range(1, 7)}
    sw = GroupSyncWrite(port, ph, dx.ADDR_GOAL_POSITION, 4)
    for i, g in goals.items():
        sw.addParam(i, list(int(g).to_bytes(4, "little", signed=True)))
    assert sw.txPacket() == COMM_SUCCESS
    sr = GroupSyncRead(port, ph, dx.ADDR_PRESENT_CURRENT, 21)  # current .. temperature in one read
    for i in goals:
        sr.addParam(i)
    # until every servo is at its goal (a read may catch one a tick short of it: wait on what is asserted)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        assert sr.txRxPacket() == COMM_SUCCESS
        pos = {i: sr.getData(i, dx.ADDR_PRESENT_POSITION, 4) for i in goals}
        if pos == goals:
            break
        time.sleep(0.02)
    assert pos == goals
    assert all(sr.getData(i, dx.ADDR_PRESENT_TEMPERATURE, 1) == 30 for i in goals)
    assert emu.goal_ticks() == tuple(goals.values())


# --- baud rates and IDs (what the bring-up commands meet) -------------------------------------------


def test_a_servo_hears_only_its_own_baud_rate_and_keeps_a_new_one_in_eeprom():
    emu = dx.ServoBusEmulator(dx.IdealServos(n=2), ids=(1, 2), bauds=(dx.FACTORY_BAUD, 3))
    emu.set_line_speed(57600)
    assert [p.dxl_id for p in _status(emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_PING)))] == [1]
    assert emu.receive(dx.build_packet(2, dx.INST_PING)) == b""  # at 1 Mbps: noise to it
    (st,) = _status(emu.receive(dx.build_packet(1, dx.INST_WRITE, bytes([dx.ADDR_BAUD, 0, 9]))))
    assert st.params[0] == dx.ERR_DATA_RANGE  # no such baud rate register value
    (st,) = _status(emu.receive(dx.build_packet(1, dx.INST_WRITE, bytes([dx.ADDR_BAUD, 0, 3]))))
    assert st.params[0] == 0  # answered at the old speed
    assert emu.receive(dx.build_packet(1, dx.INST_PING)) == b""
    emu.set_line_speed(1_000_000)
    emu.receive(dx.build_packet(1, dx.INST_REBOOT))
    assert sorted(p.dxl_id for p in _status(emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_PING)))) == [1, 2]
    emu.set_line_speed(38400)  # a speed no XM430 has (a raw pty left at its default): not filtered
    assert len(_status(emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_PING)))) == 2


def test_an_id_change_needs_torque_off_and_two_servos_with_one_id_collide():
    emu = dx.ServoBusEmulator(dx.IdealServos(n=2), ids=(1, 1))
    pkts = dx.PacketParser().feed(emu.receive(dx.build_packet(1, dx.INST_PING)), 0.0)
    assert pkts and not any(p.crc_ok for p in pkts)
    emu.servos[0].table[dx.ADDR_ID] = 3
    (st,) = _status(emu.receive(dx.build_packet(3, dx.INST_WRITE, bytes([dx.ADDR_TORQUE_ENABLE, 0, 1]))))
    (st,) = _status(emu.receive(dx.build_packet(3, dx.INST_WRITE, bytes([dx.ADDR_ID, 0, 4]))))
    assert st.params[0] == dx.ERR_ACCESS  # EEPROM with torque on
    emu.receive(dx.build_packet(3, dx.INST_WRITE, bytes([dx.ADDR_TORQUE_ENABLE, 0, 0])))
    emu.receive(dx.build_packet(3, dx.INST_WRITE, bytes([dx.ADDR_ID, 0, 4])))
    assert [p.dxl_id for p in _status(emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_PING)))] == [1, 4]
