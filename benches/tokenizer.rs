//! The tokenizer at PaliGemma's size: loading a 256,000-piece BPE model
//! with byte fallback, and encoding a 200-token prompt (π0.5's instruction
//! slots) in openpi's π0.5 state format.
//!
//! The model is tests/fixtures/tokenizer/bench256k.model, written by
//! `make_fixtures.py --big` (bpe.model's pieces plus generated ones its merges
//! reach); D2VLA_BENCH_TOKENIZER=FILE benches another one (PaliGemma's own
//! paligemma_tokenizer.model, say).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use criterion::Criterion;
use d2vla::engine::prompt::{encode_prompt, PromptFormat};
use d2vla::engine::Tokenizer;

fn model_path() -> PathBuf {
    std::env::var_os("D2VLA_BENCH_TOKENIZER")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures/tokenizer/bench256k.model")
        })
}

/// Words of a robot instruction until `tok` gives at least `n` ids for them.
fn prompt_of(tok: &Tokenizer, n: usize) -> String {
    let words =
        "pick up the red cup and put it in the basket next to the plate then close the drawer";
    let mut text = String::new();
    for w in words.split(' ').cycle() {
        if tok.encode(&text).len() >= n {
            break;
        }
        if !text.is_empty() {
            text.push(' ');
        }
        text.push_str(w);
    }
    text
}

fn main() {
    let path = model_path();
    let bytes = std::fs::read(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; write it with `python tests/fixtures/tokenizer/make_fixtures.py --big {}`",
            path.display(),
            path.display()
        )
    });
    let mut c = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .without_plots()
        .configure_from_args();

    let t = Instant::now();
    let tok = Tokenizer::from_bytes(&bytes).expect("the bench model");
    println!(
        "tokenizer: {} ({} pieces, {:.1} MB): first load {:.1} ms",
        path.display(),
        tok.vocab_size(),
        bytes.len() as f64 / 1e6,
        t.elapsed().as_secs_f64() * 1e3
    );
    c.bench_function("tokenizer/load", |b| {
        b.iter(|| Tokenizer::from_bytes(&bytes).unwrap())
    });

    let text = prompt_of(&tok, 200);
    let ids = tok.encode(&text);
    c.bench_function(&format!("tokenizer/encode/{}-tokens", ids.len()), |b| {
        b.iter(|| tok.encode(&text))
    });
    let state: Vec<f32> = (0..8).map(|i| i as f32 / 8.0 - 0.5).collect();
    c.bench_function("tokenizer/encode_prompt/pi05-state/200", |b| {
        b.iter(|| encode_prompt(&tok, PromptFormat::Pi05State, &text, Some(&state), 200).unwrap())
    });

    let reps = 200;
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(tok.encode(std::hint::black_box(&text)));
    }
    let per = t.elapsed().as_secs_f64() / reps as f64;
    println!(
        "encode: {} tokens ({} bytes) in {:.1} µs: {:.2} M tokens/s",
        ids.len(),
        text.len(),
        per * 1e6,
        ids.len() as f64 / per / 1e6
    );
    c.final_summary();
}
