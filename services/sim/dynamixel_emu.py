"""Six XM430-W350-T servos emulated as one Dynamixel Protocol 2.0 bus, on a pseudo-terminal.

The real client (dynamixel-sdk) talks to this exactly as to a U2D2 on the lab
rig: the actuation service cannot tell the difference. Three layers:

- wire format, pure functions: ``crc16``, ``stuff``/``unstuff``,
  ``build_packet`` and the incremental ``PacketParser`` (garbage and broken
  packets are skipped, never raised);
- ``ServoBusEmulator``: pure protocol + control-table logic, ``receive(bytes,
  now_s) -> bytes`` (ping, read, write, sync read, sync write, reboot, status
  return level, access rules, hardware-error alert, the bus watchdog; each
  servo hears only packets sent at its own baud rate, ID and baud changes
  persist in EEPROM, two servos with one ID collide). The servo *physics* sits
  behind a small ``ServoBackend`` (the simulator's Rig via an adapter, or
  ``IdealServos`` for tests and benchmarks);
- ``PtyLink``: a raw-mode pseudo-terminal, an optional symlink to it (as
  socat's ``link=``), and a thread that feeds the emulator.
"""

from __future__ import annotations

import errno
import fcntl
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

# --- protocol constants (Protocol 2.0) -------------------------------------------------------------

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
MAX_LENGTH = 1024  # the SDK's RXPACKET_MAX_LEN: anything longer is a corrupt length field

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REBOOT = 0x08
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83

ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERR_ALERT = 0x80

# --- XM430-W350-T control table (the parts the rig uses; ROBOTIS e-Manual) -------------------------

MODEL_NUMBER = 1020
FIRMWARE_VERSION = 48
TABLE_SIZE = 228  # end of the RAM area before the indirect addresses; reads beyond are access errors

ADDR_MODEL_NUMBER = 0  # 2 B
ADDR_FIRMWARE = 6
ADDR_ID = 7
ADDR_BAUD = 8
ADDR_RETURN_DELAY = 9
ADDR_OPERATING_MODE = 11
ADDR_TEMPERATURE_LIMIT = 31
ADDR_MAX_VOLTAGE = 32  # 2 B
ADDR_MIN_VOLTAGE = 34  # 2 B
ADDR_CURRENT_LIMIT = 38  # 2 B
ADDR_VELOCITY_LIMIT = 44  # 4 B
ADDR_MAX_POSITION = 48  # 4 B
ADDR_MIN_POSITION = 52  # 4 B
ADDR_SHUTDOWN = 63
EEPROM_END = 64  # addresses below are writable only with torque off
ADDR_TORQUE_ENABLE = 64
ADDR_LED = 65
ADDR_STATUS_RETURN_LEVEL = 68
ADDR_HW_ERROR = 70
ADDR_POSITION_P_GAIN = 84  # 2 B
ADDR_BUS_WATCHDOG = 98  # 1 B: 1..127 × 20 ms, 0 off; -1 (0xFF) once it fired (see BusWatchdogs)
ADDR_GOAL_PWM = 100  # 2 B
# the "goal values" a fired bus watchdog makes read-only: goal PWM, current, velocity (100..107) and
# position (116..119); the profile (108..115) between them stays writable
GOAL_VALUES = ((100, 108), (116, 120))
ADDR_PROFILE_ACCELERATION = 108  # 4 B
ADDR_PROFILE_VELOCITY = 112  # 4 B
ADDR_GOAL_POSITION = 116  # 4 B
ADDR_REALTIME_TICK = 120  # 2 B; from here to 147 everything is read-only
ADDR_MOVING = 122
ADDR_PRESENT_CURRENT = 126  # 2 B, signed, 2.69 mA/unit
ADDR_PRESENT_VELOCITY = 128  # 4 B, signed, 0.229 rpm/unit
ADDR_PRESENT_POSITION = 132  # 4 B, signed ticks
ADDR_PRESENT_VOLTAGE = 144  # 2 B, 0.1 V/unit
ADDR_PRESENT_TEMPERATURE = 146  # 1 B, °C
READ_ONLY = set(range(0, 7)) | {ADDR_HW_ERROR} | set(range(ADDR_REALTIME_TICK, 148))

# Baud Rate register (address 8) → bits per second; new servos ship as ID 1 at 57,600 baud (value 1)
BAUD_RATES_BPS = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000, 7: 4_500_000}
FACTORY_ID = 1
FACTORY_BAUD = 1

