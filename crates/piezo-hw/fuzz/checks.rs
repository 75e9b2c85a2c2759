//! The properties the fuzz targets check, shared with the corpus replay in
//! `crates/piezo-hw/tests/fuzz_corpus.rs` (one source: the committed corpus is
//! replayed by `cargo test` exactly as the fuzzer ran it).

use arbitrary::Unstructured;
use piezo_hw::protocol::{
    classic, cobs, fd, serial, voltage_from_code, Capabilities, Channel, Command, FaultCode, Heartbeat, Hello,
    HelloAck, Measurement, Msg, MsgKind, Origin, SensorInfo, Setpoint, State, Status, I24_MAX, I24_MIN,
};
use piezo_hw::slcan;

/// Arbitrary bytes into every decoder of piezo-hw: none may panic.
pub fn decode_no_panic(data: &[u8]) {
    let (id, rest) = match data.split_first_chunk::<2>() {
        Some((id, rest)) => (u32::from(u16::from_le_bytes(*id)), rest),
        None => (0, data),
    };
    let _ = classic::decode(id, rest);
    let _ = classic::decode(id & 0x7FF, rest);
    let _ = fd::decode(id & 0x7FF, rest);
    for kind in MsgKind::ALL {
        let _ = fd::decode_payload(kind, rest);
    }
    let _ = serial::decode(data);
    let mut out = [0u8; 512];
    let _ = cobs::decode(data, &mut out);
    let _ = cobs::decode(data, &mut out[..8]);
    let _ = slcan::decode_line(data);
    let mut s = serial::StreamDecoder::new();
    s.feed(data, |_| {});
    let mut l = slcan::StreamDecoder::new();
    l.feed(data, |_| {});
}

fn arb_msg(u: &mut Unstructured<'_>) -> arbitrary::Result<Msg> {
    Ok(match u.int_in_range(0..=5u8)? {
        0 => Msg::Command(Command {
            seq: u.arbitrary()?,
            setpoint: if u.arbitrary()? {
                Setpoint::Voltage(voltage_from_code(u.arbitrary()?))
            } else {
                Setpoint::DacCode(u.arbitrary()?)
            },
            enable: u.arbitrary()?,
            safe_state: u.arbitrary()?,
            target_timestamp_us: u.arbitrary()?,
        }),
        1 => Msg::Measurement(Measurement {
            seq: u.arbitrary()?,
            cmd_seq: u.arbitrary()?,
            rig_timestamp_us: u.arbitrary()?,
            position: u.arbitrary()?,
            force: u.arbitrary()?,
            voltage: u.arbitrary()?,
            status: Status(u.arbitrary()?),
        }),
        2 => Msg::Heartbeat(Heartbeat {
            origin: if u.arbitrary()? { Origin::Rig } else { Origin::Target },
            state: *u.choose(&[State::Init, State::Idle, State::Running, State::SafeState, State::Fault])?,
            fault: FaultCode(u.arbitrary()?),
            fault_reason: u.arbitrary()?,
            frames_dropped: u.arbitrary()?,
            crc_errors: u.arbitrary()?,
        }),
        3 => Msg::SensorInfo(SensorInfo {
            channel: *u.choose(&[Channel::Position, Channel::Force, Channel::Voltage])?,
            bits: u.int_in_range(1..=16)?,
            min_units: u.int_in_range(I24_MIN..=I24_MAX)?,
            max_units: u.int_in_range(I24_MIN..=I24_MAX)?,
        }),
        4 => Msg::Hello(Hello {
            major: u.arbitrary()?,
            minor: u.arbitrary()?,
            capabilities: Capabilities(u.arbitrary()?),
            sample_rate_hz: u.arbitrary()?,
        }),
        _ => Msg::HelloAck(HelloAck {
            major: u.arbitrary()?,
            minor: u.arbitrary()?,
            capabilities: Capabilities(u.arbitrary()?),
            sample_rate_hz: u.arbitrary()?,
        }),
    })
}

/// An arbitrary message, encoded and decoded on every link, equals the
/// original (classic CAN up to its documented projection), and so does its
/// FD frame through SLCAN. Panics (the fuzzer's failure) when it does not.
pub fn round_trip(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let Ok(msg) = arb_msg(&mut u) else { return };
    let node = u.int_in_range(0..=127u8).unwrap_or(0);

    let mut buf = [0u8; 64];
    let (id, n) = classic::encode(&msg, node, &mut buf).expect("classic encode");
    assert_eq!(classic::decode(u32::from(id), &buf[..n]).expect("classic decode"), (node, msg.classic_projection()));

    let f = fd::encode_frame(&msg, node).expect("fd encode");
    assert_eq!(fd::decode_frame(&f).expect("fd decode"), (node, msg));

    let n = serial::encode(&msg, &mut buf).expect("serial encode");
    assert_eq!(serial::decode(&buf[..n]).expect("serial decode"), msg);

    let mut line = [0u8; slcan::MAX_LINE_LEN];
    let n = slcan::encode_frame(&f, &mut line).expect("slcan encode");
    assert_eq!(slcan::decode_line(&line[..n - 1]).expect("slcan decode"), slcan::SlcanEvent::Frame(f, None));
}
