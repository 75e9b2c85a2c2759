"""A rig written from docs/protocol.md alone, to check `piezo-rt` against the document.

Plain Python (stdlib only). It listens on TCP, lets `piezo-rt --link tcp://...` connect,
and speaks the documented protocol over the serial framing (COBS + CRC-16) or SLCAN
(Lawicel ASCII carrying classic CAN frames): answers `Hello` with `HelloAck` and three
`SensorInfo`s, applies each `Command` when it arrives, samples a quarter period later
and answers with one `Measurement`, sends a heartbeat every 100 ms, and runs the
documented command watchdog. The plant is a first-order amplifier into a static stack,
x = k_x * v (the reference stack's first mode, ~10 kHz, is far above the loop).

Fault injection (from `after_s` seconds into the session): ``stop`` (no more
measurements, heartbeats go on), ``sensor_fault`` (`SENSOR_FAULT` status bit and a
saturated position code), ``full_scale`` (position code 2^bits - 1), ``over_bits`` (a
12-bit position ADC announced, then a count of 2^12), ``corrupt`` (every `every`-th
measurement damaged: a flipped bit under the serial CRC, a non-hex digit in SLCAN),
``garbage`` (a malformed frame or line after every `every`-th measurement),
``heartbeat_fault`` (the rig's heartbeat reports fault 2, amplifier fault),
``safe_heartbeat`` (heartbeat state 3 with fault 0), ``no_heartbeat`` (no more rig
heartbeats, measurements go on); from the start: ``major`` (a `HelloAck` of major 2),
``grant_half`` (half the rate asked for granted).

    python tests/rig_from_protocol.py --protocol serial -- \\
        target/release/piezo-rt --config configs/pst150-1khz.toml \\
        --protocol serial --duration 1 --log run.mcap

(the rig appends `--link tcp://127.0.0.1:PORT`) prints one JSON report and exits with
`piezo-rt`'s exit code.
"""

from __future__ import annotations

import argparse
import json
import math
import selectors
import socket
import struct
import subprocess
import sys
import time

VERSION = (1, 0)
# Capability bits (docs/protocol.md, "Shared 8-byte payloads").
CAP_DAC, CAP_VOLTAGE, CAP_FORCE, CAP_VMON, CAP_TIMESTAMPS, CAP_WATCHDOG, CAP_FD, CAP_PERIOD_SEQ = (
    1 << i for i in range(8)
)
# Command flags and measurement status bits.
F_ENABLE, F_SAFE, F_VOLTAGE = 1, 2, 4
S_ENABLED, S_SAFE, S_SENSOR, S_AMP, S_OVERRUN, S_WATCHDOG, S_CLIPPED, S_STALE = (1 << i for i in range(8))
VOLTAGE_LSB_V = 5e-3
HEARTBEAT_PERIOD_S = 0.1
HEARTBEAT_TIMEOUT_S = 0.35
SAMPLE_PHASE = 0.25
WATCHDOG_PERIODS = 5
# Serial type bytes.
T_HELLO, T_ACK, T_INFO, T_CMD, T_MEAS, T_HB_TARGET, T_HB_RIG = 0x01, 0x02, 0x03, 0x10, 0x11, 0x20, 0x21
# CAN id bases.
B_CMD, B_MEAS, B_INFO, B_ACK, B_HELLO, B_HB_TARGET, B_HB_RIG = 0x100, 0x180, 0x500, 0x580, 0x600, 0x680, 0x700

# Sensor channels: (bits, min, max) in the SensorInfo units (nm, 10 mN, mV).
POSITION = (16, -20_000, 100_000)  # -20 .. 100 um
FORCE = (16, -100_000, 100_000)  # -1000 .. 1000 N
VOLTAGE = (16, -50_000, 200_000)  # -50 .. 200 V
SI_SCALE = (1e-9, 1e-2, 1e-3)


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        if code == 0 or i + code > len(data):
            return None
        out += data[i + 1 : i + code]
        i += code
        if code < 255 and i < len(data):
            out.append(0)
    return bytes(out)


def serial_frame(type_: int, payload: bytes, *, corrupt: bool = False) -> bytes:
    """COBS(type | payload | crc16) 0x00; `corrupt` flips a bit of the payload after the
    CRC was computed (a frame that must fail its CRC check)."""
    body = bytearray([type_]) + payload
    crc = crc16(bytes(body))
    if corrupt:
        body[1] ^= 0x10
    return cobs_encode(bytes(body) + struct.pack(">H", crc)) + b"\x00"


