"""Script a live rig (or ``piezo-rig-emu``) over python-can's ``slcan`` interface.

The classic-CAN frames of docs/protocol.md are packed here with ``struct``::

    from piezo_smc.hw import Rig
    with Rig("socket://127.0.0.1:5000") as rig:     # or a pty / serial port path
        rig.hello(rate_hz=200)
        print(rig.command(10.0))                    # one measurement, SI units
        rec = rig.run_trajectory(np.linspace(0, 50, 200), rate_hz=200)

Every wait has a timeout and raises :class:`RigTimeout` (never hangs); a rig
that refuses the session raises :class:`RigError`.
"""

from __future__ import annotations

import struct
import time

import numpy as np

PROTOCOL_MAJOR, PROTOCOL_MINOR = 1, 0
VOLTAGE_LSB_V = 0.005
# CAN id bases (id = base + node).
COMMAND, MEASUREMENT, SENSOR_INFO, HELLO_ACK, HELLO, HB_TARGET, HB_RIG = (
    0x100,
    0x180,
    0x500,
    0x580,
    0x600,
    0x680,
    0x700,
)
CAP_VOLTAGE_SETPOINT, CAP_FORCE, CAP_VMON, CAP_WATCHDOG = 1 << 1, 1 << 2, 1 << 3, 1 << 5
FLAG_ENABLE, FLAG_SAFE, FLAG_VOLTAGE = 1, 2, 4
STATUS_BITS = ["enabled", "safe_state", "sensor_fault", "amp_fault", "overrun", "watchdog", "clipped", "stale_command"]
STATES = ["init", "idle", "running", "safe_state", "fault"]
FAULTS = ["none", "sensor", "amplifier", "overrun", "watchdog", "over_voltage", "version", "link_lost", "internal"]
RANGE_UNIT = (1e-9, 1e-2, 1e-3)  # SensorInfo units: position nm, force 10 mN, voltage mV


class RigError(RuntimeError):
    """The rig refused or answered something unusable."""


class RigTimeout(RigError, TimeoutError):
    """No answer in time."""


def _i24(b: bytes) -> int:
    v = b[0] | b[1] << 8 | b[2] << 16
    return v - (1 << 24) if v & 0x800000 else v


