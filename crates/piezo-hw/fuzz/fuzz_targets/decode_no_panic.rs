//! Arbitrary bytes into every decoder of piezo-hw: none may panic
//! (`checks::decode_no_panic`, replayed over the committed corpus by
//! `cargo test -p piezo-hw --test fuzz_corpus`).
#![no_main]

#[allow(dead_code)]
#[path = "../checks.rs"]
mod checks;

libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::decode_no_panic(data));
