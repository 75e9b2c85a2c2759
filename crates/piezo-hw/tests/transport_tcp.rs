//! Transports over TCP loopback: serial bridge both ends, SLCAN host
//! against an emulated adapter, timeouts and closed links.
#![allow(clippy::unwrap_used, clippy::panic)]

use piezo_hw::protocol::{Command, Measurement, Msg, Setpoint, Status};
use piezo_hw::slcan::{self, SlcanCommand, SlcanEvent};
use piezo_hw::transport::{SerialTransport, SlcanConfig, SlcanTransport, Transport, TransportError};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::thread;
use std::time::{Duration, Instant};

fn pair() -> (TcpStream, TcpStream) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = TcpStream::connect(l.local_addr().unwrap()).unwrap();
    let (b, _) = l.accept().unwrap();
    (a, b)
}

fn cmd(seq: u16) -> Msg {
    Msg::Command(Command {
        seq,
        setpoint: Setpoint::Voltage(12.5),
        enable: true,
        safe_state: false,
        target_timestamp_us: 100 * u32::from(seq),
    })
}

fn meas(seq: u16) -> Msg {
    Msg::Measurement(Measurement {
        seq,
        cmd_seq: seq,
        rig_timestamp_us: 0,
        position: 1000 + seq,
        force: 2000,
        voltage: 3000,
        status: Status(Status::ENABLED),
    })
}

#[test]
fn serial_loop_over_tcp() {
    let (a, b) = pair();
    let rig = thread::spawn(move || {
        let mut rig = SerialTransport::new(b).unwrap();
        for _ in 0..100 {
            let Msg::Command(c) = rig.recv(Duration::from_secs(5)).unwrap() else {
                panic!("expected a command");
            };
            rig.send(&meas(c.seq)).unwrap();
        }
    });
    let mut target = SerialTransport::new(a).unwrap();
    for s in 0..100 {
        target.send(&cmd(s)).unwrap();
        assert_eq!(target.recv(Duration::from_secs(5)).unwrap(), meas(s));
    }
    rig.join().unwrap();
    assert_eq!(target.stats().frames_ok, 100);
    assert_eq!(target.stats().frames_bad, 0);
}

#[test]
fn serial_skips_garbage_between_frames() {
    let (a, mut b) = pair();
    let mut target = SerialTransport::new(a).unwrap();
    let mut buf = [0u8; 64];
    let n = piezo_hw::protocol::serial::encode(&meas(9), &mut buf).unwrap();
    b.write_all(b"\x13\x37garbage\x00").unwrap();
    b.write_all(&buf[..n / 2]).unwrap();
    b.flush().unwrap();
    thread::sleep(Duration::from_millis(20));
    b.write_all(&buf[n / 2..n]).unwrap();
    assert_eq!(target.recv(Duration::from_secs(5)).unwrap(), meas(9));
    assert_eq!(target.stats().frames_bad, 1);
}

#[test]
fn recv_times_out_instead_of_hanging() {
    let (a, _b) = pair();
    let mut t = SerialTransport::new(a).unwrap();
    let start = Instant::now();
    let r = t.recv(Duration::from_millis(50));
    let took = start.elapsed();
    assert!(matches!(r, Err(TransportError::Timeout(_))), "{r:?}");
    assert!(took >= Duration::from_millis(50) && took < Duration::from_secs(2), "{took:?}");
}

#[test]
fn recv_reports_closed_link() {
    let (a, b) = pair();
    drop(b);
    let mut t = SerialTransport::new(a).unwrap();
    assert!(matches!(t.recv(Duration::from_secs(2)), Err(TransportError::Closed)));
}

/// An SLCAN adapter + rig emulator: answers set-up commands (BEL to the
/// first `C`, as adapters do when already closed), acknowledges frames with
/// `z`, and answers each command frame with a measurement frame.
fn emulated_adapter(mut s: TcpStream, fd: bool, n: usize) -> Vec<SlcanCommand> {
    let mut dec = slcan::StreamDecoder::new();
    let mut cmds = Vec::new();
    let mut answered = 0;
    let mut first_close = true;
    let mut buf = [0u8; 256];
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    while answered < n {
        let k = s.read(&mut buf).unwrap();
        assert!(k > 0, "host closed early");
        let mut out = Vec::new();
        dec.feed(&buf[..k], |ev| match ev.unwrap() {
            SlcanEvent::Command(c) => {
                cmds.push(c);
                if c == SlcanCommand::Close && first_close {
                    first_close = false;
                    out.push(slcan::BELL);
                } else {
                    out.push(b'\r');
                }
            }
            SlcanEvent::Frame(f, _) => {
                assert_eq!(f.fd, fd);
                let (node, msg) = if fd {
                    piezo_hw::protocol::fd::decode_frame(&f)
                } else {
                    piezo_hw::protocol::classic::decode_frame(&f)
                }
                .unwrap();
                let Msg::Command(c) = msg else { panic!("expected a command") };
                out.extend_from_slice(b"z\r");
                // Foreign traffic on the bus must be ignored by the host.
                out.extend_from_slice(b"t7FF0\rt1850\r");
                let reply = if fd {
                    piezo_hw::protocol::fd::encode_frame(&meas(c.seq), node)
                } else {
                    piezo_hw::protocol::classic::encode_frame(&meas(c.seq), node)
                }
                .unwrap();
                let mut line = [0u8; slcan::MAX_LINE_LEN];
                let m = slcan::encode_frame(&reply, &mut line).unwrap();
                out.extend_from_slice(&line[..m]);
                answered += 1;
            }
            other => panic!("unexpected {other:?}"),
        });
        s.write_all(&out).unwrap();
    }
    cmds
}

fn slcan_loop(fd: bool) {
    let (a, b) = pair();
    let adapter = thread::spawn(move || emulated_adapter(b, fd, 50));
    let cfg = SlcanConfig { node: 3, bitrate: 1_000_000, data_bitrate: fd.then_some(5_000_000) };
    let mut host = SlcanTransport::open(a, cfg).unwrap();
    for s in 0..50u16 {
        host.send(&cmd(s)).unwrap();
        let got = host.recv(Duration::from_secs(5)).unwrap();
        let want = if fd { meas(s) } else { meas(s).classic_projection() };
        assert_eq!(got, want);
    }
    let cmds = adapter.join().unwrap();
    let mut want = vec![SlcanCommand::Close, SlcanCommand::Bitrate(8)];
    if fd {
        want.push(SlcanCommand::DataBitrate(5));
    }
    want.push(SlcanCommand::Open);
    assert_eq!(cmds, want);
    let st = host.stats();
    assert_eq!(st.messages, 50);
    assert_eq!(st.foreign_frames, 100);
}

#[test]
fn slcan_classic_loop_over_tcp() {
    slcan_loop(false);
}

#[test]
fn slcan_fd_loop_over_tcp() {
    slcan_loop(true);
}

#[test]
fn slcan_bell_after_setup_is_an_error() {
    let (a, mut b) = pair();
    let mut host = SlcanTransport::new(a, 1, false).unwrap();
    b.write_all(b"\x07").unwrap();
    assert!(matches!(host.recv(Duration::from_secs(2)), Err(TransportError::AdapterError)));
    assert!(matches!(
        SlcanTransport::open(pair().0, SlcanConfig { node: 1, bitrate: 123, data_bitrate: None }),
        Err(TransportError::Config(_))
    ));
}