def i24(v: int) -> bytes:
    return (v & 0xFFFFFF).to_bytes(3, "little")


OVER_BITS = 12  # the position ADC the "over_bits" fault announces


def sensor_info(channel: int, bits_override=None) -> bytes:
    bits, lo, hi = (POSITION, FORCE, VOLTAGE)[channel]
    bits = bits_override or bits
    return bytes([channel, bits]) + i24(lo) + i24(hi)


def to_counts(value_si: float, channel: int) -> int:
    bits, lo, hi = (POSITION, FORCE, VOLTAGE)[channel]
    lo_si, hi_si = lo * SI_SCALE[channel], hi * SI_SCALE[channel]
    full = (1 << bits) - 1
    c = round((value_si - lo_si) / (hi_si - lo_si) * full)
    return min(max(c, 0), full)


FAULTS = [
    "stop",
    "sensor_fault",
    "full_scale",
    "corrupt",
    "garbage",
    "heartbeat_fault",
    "safe_heartbeat",
    "no_heartbeat",
    "major",
    "grant_half",
    "over_bits",
]


class Rig:
    def __init__(
        self,
        protocol: str,
        *,
        fault: str | None = None,
        after_s: float = 0.3,
        every: int = 50,
        node=None,
        watchdog_periods: int = WATCHDOG_PERIODS,
    ):
        if protocol not in ("serial", "slcan"):
            raise ValueError(protocol)
        self.protocol = protocol
        self.fault, self.after_s, self.every = fault, after_s, every
        self.watchdog_periods = watchdog_periods
        self.node = node  # learnt from the target's Hello over SLCAN when None
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.conn: socket.socket | None = None
        self.closed = False
        self.rx = bytearray()
        # plant: first-order amplifier into x = k_x v
        self.tau_s, self.k_x = 20e-6, 7.0 / 13.3e6
        self.u = 0.0  # amplifier input (set-point)
        self.v = 0.0  # amplifier output
        self.t_plant = None
        # session state
        self.rate_hz = 0
        self.caps = 0
        self.period = None
        self.enabled = False
        self.safe = False
        self.watchdog = False
        self.fault_code, self.fault_reason = 0, 0
        self.periods = 0  # the rig's period counter
        self.meas_count = 0
        self.free_periods = 0
        self.last_apply = None
        self.next_free = None
        self.pending: list[tuple[float, int]] = []  # (sampling instant, cmd seq)
        self.t_session = None
        self.report: dict = {
            "protocol": protocol,
            "fault": fault,
            "hello": None,
            "slcan_lines": [],
            "commands": 0,
            "cmd_seq_gaps": 0,
            "cmd_intervals_s": [],
            "flags_seen": [],
            "first_enable_s": None,
            "safe_request_s": None,
            "safe_request_voltage_v": None,
            "last_command_v": None,
            "measurements": 0,
            "target_heartbeats": 0,
            "target_heartbeat_states": [],
            "target_decode_errors": 0,
            "target_frames_dropped": 0,
            "target_heartbeat_faults": [],
            "our_decode_errors": 0,
            "injected": 0,
            "watchdog_fired": False,
            "closed_by_peer_s": None,
            "max_heartbeat_gap_s": 0.0,
        }
        self._last_seq = None
        self._last_cmd_t = None
        self._last_hb_rx = None

    # ---- plant -------------------------------------------------------------
    def advance(self, t: float) -> None:
        if self.t_plant is not None and t > self.t_plant:
            self.v += (self.u - self.v) * (1.0 - math.exp(-(t - self.t_plant) / self.tau_s))
        self.t_plant = t

    # ---- sending -----------------------------------------------------------
    def tx(self, data: bytes) -> None:
        if self.closed:
            return
        try:
            self.conn.sendall(data)
        except OSError:  # the target closed the link (EPIPE, ECONNRESET)
            self.closed = True

    def send(self, kind: str, payload_serial: bytes, payload_classic: bytes | None = None) -> None:
        if self.protocol == "serial":
            type_ = {"ack": T_ACK, "info": T_INFO, "meas": T_MEAS, "hb": T_HB_RIG}[kind]
            data = serial_frame(type_, payload_serial)
        else:
            base = {"ack": B_ACK, "info": B_INFO, "meas": B_MEAS, "hb": B_HB_RIG}[kind]
            p = payload_classic if payload_classic is not None else payload_serial
            data = f"t{base + (self.node or 0):03X}{len(p)}{p.hex().upper()}\r".encode()
        self.tx(data)

    def heartbeat(self) -> None:
        if self.fault_code:
            state = 4
        elif self.safe or self.watchdog:
            state = 3
        elif self.enabled:
            state = 2
        else:
            state = 1
        p = struct.pack(
            "<BBHHH", state, self.fault_code, self.fault_reason, 0, min(self.report["our_decode_errors"], 0xFFFF)
        )
        self.send("hb", p)

    def measurement(self, seq_cmd: int, rig_seq: int, now: float) -> None:
        self.advance(now)
        x = self.k_x * self.v
        status = (S_ENABLED if self.enabled else 0) | (S_SAFE if (self.safe or self.watchdog) else 0)
        status |= S_WATCHDOG if self.watchdog else 0
        pos = to_counts(x, 0)
        if self.fault == "over_bits":
            pos >>= 16 - OVER_BITS
        active = self.fault is not None and now - self.t_session >= self.after_s
        if active and self.fault == "sensor_fault":
            status |= S_SENSOR
            pos = (1 << POSITION[0]) - 1
        if active and self.fault == "full_scale":
            pos = (1 << POSITION[0]) - 1
        if active and self.fault == "over_bits":
            pos = 1 << OVER_BITS  # one above the full scale of the OVER_BITS-bit ADC it announced
        force, volt = to_counts(0.0, 1), to_counts(self.v, 2)
        ts = int(now * 1e6) & 0xFFFFFFFF
        self.meas_count += 1
        if self.protocol == "serial":
            p = struct.pack("<HHIHHHH", rig_seq & 0xFFFF, seq_cmd & 0xFFFF, ts, pos, force, volt, status)
            corrupt = active and self.fault == "corrupt" and self.meas_count % self.every == 0
            data = serial_frame(T_MEAS, p, corrupt=corrupt)
            self.report["injected"] += corrupt
            self.tx(data)
        else:
            p = struct.pack("<HHHBB", pos, force, volt, seq_cmd & 0xFF, status & 0xFF)
            line = f"t{B_MEAS + (self.node or 0):03X}8{p.hex().upper()}\r"
            if active and self.fault == "corrupt" and self.meas_count % self.every == 0:
                line = line[:6] + "G" + line[7:]  # a non-hex digit
                self.report["injected"] += 1
            self.tx(line.encode())
        if active and self.fault == "garbage" and self.meas_count % self.every == 0:
            junk = b"\x05\x11\xff\x00" if self.protocol == "serial" else b"t1\r"
            self.tx(junk)
            self.report["injected"] += 1
        self.report["measurements"] += 1

    # ---- receiving ---------------------------------------------------------
    def on_hello(self, p: bytes, now: float) -> None:
        major, minor, caps, rate = struct.unpack_from("<BBHI", p)
        self.report["hello"] = {"major": major, "minor": minor, "caps": caps, "rate_hz": rate}
        supported = CAP_DAC | CAP_VOLTAGE | CAP_FORCE | CAP_VMON | CAP_TIMESTAMPS | CAP_WATCHDOG
        if self.protocol == "serial":
            supported |= CAP_PERIOD_SEQ
        if self.fault == "major":
            ack = struct.pack("<BBHI", VERSION[0] + 1, 0, 0, 0)  # a rig of another major version
        elif major != VERSION[0]:
            ack = struct.pack("<BBHI", VERSION[0], VERSION[1], 0, 0)
        else:
            self.caps = caps & supported
            self.rate_hz = rate // 2 if self.fault == "grant_half" else rate
            self.period = 1.0 / self.rate_hz
            ack = struct.pack("<BBHI", VERSION[0], min(minor, VERSION[1]), self.caps, self.rate_hz)
        self.send("ack", ack)
        for ch in range(3):
            bits = OVER_BITS if ch == 0 and self.fault == "over_bits" else None
            self.send("info", sensor_info(ch, bits))
        self.t_session = now
        self.periods = 0
        self.meas_count = 0

    def on_command(self, seq: int, flags: int, setpoint: int, now: float) -> None:
        r = self.report
        r["commands"] += 1
        if self._last_seq is not None:
            mod = 0xFFFF if self.protocol == "serial" else 0xFF
            if (seq - self._last_seq) & mod != 1:
                r["cmd_seq_gaps"] += 1
        if self._last_cmd_t is not None:
            r["cmd_intervals_s"].append(now - self._last_cmd_t)
        self._last_seq, self._last_cmd_t = seq, now
        if flags not in r["flags_seen"]:
            r["flags_seen"].append(flags)
        volts = (setpoint - (1 << 16 if setpoint & 0x8000 else 0)) * VOLTAGE_LSB_V if flags & F_VOLTAGE else None
        r["last_command_v"] = volts
        self.advance(now)
        if flags & F_SAFE:
            if r["safe_request_s"] is None:
                r["safe_request_s"] = now - self.t_session
                r["safe_request_voltage_v"] = volts
            self.safe = True
            self.enabled = False
            self.u = 0.0
        elif flags & F_ENABLE and not self.watchdog:
            if r["first_enable_s"] is None:
                r["first_enable_s"] = now - self.t_session
            self.enabled = True
            if volts is not None:
                self.u = volts
        self.last_apply = now
        self.next_free = now + 1.5 * self.period
        self.free_periods = 0
        rig_seq = self.periods if self.caps & CAP_PERIOD_SEQ else self.meas_count
        self.periods += 1
        stopped = self.fault == "stop" and now - self.t_session >= self.after_s
        if not stopped:
            self.pending.append((now + SAMPLE_PHASE * self.period, seq, rig_seq))

    def on_target_heartbeat(self, p: bytes, now: float) -> None:
        state, fault, _reason, dropped, decode = struct.unpack_from("<BBHHH", p)
        r = self.report
        r["target_heartbeats"] += 1
        if not r["target_heartbeat_states"] or r["target_heartbeat_states"][-1] != state:
            r["target_heartbeat_states"].append(state)
        if fault and fault not in r["target_heartbeat_faults"]:
            r["target_heartbeat_faults"].append(fault)
        r["target_decode_errors"] = max(r["target_decode_errors"], decode)
        r["target_frames_dropped"] = max(r["target_frames_dropped"], dropped)
        if self._last_hb_rx is not None:
            r["max_heartbeat_gap_s"] = max(r["max_heartbeat_gap_s"], now - self._last_hb_rx)
        self._last_hb_rx = now

    def on_serial_frame(self, raw: bytes, now: float) -> None:
        body = cobs_decode(raw)
        if body is None or len(body) < 3 or crc16(body[:-2]) != struct.unpack(">H", body[-2:])[0]:
            self.report["our_decode_errors"] += 1
            return
        type_, p = body[0], body[1:-2]
        if type_ == T_HELLO and len(p) >= 8:
            self.on_hello(p, now)
        elif type_ == T_CMD and len(p) >= 9:
            seq, flags, sp, _ts = struct.unpack_from("<HBHI", p)
            self.on_command(seq, flags, sp, now)
        elif type_ == T_HB_TARGET and len(p) >= 8:
            self.on_target_heartbeat(p, now)
        else:
            self.report["our_decode_errors"] += 1

    def on_slcan_line(self, line: bytes, now: float) -> None:
        text = line.decode("ascii", "replace")
        if not text:
            self.tx(b"\r")
            return
        if text[0] != "t":
            if len(self.report["slcan_lines"]) < 20:
                self.report["slcan_lines"].append(text)
            self.tx(b"\r")  # adapter OK (C, Sn, O, V, N, F, Zn)
            return
        try:
            ident, dlc = int(text[1:4], 16), int(text[4])
            data = bytes.fromhex(text[5 : 5 + 2 * dlc])
        except ValueError:
            self.report["our_decode_errors"] += 1
            return
        base, node = ident & 0x780, ident & 0x7F
        if base == B_HELLO and dlc >= 8:
            if self.node is None:
                self.node = node
            self.report["node"] = node
            self.on_hello(data, now)
        elif base == B_CMD and dlc >= 8:
            seq, flags, sp, _ts = struct.unpack_from("<BBHI", data)
            self.on_command(seq, flags, sp, now)
        elif base == B_HB_TARGET and dlc >= 8:
            self.on_target_heartbeat(data, now)

    def on_bytes(self, data: bytes, now: float) -> None:
        self.rx += data
        sep = b"\x00" if self.protocol == "serial" else b"\r"
        while True:
            i = self.rx.find(sep)
            if i < 0:
                break
            frame = bytes(self.rx[:i])
            del self.rx[: i + 1]
            if self.protocol == "serial":
                if frame:
                    self.on_serial_frame(frame, now)
            else:
                self.on_slcan_line(frame.replace(b"\n", b""), now)

    # ---- the loop ----------------------------------------------------------
    def serve(self, timeout_s: float = 30.0, alive=lambda: True) -> dict:
        """Accept one connection and serve it until it closes (or `timeout_s`); `alive()`
        false while waiting for the connection gives up (the target exited)."""
        self.server.settimeout(0.1)
        t_start = time.monotonic()
        while self.conn is None:
            try:
                self.conn, _ = self.server.accept()
            except TimeoutError:
                if not alive() or time.monotonic() - t_start > timeout_s:
                    self.server.close()
                    return self.report
        self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sel = selectors.SelectSelector()  # select(2) takes microseconds; epoll and poll round up to 1 ms
        sel.register(self.conn, selectors.EVENT_READ)
        t_start = time.monotonic()
        next_hb = t_start + HEARTBEAT_PERIOD_S
        while True:
            now = time.monotonic()
            if now - t_start > timeout_s:
                break
            due = [next_hb]
            if self.pending:
                due.append(self.pending[0][0])
            if self.enabled and self.next_free is not None and self.period:
                due.append(self.next_free)
            wait = max(0.0, min(due) - now)
            events = sel.select(wait)
            now = time.monotonic()
            if events:
                try:
                    data = self.conn.recv(65536)
                except ConnectionError:
                    data = b""
                if not data or self.closed:
                    self.report["closed_by_peer_s"] = now - (self.t_session or t_start)
                    break
                self.on_bytes(data, now)
                now = time.monotonic()
            if self.closed:
                self.report["closed_by_peer_s"] = now - (self.t_session or t_start)
                break
            while self.pending and self.pending[0][0] <= now:
                t_sample, seq, rig_seq = self.pending.pop(0)
                self.measurement(seq, rig_seq, t_sample)
            if self.enabled and self.next_free is not None and now >= self.next_free:
                # a period on the rig's own clock: last set-point held, no measurement
                self.free_periods += 1
                self.periods += 1
                self.next_free += self.period
                if self.free_periods >= self.watchdog_periods:
                    self.watchdog = True
                    self.report["watchdog_fired"] = True
                    self.enabled = False
                    self.advance(now)
                    self.u = 0.0
                    self.fault_code, self.fault_reason = 4, self.free_periods
            if now >= next_hb:
                if self.t_session is not None:
                    active = now - self.t_session >= self.after_s
                    if self.fault == "heartbeat_fault" and active:
                        self.fault_code, self.fault_reason = 2, 0x42
                    if self.fault == "safe_heartbeat" and active:
                        self.safe = True  # only the heartbeat says so: state 3, fault 0
                    if not (self.fault == "no_heartbeat" and active):
                        self.heartbeat()
                next_hb += HEARTBEAT_PERIOD_S
        self.conn.close()
        self.server.close()
        return self.report


