//! Arbitrary message -> encode -> decode == original, on every link
//! (classic CAN up to its documented projection), and through SLCAN
//! (`checks::round_trip`, replayed over the committed corpus by
//! `cargo test -p piezo-hw --test fuzz_corpus`).
#![no_main]

#[allow(dead_code)]
#[path = "../checks.rs"]
mod checks;

libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::round_trip(data));
