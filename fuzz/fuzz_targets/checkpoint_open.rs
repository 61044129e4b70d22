//! Fuzzes the checkpoint loader: any bytes, written to a file and opened as
//! a `tiny` checkpoint, must give `Ok` or a clear `Err` — never a panic, and
//! never an allocation larger than the file justifies (libFuzzer's
//! `-rss_limit_mb` and `-malloc_limit_mb` catch those). When a file opens,
//! every tensor is read and converted too.
//!
//! `cargo +nightly fuzz run checkpoint_open -- -max_total_time=60`; seed the
//! corpus with a real file: `cargo run --release -- init --preset tiny --out
//! fuzz/corpus/checkpoint_open/tiny.safetensors`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = std::env::temp_dir().join(format!("d2vla-fuzz-{}.safetensors", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return;
    }
    for preset in [None, Some("tiny")] {
        if let Ok(ckpt) = d2vla_engine::Checkpoint::open(&path, preset) {
            let _ = ckpt.to_host();
            for name in ckpt.unused_tensors().to_vec() {
                let _ = ckpt.bytes_of(&name);
            }
        }
    }
});
