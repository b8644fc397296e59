"""DynamixelServoBus (the actuation side, through dynamixel-sdk) against the emulator on a pty."""

from __future__ import annotations

import time

import pytest

from services.actuation.servo_bus import DynamixelServoBus, ServoBusError
from services.sim import dynamixel_emu as dx


class LateReplyEmulator(dx.ServoBusEmulator):
    """Puts a stray status packet (a late reply to some older read of 30 bytes) before its next answers."""

    stray = 0

    def receive(self, data, now_s=None):
        out = super().receive(data, now_s)
        if out and self.stray:
            self.stray -= 1
            out = dx.status_packet(1, 0, bytes(range(30))) + out
        return out


@pytest.fixture
def bus_and_emu(tmp_path):
    emu = LateReplyEmulator(dx.IdealServos(rate_ticks_per_s=1e6))
    link = dx.PtyLink(emu, link=tmp_path / "tty")
    bus = DynamixelServoBus(str(tmp_path / "tty"))
    try:
        yield bus, emu
    finally:
        bus.set_torque(False)
        bus.close()
        link.close()


def test_setup_torque_goals_and_telemetry(bus_and_emu):
    bus, emu = bus_and_emu
    assert bus.ping_all() == {i: 1020 for i in range(1, 7)}
    bus.setup(operating_mode=4, profile_velocity=0)
    assert [emu.servo(i).table[dx.ADDR_OPERATING_MODE] for i in range(1, 7)] == [4] * 6
    assert bus.set_torque(True) == [] and emu.torque_on() == (True,) * 6
    goals = [-3000, 2048, 5000, 100, 2048 + 4096 * 3, -1]
    bus.write_goals(goals)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        r = bus.read()
        if list(r.position_ticks) == goals:
            break
        time.sleep(0.02)
    assert list(r.position_ticks) == goals  # signed ticks round-trip, extended range
    assert r.torque_on == (True,) * 6 and r.hw_error == (0,) * 6 and r.temperature_c == (30,) * 6
    assert not r.any_error


def test_hardware_error_is_read_and_cleared_by_a_reboot(bus_and_emu):
    bus, emu = bus_and_emu
    bus.setup()
    bus.set_torque(True)
    emu.inject_hw_error(2, dx.HW_OVERLOAD | dx.HW_OVERHEATING)
    r = bus.read()
    assert r.hw_error[1] == 0x24 and r.torque_on[1] is False and r.torque_on[0] is True
    errors = bus.set_torque(True)
    assert len(errors) == 1 and "servo 2" in errors[0]  # refused until rebooted
    bus.reboot(2)
    assert bus.read().hw_error == (0,) * 6
    assert bus.set_torque(True) == []


def test_a_late_reply_to_another_request_is_not_taken_for_data(bus_and_emu):
    bus, emu = bus_and_emu
    bus.setup()
    emu.stray = 2  # before the state reply and before the motion reply
    r = bus.read()
    assert r.hw_error == (0,) * 6 and r.torque_on == (False,) * 6 and r.position_ticks == (2048,) * 6


def test_values_no_servo_reports_are_a_bus_error_not_a_fault(bus_and_emu):
    bus, emu = bus_and_emu
    emu.servo(4).table[dx.ADDR_HW_ERROR] = 0x42  # bits an XM430 does not define
    with pytest.raises(ServoBusError, match="implausible"):
        bus.read()


def test_missing_servo_is_named(tmp_path):
    emu = dx.ServoBusEmulator(dx.IdealServos(n=5), ids=(1, 2, 3, 4, 5))
    with dx.PtyLink(emu, link=tmp_path / "tty"):
        bus = DynamixelServoBus(str(tmp_path / "tty"), min_timeout_ms=20)
        try:
            with pytest.raises(ServoBusError, match="servo\\(s\\) 6 do not answer"):
                bus.ping_all()
            with pytest.raises(ServoBusError, match="servo 6"):
                bus.read()
        finally:
            bus.close()


def test_usb_latency_timer_is_found_for_a_usb_port_and_none_for_a_pty(tmp_path):
    from services.actuation.servo_bus import usb_latency_timer_ms

    (tmp_path / "sys" / "ttyUSB0").mkdir(parents=True)
    (tmp_path / "sys" / "ttyUSB0" / "latency_timer").write_text("16\n")
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / "ttyUSB0").write_text("")
    (tmp_path / "u2d2").symlink_to(tmp_path / "dev" / "ttyUSB0")  # a udev-style by-id link
    assert usb_latency_timer_ms(str(tmp_path / "u2d2"), sysfs=str(tmp_path / "sys")) == 16
    assert usb_latency_timer_ms("/dev/pts/0", sysfs=str(tmp_path / "sys")) is None
