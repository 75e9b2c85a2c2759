//! Arbitrary bytes into every decoder of piezo-hw: none may panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piezo_hw::protocol::{classic, cobs, fd, serial, MsgKind};
use piezo_hw::slcan;

fuzz_target!(|data: &[u8]| {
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
});
