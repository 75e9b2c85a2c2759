//! SLCAN interop with python-can: python-can's `slcan` interface talks to
//! this crate's SLCAN codec acting as adapter + rig over loopback TCP.
//! Skipped (passes with a note) when `python3 -c "import can, serial"` fails.
#![allow(clippy::unwrap_used, clippy::panic)]

use piezo_hw::protocol::{classic, fd, Command, Measurement, Msg, Setpoint, Status};
use piezo_hw::slcan::{self, SlcanCommand, SlcanEvent};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::process::{Command as Proc, Stdio};
use std::time::Duration;

fn python_can_available() -> bool {
    Proc::new("python3")
        .args(["-c", "import can, serial"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

fn meas() -> Msg {
    Msg::Measurement(Measurement {
        seq: 0xBEEF,
        cmd_seq: 0x1234,
        rig_timestamp_us: 0xDEAD_0001,
        position: 0x8001,
        force: 0x0100,
        voltage: 0xFFFE,
        status: Status(Status::ENABLED | Status::CLIPPED | 0x0100),
    })
}

#[test]
fn python_can_slcan_interop() {
    if !python_can_available() {
        eprintln!("SKIPPED: python-can (and pyserial) not importable");
        return;
    }
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/slcan_interop.py");
    let mut child = Proc::new("python3").arg(script).arg(port.to_string()).stdout(Stdio::piped()).spawn().unwrap();
    let (mut sock, _) = listener.accept().unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(10))).unwrap();

    // Act as the adapter: answer commands, collect the two command frames.
    let mut dec = slcan::StreamDecoder::new();
    let mut commands = Vec::new();
    let mut frames = Vec::new();
    let mut raw = Vec::new();
    let mut buf = [0u8; 256];
    while frames.len() < 2 {
        let n = sock.read(&mut buf).unwrap();
        assert!(n > 0, "python-can closed early");
        raw.extend_from_slice(&buf[..n]);
        let mut answers = Vec::new();
        dec.feed(&buf[..n], |ev| match ev.unwrap() {
            SlcanEvent::Command(c) => {
                commands.push(c);
                answers.push(b'\r');
            }
            SlcanEvent::Ok => answers.push(b'\r'),
            SlcanEvent::Frame(f, _) => {
                frames.push(f);
                answers.extend_from_slice(b"z\r");
            }
            other => panic!("unexpected line {other:?}"),
        });
        sock.write_all(&answers).unwrap();
    }
    // python-can 4.x opens with C, S8, an empty data-bit-rate line, O
    // (end of `set_bitrate`), and O again (end of `__init__`).
    assert_eq!(commands, vec![SlcanCommand::Close, SlcanCommand::Bitrate(8), SlcanCommand::Open, SlcanCommand::Open]);
    let text = String::from_utf8_lossy(&raw);
    assert!(text.contains("t1018"), "{text:?}");
    assert!(text.contains("b1019"), "{text:?}");

    let (node, m) = classic::decode_frame(&frames[0]).unwrap();
    assert_eq!(node, 1);
    assert_eq!(
        m,
        Msg::Command(Command {
            seq: 7,
            setpoint: Setpoint::Voltage(42.5),
            enable: true,
            safe_state: false,
            target_timestamp_us: 123_456,
        })
    );
    assert!(frames[1].fd && frames[1].brs);
    let (node, m) = fd::decode_frame(&frames[1]).unwrap();
    assert_eq!(node, 1);
    assert_eq!(
        m,
        Msg::Command(Command {
            seq: 0x1234,
            setpoint: Setpoint::DacCode(40_000),
            enable: true,
            safe_state: false,
            target_timestamp_us: 99,
        })
    );

    // Send a classic and an FD measurement back.
    let cf = classic::encode_frame(&meas(), 1).unwrap();
    let ff = fd::encode_frame(&meas(), 1).unwrap();
    let mut out = Vec::new();
    for f in [&cf, &ff] {
        let mut line = [0u8; slcan::MAX_LINE_LEN];
        let n = slcan::encode_frame(f, &mut line).unwrap();
        out.extend_from_slice(&line[..n]);
    }
    sock.write_all(&out).unwrap();

    let mut lines = Vec::new();
    let stdout = child.stdout.take().unwrap();
    for line in BufReader::new(stdout).lines() {
        lines.push(line.unwrap());
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "python side failed: {lines:?}");
    assert_eq!(lines.len(), 2, "{lines:?}");
    let hex = |f: &piezo_hw::can::CanFrame| -> String { f.payload().iter().map(|b| format!("{b:02X}")).collect() };
    // Classic: id 0x181 = 385, cmd_seq low byte 0x34, status low byte 0x41.
    let l0 = &lines[0];
    assert!(l0.contains("\"id\": 385"), "{l0}");
    assert!(l0.contains("\"fd\": false"), "{l0}");
    assert!(l0.contains(&format!("\"hex\": \"{}\"", hex(&cf))), "{l0}");
    assert!(l0.contains("\"cmd_seq\": 52"), "{l0}");
    assert!(l0.contains("\"pos\": 32769"), "{l0}");
    assert!(l0.contains("\"status\": 65"), "{l0}");
    // FD: full fields.
    let l1 = &lines[1];
    assert!(l1.contains("\"fd\": true") && l1.contains("\"brs\": true"), "{l1}");
    assert!(l1.contains("\"len\": 16"), "{l1}");
    assert!(l1.contains(&format!("\"hex\": \"{}\"", hex(&ff))), "{l1}");
    assert!(l1.contains("\"seq\": 48879"), "{l1}");
    assert!(l1.contains("\"ts\": 3735879681"), "{l1}");
    assert!(l1.contains("\"volt\": 65534"), "{l1}");
    assert!(l1.contains("\"status\": 321"), "{l1}");
}