MODE_POSITION = 3
MODE_EXTENDED_POSITION = 4
VALID_MODES = {0, 1, 3, 4, 5, 16}
EXTENDED_LIMIT_TICKS = 1_048_575
CURRENT_MA_PER_UNIT = 2.69
VELOCITY_RPM_PER_UNIT = 0.229

# hardware error status bits
HW_VOLTAGE = 1 << 0
HW_OVERHEATING = 1 << 2
HW_ENCODER = 1 << 3
HW_SHOCK = 1 << 4
HW_OVERLOAD = 1 << 5
HW_ERROR_MASK = HW_VOLTAGE | HW_OVERHEATING | HW_ENCODER | HW_SHOCK | HW_OVERLOAD


# --- wire format -----------------------------------------------------------------------------------


def _crc_table() -> list[int]:
    # MSB-first CRC-16 with polynomial 0x8005 (Dynamixel's "CRC-16/BUYPASS"), no reflection, init 0
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing of instruction + parameters: every FF FF FD becomes FF FF FD FD.

    The header's FF FF FD precedes ``body`` (with reserved, ID and length in
    between), so only patterns inside the body itself can form a false header.
    """
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        b = body[i]
        out.append(b)
        if (
            b == 0xFD
            and len(out) >= 3
            and out[-3] == 0xFF
            and out[-2] == 0xFF
            and i + 1 < n
            and body[i + 1] == 0xFD
        ):
            i += 1  # drop the stuffing byte
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, inst: int, params: bytes = b"") -> bytes:
    """A complete Protocol 2.0 packet (instruction or, with ``INST_STATUS``, status)."""
    body = stuff(bytes([inst]) + bytes(params))
    length = len(body) + 2
    head = HEADER + bytes([dxl_id & 0xFF, length & 0xFF, (length >> 8) & 0xFF])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def status_packet(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    return build_packet(dxl_id, INST_STATUS, bytes([error & 0xFF]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    dxl_id: int
    inst: int
    params: bytes
    crc_ok: bool = True


@dataclass
class PacketParser:
    """Incremental parser: ``feed(data, now_s)`` returns the complete packets found.

    Bytes before a header are garbage and skipped. A packet with a bad CRC is
    returned with ``crc_ok=False`` (a servo answers it with a CRC error) and
    only its header is consumed, so a valid packet hidden behind a corrupt
    length field is still found. A partial packet that does not complete within
    ``stall_s`` is dropped the same way.
    """

    stall_s: float = 0.05
    buf: bytearray = field(default_factory=bytearray)
    garbage_bytes: int = 0
    bad_crc: int = 0
    stalled: int = 0
    _partial_since: float | None = None

    def feed(self, data: bytes, now_s: float) -> list[Packet]:
        self.buf += data
        out: list[Packet] = []
        while True:
            i = self.buf.find(HEADER)
            if i < 0:
                keep = 3 if len(self.buf) >= 3 else len(self.buf)
                # a header may straddle two reads: keep a possible prefix of it
                while keep and not HEADER.startswith(bytes(self.buf[len(self.buf) - keep :])):
                    keep -= 1
                self.garbage_bytes += len(self.buf) - keep
                del self.buf[: len(self.buf) - keep]
                self._partial_since = None
                return out
            if i:
                self.garbage_bytes += i
                del self.buf[:i]
            if len(self.buf) < 7:
                return self._wait(out, now_s)
            length = self.buf[5] | (self.buf[6] << 8)
            if length < 3 or length > MAX_LENGTH:
                self.garbage_bytes += len(HEADER)
                del self.buf[: len(HEADER)]
                continue
            total = 7 + length
            if len(self.buf) < total:
                return self._wait(out, now_s)
            raw = bytes(self.buf[:total])
            self._partial_since = None
            got = raw[-2] | (raw[-1] << 8)
            body = unstuff(raw[7:-2])
            if crc16(raw[:-2]) != got:
                self.bad_crc += 1
                del self.buf[: len(HEADER)]
                out.append(Packet(raw[4], raw[7], body[1:], crc_ok=False))
                continue
            del self.buf[:total]
            out.append(Packet(raw[4], body[0], body[1:]))

    def _wait(self, out: list[Packet], now_s: float) -> list[Packet]:
        if self._partial_since is None:
            self._partial_since = now_s
        elif now_s - self._partial_since > self.stall_s:
            self.stalled += 1
            self.garbage_bytes += len(HEADER)
            del self.buf[: len(HEADER)]
            self._partial_since = None
            return out + self.feed(b"", now_s)
        return out


# --- servo physics behind the emulator -------------------------------------------------------------


@dataclass
class ServoReading:
    position_ticks: int
    velocity_rpm: float = 0.0
    current_ma: float = 0.0
    temperature_c: int = 30
    voltage_v: float = 12.0
    hw_error: int = 0  # errors the physics itself raises (overload, overheating)


class ServoBackend(Protocol):
    """What the emulator needs from the servo physics; ``i`` is the servo's index (0..5), not its ID."""

    def set_goal_ticks(self, i: int, ticks: int) -> None: ...

    def set_torque(self, i: int, on: bool) -> None: ...

    def read(self, i: int) -> ServoReading: ...

    def reboot(self, i: int) -> None: ...


