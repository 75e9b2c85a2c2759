//! Property tests: every message through every link encoding, random bytes
//! into every decoder, and a corrupted serial stream that must resync.
#![allow(clippy::unwrap_used, clippy::panic)]

use piezo_hw::can::{CanFrame, FD_DLC_LEN, FD_MAX_LEN};
use piezo_hw::protocol::{
    classic, cobs, fd, serial, voltage_from_code, Capabilities, Channel, Command, FaultCode, Heartbeat, Hello,
    HelloAck, Measurement, Msg, Origin, SensorInfo, Setpoint, State, Status, I24_MAX, I24_MIN,
};
use piezo_hw::slcan;
use proptest::prelude::*;

fn arb_setpoint() -> impl Strategy<Value = Setpoint> {
    prop_oneof![
        any::<u16>().prop_map(Setpoint::DacCode),
        any::<i16>().prop_map(|c| Setpoint::Voltage(voltage_from_code(c))),
    ]
}

fn arb_state() -> impl Strategy<Value = State> {
    prop_oneof![Just(State::Init), Just(State::Idle), Just(State::Running), Just(State::SafeState), Just(State::Fault),]
}

prop_compose! {
    fn arb_command()(seq in any::<u16>(), setpoint in arb_setpoint(), enable in any::<bool>(),
                     safe_state in any::<bool>(), ts in any::<u32>()) -> Msg {
        Msg::Command(Command { seq, setpoint, enable, safe_state, target_timestamp_us: ts })
    }
}

prop_compose! {
    fn arb_measurement()(seq in any::<u16>(), cmd_seq in any::<u16>(), ts in any::<u32>(),
                         position in any::<u16>(), force in any::<u16>(), voltage in any::<u16>(),
                         status in any::<u16>()) -> Msg {
        Msg::Measurement(Measurement {
            seq, cmd_seq, rig_timestamp_us: ts, position, force, voltage, status: Status(status),
        })
    }
}

prop_compose! {
    fn arb_heartbeat()(rig in any::<bool>(), state in arb_state(), fault in any::<u8>(),
                       reason in any::<u16>(), dropped in any::<u16>(), crc in any::<u16>()) -> Msg {
        Msg::Heartbeat(Heartbeat {
            origin: if rig { Origin::Rig } else { Origin::Target },
            state, fault: FaultCode(fault), fault_reason: reason,
            frames_dropped: dropped, crc_errors: crc,
        })
    }
}

prop_compose! {
    fn arb_sensor_info()(ch in 0u8..3, bits in 1u8..=16, min in I24_MIN..=I24_MAX,
                         max in I24_MIN..=I24_MAX) -> Msg {
        let channel = match ch { 0 => Channel::Position, 1 => Channel::Force, _ => Channel::Voltage };
        Msg::SensorInfo(SensorInfo { channel, bits, min_units: min, max_units: max })
    }
}

prop_compose! {
    fn arb_hello()(ack in any::<bool>(), major in any::<u8>(), minor in any::<u8>(),
                   caps in any::<u16>(), rate in any::<u32>()) -> Msg {
        let capabilities = Capabilities(caps);
        if ack {
            Msg::HelloAck(HelloAck { major, minor, capabilities, sample_rate_hz: rate })
        } else {
            Msg::Hello(Hello { major, minor, capabilities, sample_rate_hz: rate })
        }
    }
}

fn arb_msg() -> impl Strategy<Value = Msg> {
    prop_oneof![arb_command(), arb_measurement(), arb_heartbeat(), arb_sensor_info(), arb_hello(),]
}

fn arb_frame() -> impl Strategy<Value = CanFrame> {
    (
        any::<bool>(),
        any::<bool>(),
        any::<bool>(),
        any::<bool>(),
        any::<u32>(),
        0usize..16,
        prop::collection::vec(any::<u8>(), FD_MAX_LEN),
    )
        .prop_map(|(ext, fd, brs, remote, id, dlc, bytes)| {
            let remote = remote && !fd;
            let len = if fd { usize::from(FD_DLC_LEN[dlc]) } else { dlc.min(8) };
            let mut data = [0u8; FD_MAX_LEN];
            if !remote {
                data[..len].copy_from_slice(&bytes[..len]);
            }
            CanFrame {
                id: if ext { id & 0x1FFF_FFFF } else { id & 0x7FF },
                extended: ext,
                remote,
                fd,
                brs: brs && fd,
                len: len as u8,
                data,
            }
        })
}