class Rig:
    """A rig on a python-can ``slcan`` channel (``socket://HOST:PORT``, a pty or a tty)."""

    def __init__(self, channel: str, node: int = 1, bitrate: int = 1_000_000, timeout_s: float = 1.0, bus=None):
        import can

        self.node = node
        self.timeout_s = timeout_s
        self.bus = bus or can.Bus(interface="slcan", channel=channel, bitrate=bitrate, sleep_after_open=0)
        self.seq = 0
        self.sensors: dict[int, tuple[int, float, float]] = {}
        self.rate_hz = 0
        self.last_heartbeat: dict | None = None

    def close(self) -> None:
        self.bus.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- frames --------------------------------------------------------------
    def _send(self, base: int, data: bytes) -> None:
        import can

        self.bus.send(can.Message(arbitration_id=base + self.node, is_extended_id=False, data=data))

    def _recv(self, bases: set[int], timeout_s: float):
        """Next frame of ours with an id base in ``bases``; heartbeats are kept."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RigTimeout(f"no answer from the rig within {timeout_s:.3f} s")
            msg = self.bus.recv(timeout=left)
            if msg is None or msg.is_extended_id or msg.is_remote_frame:
                continue
            base, node = msg.arbitration_id & ~0x7F, msg.arbitration_id & 0x7F
            if node != self.node:
                continue
            data = bytes(msg.data)
            if base == HB_RIG and len(data) >= 8:
                self.last_heartbeat = self._heartbeat(data)
            if base in bases:
                return base, data

    @staticmethod
    def _heartbeat(d: bytes) -> dict:
        state, fault, reason, dropped, crc = struct.unpack("<BBHHH", d[:8])
        return {
            "state": STATES[state] if state < len(STATES) else state,
            "fault": FAULTS[fault] if fault < len(FAULTS) else fault,
            "fault_code": fault,
            "fault_reason": reason,
            "frames_dropped": dropped,
            "crc_errors": crc,
        }

    # -- session -------------------------------------------------------------
    def hello(self, rate_hz: int = 200) -> dict:
        """Open a session at ``rate_hz``; returns the granted version, capabilities, rate."""
        caps = CAP_VOLTAGE_SETPOINT | CAP_FORCE | CAP_VMON | CAP_WATCHDOG
        self._send(HELLO, struct.pack("<BBHI", PROTOCOL_MAJOR, PROTOCOL_MINOR, caps, rate_hz))
        _, d = self._recv({HELLO_ACK}, self.timeout_s)
        major, minor, caps, rate = struct.unpack("<BBHI", d[:8])
        if major != PROTOCOL_MAJOR:
            raise RigError(f"rig speaks protocol {major}.{minor}, we speak {PROTOCOL_MAJOR}.x")
        if rate == 0:
            raise RigError(f"rig refused the sample rate {rate_hz} Hz")
        while len(self.sensors) < 3:
            _, d = self._recv({SENSOR_INFO}, self.timeout_s)
            ch, bits = d[0], d[1]
            unit = RANGE_UNIT[ch]
            self.sensors[ch] = (bits, _i24(d[2:5]) * unit, _i24(d[5:8]) * unit)
        self.rate_hz = rate
        return {"major": major, "minor": minor, "capabilities": caps, "rate_hz": rate}

    def status(self, timeout_s: float = 0.5) -> dict:
        """The rig's next heartbeat (state, fault, counters); sent every 100 ms."""
        self._recv({HB_RIG}, timeout_s)
        return dict(self.last_heartbeat or {})

    def _to_si(self, ch: int, counts: int) -> float:
        bits, lo, hi = self.sensors[ch]
        return lo + (hi - lo) * counts / ((1 << bits) - 1)

    def command(self, voltage_v: float, enable: bool = True, safe: bool = False) -> dict:
        """Send one voltage command; returns the measurement that answers it (SI units)."""
        if not self.sensors:
            raise RigError("call hello() first")
        if not np.isfinite(voltage_v) or not -163.84 <= voltage_v <= 163.835:
            raise ValueError(f"voltage {voltage_v} outside -163.84..163.835 V")
        self.seq = (self.seq + 1) & 0xFF
        flags = FLAG_VOLTAGE | (FLAG_ENABLE if enable and not safe else 0) | (FLAG_SAFE if safe else 0)
        ts = int(time.monotonic() * 1e6) & 0xFFFFFFFF
        self._send(COMMAND, struct.pack("<BBhI", self.seq, flags, round(voltage_v / VOLTAGE_LSB_V), ts))
        deadline = time.monotonic() + self.timeout_s
        while True:
            _, d = self._recv({MEASUREMENT}, max(deadline - time.monotonic(), 1e-3))
            pos, force, volt, cmd_seq, status = struct.unpack("<HHHBB", d[:8])
            if cmd_seq == self.seq:
                break  # older answers (late) are skipped
        return {
            "seq": cmd_seq,
            "position_m": self._to_si(0, pos),
            "force_n": self._to_si(1, force),
            "voltage_v": self._to_si(2, volt),
            "status": status,
            "flags": [n for i, n in enumerate(STATUS_BITS) if status >> i & 1],
        }

    def run_trajectory(self, voltages, rate_hz: float = 200.0) -> dict[str, np.ndarray]:
        """Open loop: one command per ``1/rate_hz`` s; returns the measurements as arrays.

        A missing answer is recorded as NaN (``missing`` is True there); the
        call raises :class:`RigTimeout` only if five answers in a row are missing.
        """
        v = np.asarray(voltages, dtype=float)
        n = len(v)
        out = {k: np.full(n, np.nan) for k in ("t_s", "position_m", "force_n", "voltage_v")}
        out["status"] = np.zeros(n, dtype=np.uint8)
        out["missing"] = np.zeros(n, dtype=bool)
        out["command_v"] = v.copy()
        period = 1.0 / rate_hz
        saved, self.timeout_s = self.timeout_s, min(self.timeout_s, 0.8 * period + 0.05)
        t0 = time.monotonic()
        misses = 0
        try:
            for i, vi in enumerate(v):
                wait = t0 + i * period - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                out["t_s"][i] = time.monotonic() - t0
                try:
                    m = self.command(float(vi))
                except RigTimeout:
                    out["missing"][i] = True
                    misses += 1
                    if misses >= 5:
                        raise
                    continue
                misses = 0
                for k in ("position_m", "force_n", "voltage_v"):
                    out[k][i] = m[k]
                out["status"][i] = m["status"]
        finally:
            self.timeout_s = saved
        return out

    def safe(self) -> dict:
        """Command the safe state (output to the safe voltage, disabled)."""
        return self.command(0.0, enable=False, safe=True)
