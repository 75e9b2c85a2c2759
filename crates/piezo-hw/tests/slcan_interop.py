"""python-can side of the SLCAN interop test (called by python_can_interop.rs).

Connects python-can's `slcan` interface to the Rust adapter emulator on
socket://127.0.0.1:PORT, sends a classic and a CAN FD command frame laid out
as in docs/protocol.md, then receives two measurement frames and prints one
JSON line per frame (id, flags, data and the fields decoded with `struct`).
"""

import json
import struct
import sys

import can


def main() -> int:
    port = int(sys.argv[1])
    bus = can.Bus(
        interface="slcan",
        channel=f"socket://127.0.0.1:{port}",
        bitrate=1_000_000,
        sleep_after_open=0,
    )
    try:
        # Classic Command for node 1: seq 7, flags enable|voltage, 42.5 V, t = 123456 us.
        classic = struct.pack("<BBhI", 7, 0x05, round(42.5 / 0.005), 123456)
        bus.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=classic))
        # CAN FD Command: seq 0x1234, flags enable, DAC code 40000, t = 99 us, padded to 12.
        fd = struct.pack("<HBHI", 0x1234, 0x01, 40000, 99) + bytes(3)
        bus.send(
            can.Message(
                arbitration_id=0x101,
                is_extended_id=False,
                is_fd=True,
                bitrate_switch=True,
                data=fd,
            )
        )
        got = 0
        while got < 2:
            msg = bus.recv(timeout=5.0)
            if msg is None:
                print(json.dumps({"error": "timeout"}), flush=True)
                return 1
            data = bytes(msg.data)
            out = {
                "id": msg.arbitration_id,
                "fd": msg.is_fd,
                "brs": msg.bitrate_switch,
                "len": len(data),
                "hex": data.hex().upper(),
            }
            if msg.is_fd:
                seq, cmd_seq, ts, pos, force, volt, status = struct.unpack("<HHIHHHH", data[:16])
                out.update(seq=seq, cmd_seq=cmd_seq, ts=ts, pos=pos, force=force, volt=volt, status=status)
            else:
                pos, force, volt, cmd_seq, status = struct.unpack("<HHHBB", data)
                out.update(cmd_seq=cmd_seq, pos=pos, force=force, volt=volt, status=status)
            print(json.dumps(out), flush=True)
            got += 1
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
