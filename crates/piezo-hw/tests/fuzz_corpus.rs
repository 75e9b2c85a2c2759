//! The committed fuzz corpus (`crates/piezo-hw/fuzz/corpus/<target>/`), replayed
//! through the fuzz targets' own checks (`fuzz/checks.rs`) on every `cargo test`:
//! every input the fuzzer kept (its coverage, `docs/protocol.md`, "Fuzzing") stays
//! decodable without a panic and round-trips, without a nightly toolchain.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

#[path = "../fuzz/checks.rs"]
mod checks;

use std::path::PathBuf;

fn corpus(target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("the committed corpus {}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files.into_iter().map(|p| (p.clone(), std::fs::read(&p).unwrap())).collect()
}

fn replay(target: &str, check: fn(&[u8])) {
    let inputs = corpus(target);
    assert!(inputs.len() >= 20, "{target}: only {} corpus inputs committed", inputs.len());
    for (path, data) in &inputs {
        if std::panic::catch_unwind(|| check(data)).is_err() {
            panic!("{target}: corpus input {} fails", path.display());
        }
    }
}

#[test]
fn decode_no_panic_corpus_replays() {
    replay("decode_no_panic", checks::decode_no_panic);
}

#[test]
fn round_trip_corpus_replays() {
    replay("round_trip", checks::round_trip);
}

#[test]
fn the_checks_catch_a_panic() {
    // The replay reports a failing input (a check that cannot fail would pass anything).
    let r = std::panic::catch_unwind(|| replay("decode_no_panic", |_| panic!("injected")));
    assert!(r.is_err());
}