class IdealServos:
    """A stand-in servo model: each servo slews to its goal at a fixed rate while torque is on.

    Time is the wall clock (``clock``), integrated lazily on each call, so the
    model needs no thread. Good enough for protocol tests and benchmarks; the
    simulator's Rig replaces it in ``sim serve``.
    """

    def __init__(
        self, n: int = 6, start_ticks: int = 2048, rate_ticks_per_s: float = 3300.0, clock=time.monotonic
    ):
        self.goal = [start_ticks] * n
        self.pos = [float(start_ticks)] * n
        self.torque = [False] * n
        self.hw_error = [0] * n
        self.rate = rate_ticks_per_s
        self.clock = clock
        self._t = clock()
        self._lock = threading.Lock()

    def _advance(self) -> None:
        now = self.clock()
        dt = max(0.0, now - self._t)
        self._t = now
        step = self.rate * dt
        for i, g in enumerate(self.goal):
            if self.torque[i]:
                d = g - self.pos[i]
                self.pos[i] += max(-step, min(step, d))

    def set_goal_ticks(self, i: int, ticks: int) -> None:
        with self._lock:
            self._advance()
            self.goal[i] = int(ticks)

    def set_torque(self, i: int, on: bool) -> None:
        with self._lock:
            self._advance()
            self.torque[i] = bool(on)

    def read(self, i: int) -> ServoReading:
        with self._lock:
            self._advance()
            err = self.goal[i] - self.pos[i] if self.torque[i] else 0.0
            return ServoReading(
                position_ticks=int(round(self.pos[i])),
                current_ma=max(-1193 * CURRENT_MA_PER_UNIT, min(1193 * CURRENT_MA_PER_UNIT, 2.0 * err)),
                hw_error=self.hw_error[i],
            )

    def reboot(self, i: int) -> None:
        with self._lock:
            self.hw_error[i] = 0


# --- the bus emulator ------------------------------------------------------------------------------


def _u(value: int, nbytes: int) -> bytes:
    """Signed or unsigned int → little-endian two's complement (values read back unsigned)."""
    return (int(value) & ((1 << (8 * nbytes)) - 1)).to_bytes(nbytes, "little")


def _s(data: bytes) -> int:
    return int.from_bytes(data, "little", signed=True)


class _Servo:
    def __init__(self, dxl_id: int, index: int):
        self.index = index
        self.table = bytearray(TABLE_SIZE)
        self.injected_error = 0  # from the fault topic; cleared only by a reboot
        self.factory(dxl_id)

    def factory(self, dxl_id: int) -> None:
        t = self.table
        t[:] = bytes(TABLE_SIZE)
        t[ADDR_MODEL_NUMBER : ADDR_MODEL_NUMBER + 2] = _u(MODEL_NUMBER, 2)
        t[ADDR_FIRMWARE] = FIRMWARE_VERSION
        t[ADDR_ID] = dxl_id
        t[ADDR_BAUD] = 3  # 1 Mbps
        t[ADDR_RETURN_DELAY] = 250
        t[ADDR_OPERATING_MODE] = MODE_POSITION
        t[ADDR_TEMPERATURE_LIMIT] = 80
        t[ADDR_MAX_VOLTAGE : ADDR_MAX_VOLTAGE + 2] = _u(160, 2)
        t[ADDR_MIN_VOLTAGE : ADDR_MIN_VOLTAGE + 2] = _u(95, 2)
        t[ADDR_CURRENT_LIMIT : ADDR_CURRENT_LIMIT + 2] = _u(1193, 2)
        t[ADDR_VELOCITY_LIMIT : ADDR_VELOCITY_LIMIT + 4] = _u(200, 4)
        t[ADDR_MAX_POSITION : ADDR_MAX_POSITION + 4] = _u(4095, 4)
        t[ADDR_MIN_POSITION : ADDR_MIN_POSITION + 4] = _u(0, 4)
        t[ADDR_SHUTDOWN] = HW_OVERHEATING | HW_SHOCK | HW_OVERLOAD | HW_ENCODER
        self.reset_ram()

    def reset_ram(self) -> None:
        """RAM defaults, as after power-on or a reboot: torque off, errors cleared."""
        t = self.table
        t[EEPROM_END:] = bytes(TABLE_SIZE - EEPROM_END)
        t[ADDR_STATUS_RETURN_LEVEL] = 2
        t[ADDR_POSITION_P_GAIN : ADDR_POSITION_P_GAIN + 2] = _u(800, 2)
        t[ADDR_PRESENT_VOLTAGE : ADDR_PRESENT_VOLTAGE + 2] = _u(120, 2)
        t[ADDR_PRESENT_TEMPERATURE] = 30

    @property
    def dxl_id(self) -> int:
        return self.table[ADDR_ID]

    @property
    def torque_on(self) -> bool:
        return bool(self.table[ADDR_TORQUE_ENABLE])

    @property
    def hw_error(self) -> int:
        return self.table[ADDR_HW_ERROR]

    def u32(self, addr: int) -> int:
        return int.from_bytes(self.table[addr : addr + 4], "little")

    def s32(self, addr: int) -> int:
        return _s(self.table[addr : addr + 4])