def run(
    protocol: str,
    target: list[str],
    *,
    fault=None,
    after_s=0.3,
    every=50,
    timeout_s=30.0,
    watchdog_periods=WATCHDOG_PERIODS,
) -> dict:
    """Start the rig, run `target + ["--link", "tcp://127.0.0.1:PORT"]`, serve it until it
    closes the link; the report with the target's exit code, stdout and stderr.
    `watchdog_periods`: the rig's command watchdog (the protocol's 5 by default; a
    loaded machine holds the target off the CPU for longer than 5 periods now and then)."""
    rig = Rig(protocol, fault=fault, after_s=after_s, every=every, watchdog_periods=watchdog_periods)
    proc = subprocess.Popen(
        [*target, "--link", f"tcp://127.0.0.1:{rig.port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        report = rig.serve(timeout_s, alive=lambda: proc.poll() is None)
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    report["exit_code"] = proc.returncode
    report["stdout"], report["stderr"] = out, err
    summary = [line for line in out.splitlines() + err.splitlines() if line.startswith("piezo-rt summary ")]
    report["summary"] = json.loads(summary[-1][len("piezo-rt summary ") :]) if summary else None
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--protocol", choices=["serial", "slcan"], required=True)
    ap.add_argument("--fault", choices=FAULTS)
    ap.add_argument("--after-s", type=float, default=0.3)
    ap.add_argument("--every", type=int, default=50)
    ap.add_argument("target", nargs="+", help="the piezo-rt command line, without --link")
    a = ap.parse_args(argv)
    report = run(a.protocol, a.target, fault=a.fault, after_s=a.after_s, every=a.every)
    intervals = report.pop("cmd_intervals_s")[:]
    if intervals:
        intervals.sort()
        report["cmd_interval_median_s"] = intervals[len(intervals) // 2]
    print(json.dumps(report, indent=1))
    return report["exit_code"]


if __name__ == "__main__":
    sys.exit(main())