proptest! {
    #[test]
    fn classic_round_trip(msg in arb_msg(), node in 0u8..=127) {
        let mut buf = [0u8; 8];
        let (id, n) = classic::encode(&msg, node, &mut buf).unwrap();
        prop_assert_eq!(n, 8);
        prop_assert_eq!(classic::decode(u32::from(id), &buf[..n]).unwrap(), (node, msg.classic_projection()));
    }

    #[test]
    fn fd_round_trip(msg in arb_msg(), node in 0u8..=127) {
        let f = fd::encode_frame(&msg, node).unwrap();
        prop_assert!(f.fd && f.brs);
        prop_assert_eq!(fd::decode_frame(&f).unwrap(), (node, msg));
    }

    #[test]
    fn serial_round_trip(msg in arb_msg()) {
        let mut buf = [0u8; serial::MAX_SENT_FRAME_LEN];
        let n = serial::encode(&msg, &mut buf).unwrap();
        prop_assert_eq!(n, serial::encoded_len(msg.kind()));
        prop_assert_eq!(serial::decode(&buf[..n]).unwrap(), msg);
    }

    #[test]
    fn slcan_round_trip_of_messages(msg in arb_msg(), node in 0u8..=127, use_fd in any::<bool>()) {
        let frame = if use_fd { fd::encode_frame(&msg, node) } else { classic::encode_frame(&msg, node) }.unwrap();
        let mut line = [0u8; slcan::MAX_LINE_LEN];
        let n = slcan::encode_frame(&frame, &mut line).unwrap();
        prop_assert_eq!(line[n - 1], b'\r');
        let slcan::SlcanEvent::Frame(back, None) = slcan::decode_line(&line[..n - 1]).unwrap() else {
            panic!("not a frame");
        };
        prop_assert_eq!(back, frame);
        let (node2, msg2) = if use_fd { fd::decode_frame(&back) } else { classic::decode_frame(&back) }.unwrap();
        prop_assert_eq!(node2, node);
        prop_assert_eq!(msg2, if use_fd { msg } else { msg.classic_projection() });
    }

    #[test]
    fn slcan_round_trip_of_any_frame(frame in arb_frame()) {
        let mut line = [0u8; slcan::MAX_LINE_LEN];
        let n = slcan::encode_frame(&frame, &mut line).unwrap();
        prop_assert_eq!(slcan::decode_line(&line[..n - 1]).unwrap(), slcan::SlcanEvent::Frame(frame, None));
    }

    #[test]
    fn slcan_stream_any_chunking(frames in prop::collection::vec(arb_frame(), 1..20),
                                 cuts in prop::collection::vec(any::<usize>(), 0..10)) {
        let mut stream = Vec::new();
        for f in &frames {
            let mut line = [0u8; slcan::MAX_LINE_LEN];
            let n = slcan::encode_frame(f, &mut line).unwrap();
            stream.extend_from_slice(&line[..n]);
        }
        let mut cuts: Vec<usize> = cuts.iter().map(|c| c % (stream.len() + 1)).collect();
        cuts.push(0);
        cuts.push(stream.len());
        cuts.sort_unstable();
        let mut dec = slcan::StreamDecoder::new();
        let mut got = Vec::new();
        for w in cuts.windows(2) {
            dec.feed(&stream[w[0]..w[1]], |r| got.push(r));
        }
        let want: Vec<_> = frames.iter().map(|f| Ok(slcan::SlcanEvent::Frame(*f, None))).collect();
        prop_assert_eq!(got, want);
    }

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..200), id in any::<u32>(),
                                kind in 0usize..7) {
        let _ = classic::decode(id, &bytes);
        let _ = classic::decode(id & 0x7FF, &bytes);
        let _ = fd::decode(id & 0x7FF, &bytes);
        let _ = fd::decode_payload(piezo_hw::protocol::MsgKind::ALL[kind], &bytes);
        let _ = serial::decode(&bytes);
        let mut out = [0u8; 256];
        let _ = cobs::decode(&bytes, &mut out);
        let _ = slcan::decode_line(&bytes);
        let mut s = serial::StreamDecoder::new();
        s.feed(&bytes, |_| {});
        let mut l = slcan::StreamDecoder::new();
        l.feed(&bytes, |_| {});
    }

    #[test]
    fn serial_stream_resyncs(msgs in prop::collection::vec(arb_msg(), 1..40),
                             damage in prop::collection::vec((0u8..6, any::<usize>(), any::<u8>()), 40),
                             chunk in 1usize..64) {
        // Encode every message; damage some frames; then check that every
        // intact frame (its bytes and the previous frame's delimiter
        // untouched) comes out, in order.
        let mut stream = Vec::new();
        let mut intact = Vec::new();
        let mut prev_delim_ok = true;
        for (i, msg) in msgs.iter().enumerate() {
            let mut buf = [0u8; serial::MAX_SENT_FRAME_LEN];
            let n = serial::encode(msg, &mut buf).unwrap();
            let mut frame = buf[..n].to_vec();
            let (op, pos, val) = damage[i];
            let mut ok = true;
            let mut delim_ok = true;
            match op {
                0 => { // flip bits of one byte (possibly the delimiter)
                    let p = pos % n;
                    frame[p] ^= val | 1;
                    ok = false;
                    delim_ok = p != n - 1;
                }
                1 => { // drop one byte
                    let p = pos % n;
                    frame.remove(p);
                    ok = false;
                    delim_ok = p != n - 1;
                }
                2 => { // insert a byte before the delimiter
                    frame.insert(pos % n, val);
                    ok = false;
                }
                3 => { // lose the whole frame
                    frame.clear();
                    ok = false;
                    // The next frame follows whatever delimiter preceded this one.
                    delim_ok = prev_delim_ok;
                }
                _ => {}
            }
            if ok && prev_delim_ok {
                intact.push(*msg);
            }
            prev_delim_ok = delim_ok;
            stream.extend_from_slice(&frame);
        }
        let mut dec = serial::StreamDecoder::new();
        let mut got = Vec::new();
        for c in stream.chunks(chunk) {
            dec.feed(c, |r| if let Ok(m) = r { got.push(m) });
        }
        // `intact` must be a subsequence of `got`.
        let mut it = got.iter();
        for want in &intact {
            prop_assert!(it.any(|g| g == want), "intact frame {:?} not recovered", want);
        }
        let st = dec.stats();
        prop_assert!(st.frames_ok as usize >= intact.len());
    }
}