class ServoBusEmulator:
    """Protocol 2.0 device logic for several servos sharing one bus.

    ``receive(data, now_s)`` consumes bytes from the host and returns the
    bytes the servos answer. Counters (``packets``, ``errors_sent``, and the
    parser's ``garbage_bytes``/``bad_crc``) let tests see what happened;
    ``on_write`` (optional) is called with ``(id, address, data)`` after every
    applied write, e.g. to time goal writes.
    """

    def __init__(
        self,
        backend: ServoBackend,
        ids: Iterable[int] = (1, 2, 3, 4, 5, 6),
        on_write: Callable[[int, int, bytes], None] | None = None,
        bauds: Iterable[int] | None = None,
    ):
        self.backend = backend
        self.servos = [_Servo(dxl_id, i) for i, dxl_id in enumerate(ids)]
        self.line_bps: int | None = None  # the host's line speed, when the link knows it
        self.parser = PacketParser()
        self.on_write = on_write
        self.packets = 0
        self.errors_sent = 0
        self.goal_writes = 0
        self._lock = threading.RLock()
        self._t0 = time.monotonic()
        self.watchdogs = BusWatchdogs(len(self.servos))
        if bauds is not None:
            self.set_baud_registers(bauds)

    # -- state a simulator or test may look at or change

    def servo(self, dxl_id: int) -> _Servo:
        for s in self.servos:
            if s.dxl_id == dxl_id:
                return s
        raise KeyError(f"no servo with id {dxl_id}")

    def torque_on(self) -> tuple[bool, ...]:
        with self._lock:
            return tuple(s.torque_on for s in self.servos)

    def goal_ticks(self) -> tuple[int, ...]:
        with self._lock:
            return tuple(s.s32(ADDR_GOAL_POSITION) for s in self.servos)

    def inject_hw_error(self, dxl_id: int, bits: int) -> None:
        """A hardware error as a real servo raises it: latched, torque off, alert bit in every status."""
        with self._lock:
            s = self.servo(dxl_id)
            s.injected_error |= bits & 0xFF
            self._refresh(s)

    # -- host side

    def receive(self, data: bytes, now_s: float | None = None) -> bytes:
        now = time.monotonic() if now_s is None else now_s
        with self._lock:
            out = bytearray()
            # before this data: a packet arriving late does not save it
            self.watchdogs.check(self, now, line_idle=not data)
            for pkt in self.parser.feed(data, now):
                self.packets += 1
                if pkt.crc_ok:
                    self.watchdogs.feed(self, pkt, now)
                out += self._handle(pkt)
            return bytes(out)

    def poll(self, now_s: float | None = None) -> bytes:
        """Let a stalled partial packet expire (call when the line has been idle)."""
        return self.receive(b"", now_s)

    # -- internals

    def _addressed(self, dxl_id: int) -> list[_Servo]:
        if dxl_id == BROADCAST_ID:
            return [s for s in self.servos if self._hears(s)]
        return [s for s in self.servos if s.dxl_id == dxl_id and self._hears(s)]

    # -- line speed and servos sharing an ID (the bring-up commands' side of the bus)

    def set_baud_registers(self, bauds: Iterable[int]) -> None:
        """Baud Rate register values (0-7) per servo, in bus order, as stored in their EEPROM."""
        with self._lock:
            for s, b in zip(self.servos, bauds, strict=True):
                if b not in BAUD_RATES_BPS:
                    raise ValueError(f"baud rate register must be one of {sorted(BAUD_RATES_BPS)}, got {b}")
                s.table[ADDR_BAUD] = b

    def set_line_speed(self, bps: int | None) -> None:
        """The speed the host set on its end of the line (the pty reports it; None: unknown)."""
        self.line_bps = bps

    def _hears(self, s: _Servo) -> bool:
        """A servo decodes only what arrives at its own baud rate; to it anything else is noise.

        A line speed no XM430 supports (the pty's 38400 default, left by raw-fd tools that
        never set one) is not filtered, so such tools keep working as before.
        """
        bps = self.line_bps
        if bps is None or bps not in BAUD_RATES_BPS.values():
            return True
        return BAUD_RATES_BPS.get(s.table[ADDR_BAUD]) == bps

    @staticmethod
    def _one_voice(replies: list[bytes]) -> bytes:
        """Two servos with one ID answer at once: the host sees their packets collide, not either one.

        Their clocks never line up to the bit, so even identical replies arrive as garbage.
        """
        replies = [r for r in replies if r]
        if len(replies) <= 1:
            return b"".join(replies)
        n = max(len(r) for r in replies)
        out = bytearray(n)
        for r in replies:
            for k, b in enumerate(r):
                out[k] |= b  # overlapping bits on the shared line
        out[-1] ^= 0xFF  # ... and a CRC that fails
        return bytes(out)

    def _status(self, s: _Servo, error: int, params: bytes = b"", inst: int = 0) -> bytes:
        level = s.table[ADDR_STATUS_RETURN_LEVEL]
        if inst != INST_PING and (level == 0 or (level == 1 and inst != INST_READ)):
            return b""
        if s.hw_error:
            error |= ERR_ALERT
        if error & 0x7F:
            self.errors_sent += 1
        return status_packet(s.dxl_id, error, params)

    def _refresh(self, s: _Servo) -> None:
        """Present values from the physics; a new hardware error switches torque off."""
        r = self.backend.read(s.index)
        t = s.table
        t[ADDR_PRESENT_POSITION : ADDR_PRESENT_POSITION + 4] = _u(r.position_ticks, 4)
        t[ADDR_PRESENT_VELOCITY : ADDR_PRESENT_VELOCITY + 4] = _u(
            round(r.velocity_rpm / VELOCITY_RPM_PER_UNIT), 4
        )
        raw_current = max(-32768, min(32767, round(r.current_ma / CURRENT_MA_PER_UNIT)))
        t[ADDR_PRESENT_CURRENT : ADDR_PRESENT_CURRENT + 2] = _u(raw_current, 2)
        t[ADDR_PRESENT_VOLTAGE : ADDR_PRESENT_VOLTAGE + 2] = _u(round(r.voltage_v * 10), 2)
        t[ADDR_PRESENT_TEMPERATURE] = max(0, min(255, int(r.temperature_c)))
        ms = int((time.monotonic() - self._t0) * 1000) % 32768
        t[ADDR_REALTIME_TICK : ADDR_REALTIME_TICK + 2] = _u(ms, 2)
        t[ADDR_MOVING] = int(abs(s.s32(ADDR_GOAL_POSITION) - r.position_ticks) > 10 and s.torque_on)
        err = (s.injected_error | r.hw_error) & 0xFF
        if err & ~t[ADDR_HW_ERROR]:
            t[ADDR_HW_ERROR] |= err
            if t[ADDR_HW_ERROR] & t[ADDR_SHUTDOWN] and s.torque_on:
                t[ADDR_TORQUE_ENABLE] = 0
                self.backend.set_torque(s.index, False)

    def _handle(self, pkt: Packet) -> bytes:
        targets = self._addressed(pkt.dxl_id)
        if not pkt.crc_ok:
            # a servo answers a corrupt packet addressed to it; the broadcast gets silence
            if pkt.dxl_id == BROADCAST_ID or not targets:
                return b""
            return self._status(targets[0], ERR_CRC)
        if pkt.inst == INST_SYNC_READ:
            return self._sync_read(pkt.params)
        if pkt.inst == INST_SYNC_WRITE:
            self._sync_write(pkt.params)
            return b""
        if pkt.inst == INST_PING:
            # broadcast ping: every servo answers, in ID order (two with one ID collide)
            by_id: dict[int, list[bytes]] = {}
            for s in sorted(targets, key=lambda s: s.dxl_id):
                by_id.setdefault(s.dxl_id, []).append(self._ping(s))
            return b"".join(self._one_voice(r) for r in by_id.values())
        if pkt.dxl_id == BROADCAST_ID:
            for s in targets:  # broadcast write/reboot act silently
                self._single(s, pkt)
            return b""
        return self._one_voice([self._single(s, pkt) for s in targets])

    def _ping(self, s: _Servo) -> bytes:
        self._refresh(s)
        return self._status(s, 0, _u(MODEL_NUMBER, 2) + bytes([FIRMWARE_VERSION]), INST_PING)

    def _single(self, s: _Servo, pkt: Packet) -> bytes:
        p = pkt.params
        if pkt.inst == INST_READ:
            if len(p) != 4:
                return self._status(s, ERR_DATA_LENGTH, inst=INST_READ)
            addr, n = p[0] | p[1] << 8, p[2] | p[3] << 8
            err, data = self._read(s, addr, n)
            return self._status(s, err, data, INST_READ)
        if pkt.inst == INST_WRITE:
            if len(p) < 3:
                return self._status(s, ERR_DATA_LENGTH, inst=INST_WRITE)
            err = self._write(s, p[0] | p[1] << 8, bytes(p[2:]))
            return self._status(s, err, inst=INST_WRITE)
        if pkt.inst == INST_REBOOT:
            reply = self._status(s, 0, inst=INST_REBOOT)
            self._reboot(s)
            return reply
        return self._status(s, ERR_INSTRUCTION, inst=pkt.inst)

    def _read(self, s: _Servo, addr: int, n: int) -> tuple[int, bytes]:
        if n == 0 or addr + n > TABLE_SIZE:
            return ERR_ACCESS, b""
        self._refresh(s)
        return 0, bytes(s.table[addr : addr + n])

    def _write(self, s: _Servo, addr: int, data: bytes) -> int:
        """Apply a write if every byte of it is allowed; returns the status error (0: applied)."""
        end = addr + len(data)
        if not data or end > TABLE_SIZE or any(a in READ_ONLY for a in range(addr, end)):
            return ERR_ACCESS
        err = self.watchdogs.refuse_write(s, addr, data)
        if err:
            return err
        if addr < EEPROM_END and s.torque_on:
            return ERR_ACCESS
        self._refresh(s)
        new = bytearray(s.table)
        new[addr:end] = data

        def spans(a: int, size: int = 1) -> bool:
            return addr < a + size and end > a

        if spans(ADDR_OPERATING_MODE) and new[ADDR_OPERATING_MODE] not in VALID_MODES:
            return ERR_DATA_RANGE
        if spans(ADDR_ID) and not 0 <= new[ADDR_ID] <= MAX_ID:
            return ERR_DATA_RANGE
        if spans(ADDR_BAUD) and new[ADDR_BAUD] not in BAUD_RATES_BPS:
            return ERR_DATA_RANGE
        if spans(ADDR_TORQUE_ENABLE):
            if new[ADDR_TORQUE_ENABLE] > 1:
                return ERR_DATA_RANGE
            if new[ADDR_TORQUE_ENABLE] and s.hw_error:
                return ERR_RESULT_FAIL  # a servo in error must be rebooted first
        if spans(ADDR_GOAL_POSITION, 4):
            goal = _s(new[ADDR_GOAL_POSITION : ADDR_GOAL_POSITION + 4])
            if new[ADDR_OPERATING_MODE] == MODE_EXTENDED_POSITION:
                lo, hi = -EXTENDED_LIMIT_TICKS, EXTENDED_LIMIT_TICKS
            else:
                lo = _s(new[ADDR_MIN_POSITION : ADDR_MIN_POSITION + 4])
                hi = _s(new[ADDR_MAX_POSITION : ADDR_MAX_POSITION + 4])
            if not lo <= goal <= hi:
                return ERR_DATA_LIMIT
        was_on = s.torque_on
        s.table[addr:end] = new[addr:end]
        if spans(ADDR_TORQUE_ENABLE) and s.torque_on != was_on:
            self.backend.set_torque(s.index, s.torque_on)
        if spans(ADDR_GOAL_POSITION, 4):
            self.goal_writes += 1
            self.backend.set_goal_ticks(s.index, s.s32(ADDR_GOAL_POSITION))
        if self.on_write is not None:
            self.on_write(s.dxl_id, addr, data)
        return 0

    def _reboot(self, s: _Servo) -> None:
        if s.torque_on:
            self.backend.set_torque(s.index, False)
        s.injected_error = 0
        self.backend.reboot(s.index)
        s.reset_ram()
        self._refresh(s)
        # after a reboot the goal equals the present position, so enabling torque does not jump
        s.table[ADDR_GOAL_POSITION : ADDR_GOAL_POSITION + 4] = s.table[
            ADDR_PRESENT_POSITION : ADDR_PRESENT_POSITION + 4
        ]
        self.backend.set_goal_ticks(s.index, s.s32(ADDR_GOAL_POSITION))

    def _sync_read(self, p: bytes) -> bytes:
        if len(p) < 5:
            return b""  # broadcast: nobody answers a malformed sync read
        addr, n = p[0] | p[1] << 8, p[2] | p[3] << 8
        out = bytearray()
        for dxl_id in p[4:]:
            for s in self._addressed(dxl_id) if dxl_id != BROADCAST_ID else []:
                err, data = self._read(s, addr, n)
                if err:
                    data = b""
                out += self._status(s, err, data, INST_READ)
        return bytes(out)

    def _sync_write(self, p: bytes) -> None:
        if len(p) < 4:
            return
        addr, n = p[0] | p[1] << 8, p[2] | p[3] << 8
        block = 1 + n
        if n == 0 or (len(p) - 4) % block:
            return  # a malformed sync write is dropped whole, as its length cannot be trusted
        for k in range(4, len(p), block):
            for s in self._addressed(p[k]) if p[k] != BROADCAST_ID else []:
                self._write(s, addr, bytes(p[k + 1 : k + 1 + n]))


# --- the bus watchdog ------------------------------------------------------------------------------


class BusWatchdogs:
    """The XM430's Bus Watchdog (address 98), per servo, as the e-Manual describes it.

    Armed with 1..127 (× 20 ms), a servo that receives no instruction packet
    for that long stops where it is (the emulator sets the physics' goal to the
    present position), its register reads -1, and its goal values (PWM,
    current, velocity, position) refuse writes with a data-range error until
    the register is written 0. Writing 0 also disarms it; a reboot clears it.
    """

    UNIT_S = 0.020
    TRIPPED = 0xFF

    STARVED_S = 0.05  # the emulator itself was not run for this long (a loaded host): no verdict now

    def __init__(self, n: int):
        self.last_packet_s: list[float | None] = [None] * n
        self.trips = 0
        self._last_check_s: float | None = None

    def feed(self, emu: ServoBusEmulator, pkt: Packet, now_s: float) -> None:
        """Every servo the packet addresses (directly, by broadcast, or in a sync list) saw traffic."""
        ids: set[int] = set()
        if pkt.inst in (INST_SYNC_READ, INST_SYNC_WRITE) and len(pkt.params) >= 4:
            if pkt.inst == INST_SYNC_READ:
                ids = set(pkt.params[4:])
            else:
                n = pkt.params[2] | pkt.params[3] << 8
                ids = set(pkt.params[4 :: n + 1]) if n else set()
        elif pkt.dxl_id == BROADCAST_ID:
            ids = {s.dxl_id for s in emu.servos}
        else:
            ids = {pkt.dxl_id}
        for s in emu.servos:
            if s.dxl_id in ids:
                self.last_packet_s[s.index] = now_s

    def check(self, emu: ServoBusEmulator, now_s: float, line_idle: bool = False) -> None:
        """Fire the watchdogs that saw no packet in time, unless this emulator was itself starved.

        Bytes that waited in the pty while the emulator's thread could not run were sent in time:
        when data arrives, the silence is only judged between two checks close enough together (the
        real servo's firmware never stalls). ``line_idle``: the line had nothing waiting (an idle
        poll), so the silence since the last packet was real however late this check runs.
        """
        last_check, self._last_check_s = self._last_check_s, now_s
        if not line_idle and (last_check is None or now_s - last_check > self.STARVED_S):
            for i, t in enumerate(self.last_packet_s):
                if t is not None and last_check is not None:
                    self.last_packet_s[i] = max(t, last_check)  # the stall does not count as silence
            return
        for s in emu.servos:
            units = s.table[ADDR_BUS_WATCHDOG]
            last = self.last_packet_s[s.index]
            if not 1 <= units <= 127 or last is None or now_s - last <= units * self.UNIT_S:
                continue
            s.table[ADDR_BUS_WATCHDOG] = self.TRIPPED
            self.trips += 1
            emu._refresh(s)
            emu.backend.set_goal_ticks(s.index, s.s32(ADDR_PRESENT_POSITION))  # it stops where it is

    def refuse_write(self, s: _Servo, addr: int, data: bytes) -> int:
        """The status error for a write the watchdog refuses (0: allowed); validates writes to 98."""
        end = addr + len(data)
        if addr <= ADDR_BUS_WATCHDOG < end:
            v = data[ADDR_BUS_WATCHDOG - addr]
            if v > 127:
                return ERR_DATA_RANGE
            if v and s.table[ADDR_BUS_WATCHDOG] == self.TRIPPED:
                return ERR_DATA_RANGE  # a fired watchdog is cleared with 0 first
        if s.table[ADDR_BUS_WATCHDOG] == self.TRIPPED and any(addr < a1 and end > a0 for a0, a1 in GOAL_VALUES):
            if not (addr <= ADDR_BUS_WATCHDOG < end and data[ADDR_BUS_WATCHDOG - addr] == 0):
                return ERR_DATA_RANGE
        return 0


# --- the pseudo-terminal ---------------------------------------------------------------------------


_TCGETS2 = 0x802C542A  # Linux: struct termios2, whose c_ospeed holds any speed, BOTHER included


def line_speed_bps(master_fd: int) -> int | None:
    """The speed the client set on the pty's slave end (Linux shares it with the master), or None."""
    try:
        buf = fcntl.ioctl(master_fd, _TCGETS2, bytes(44))
    except OSError:
        return None
    return struct.unpack("4I20B2I", buf)[-1] or None


class PtyLinkError(RuntimeError):
    """The pseudo-terminal or its symlink could not be set up."""


class PtyLink:
    """A raw pseudo-terminal serving a ``ServoBusEmulator`` from a background thread.

    ``path`` is the slave device a client opens (or ``link``, a symlink made to
    it). The slave stays open here too, so a client closing and reopening the
    port does not hang up the line. ``close()`` stops the thread, closes both
    ends and removes the link; use as a context manager.
    """

    def __init__(self, emulator: ServoBusEmulator, link: str | os.PathLike | None = None):
        self.emulator = emulator
        self.master_fd, self.slave_fd = os.openpty()
        # raw on the slave: no echo of our replies back to us, no CR/LF mangling, no signals on 0x03
        tty.setraw(self.slave_fd)
        os.set_blocking(self.master_fd, False)
        self.path = os.ttyname(self.slave_fd)
        self.link: Path | None = None
        self.bytes_in = 0
        self.bytes_out = 0
        self.error = ""
        if link:
            try:
                self._make_link(Path(link))
            except OSError as e:
                self._close_fds()
                raise PtyLinkError(f"cannot create servo link {link}: {e.strerror or e}") from None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dynamixel-emu", daemon=True)
        self._thread.start()

    def _make_link(self, link: Path) -> None:
        if link.is_symlink():
            link.unlink()  # a stale link from a previous run (socat replaces it the same way)
        elif link.exists():
            raise OSError(errno.EEXIST, f"{link} exists and is not a symlink")
        link.symlink_to(self.path)
        self.link = link

    @property
    def port(self) -> str:
        return str(self.link) if self.link else self.path

    def _run(self) -> None:
        fd = self.master_fd
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.02)
                t_select = time.monotonic()  # what select saw holds at this instant, not when we next run
            except (OSError, ValueError):
                return
            try:
                if ready:
                    data = os.read(fd, 4096)
                    self.bytes_in += len(data)
                    self.emulator.set_line_speed(line_speed_bps(fd))
                    reply = self.emulator.receive(data)
                else:
                    reply = self.emulator.poll(t_select)
                if reply:
                    self._write_all(reply)
            except BlockingIOError:
                continue
            except OSError as e:
                if self._stop.is_set():
                    return
                if e.errno == errno.EIO:  # no client has the slave open (cannot happen while we hold it)
                    time.sleep(0.01)
                    continue
                self.error = f"pty: {e}"
                return
            except Exception as e:  # an emulator bug must not silently kill the bus
                self.error = f"emulator: {e!r}"

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + 0.5
        while view and time.monotonic() < deadline:
            try:
                n = os.write(self.master_fd, view)
                self.bytes_out += n
                view = view[n:]
            except BlockingIOError:
                select.select([], [self.master_fd], [], 0.01)

    def _close_fds(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        self._close_fds()
        if self.link is not None:
            try:
                if self.link.is_symlink() and os.readlink(self.link) == self.path:
                    self.link.unlink()
            except OSError:
                pass
            self.link = None

    def __enter__(self) -> PtyLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
