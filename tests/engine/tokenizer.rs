//! The SentencePiece tokenizer and openpi's prompt formats against Python:
//! the ids `sentencepiece` gives for every prompt of the corpus under each
//! fixture model, and what openpi's own `PaligemmaTokenizer.tokenize`
//! returns for both formats (tests/fixtures/tokenizer/make_fixtures.py wrote
//! them); bad tokenizer files; the vocabulary check; `d2vla tokenize`.

use std::path::{Path, PathBuf};
use std::process::Command;

use d2vla::engine::prompt::{discretize_state, encode_prompt, Prompt, PromptFormat};
use d2vla::engine::{EngineError, Tokenizer};
use serde_json::Value;

const MODELS: [&str; 3] = ["bpe.model", "unigram.model", "test.model"];

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tokenizer")
}

fn json(name: &str) -> Value {
    let text = std::fs::read_to_string(fixtures().join(name)).expect("fixture file");
    serde_json::from_str(&text).expect("fixture JSON")
}

fn load(name: &str) -> Tokenizer {
    Tokenizer::load(&fixtures().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn ids_of(v: &Value) -> Vec<u32> {
    v.as_array()
        .expect("id array")
        .iter()
        .map(|x| x.as_u64().expect("id") as u32)
        .collect()
}

#[test]
fn ids_equal_python_sentencepiece_for_every_prompt_and_model() {
    let doc = json("ids.json");
    let prompts: Vec<&str> = doc["prompts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap())
        .collect();
    assert!(prompts.len() >= 500, "{} prompts", prompts.len());
    let mut report = Vec::new();
    for model in MODELS {
        let tok = load(model);
        let special = &doc["special"][model];
        assert_eq!(tok.vocab_size() as u64, special["pieces"].as_u64().unwrap());
        assert_eq!(u64::from(tok.bos()), special["bos"].as_u64().unwrap());
        let want = doc["ids"][model].as_array().unwrap();
        let mut wrong = Vec::new();
        for (p, w) in prompts.iter().zip(want) {
            let got = tok.encode(p);
            if got != ids_of(w) {
                wrong.push(format!("{p:?}: want {:?} got {got:?}", ids_of(w)));
            }
        }
        report.push(format!(
            "{model}: {}/{} equal",
            prompts.len() - wrong.len(),
            prompts.len()
        ));
        assert!(
            wrong.is_empty(),
            "{model}: {} of {} prompts differ from Python, first: {}",
            wrong.len(),
            prompts.len(),
            wrong[..wrong.len().min(3)].join("; ")
        );
    }
    eprintln!("{}", report.join(", "));
}

#[test]
fn prompts_equal_openpi_for_both_formats() {
    let doc = json("openpi.json");
    let cases = doc["cases"].as_array().unwrap();
    assert!(cases.len() > 100);
    let toks: Vec<(&str, Tokenizer)> = ["test.model", "bpe.model"]
        .into_iter()
        .map(|m| (m, load(m)))
        .collect();
    let (mut truncated, mut states) = (0, 0);
    for case in cases {
        let model = case["model"].as_str().unwrap();
        let tok = &toks.iter().find(|(m, _)| *m == model).unwrap().1;
        let format: PromptFormat = case["format"].as_str().unwrap().parse().unwrap();
        let state: Option<Vec<f32>> = case["state"]
            .as_array()
            .map(|s| s.iter().map(|v| v.as_f64().unwrap() as f32).collect());
        let max_len = case["max_len"].as_u64().unwrap() as usize;
        let text = case["prompt"].as_str().unwrap();
        let prompt = encode_prompt(tok, format, text, state.as_deref(), max_len)
            .unwrap_or_else(|e| panic!("{case}: {e}"));
        let (ids, mask) = prompt.padded(max_len);
        let what = format!(
            "{model} {format} max_len {max_len} {text:?} state {:?}",
            case["state_name"]
        );
        assert_eq!(ids, ids_of(&case["tokens"]), "{what}");
        let mask_len = case["mask_len"].as_u64().unwrap() as usize;
        assert_eq!(
            mask,
            (0..max_len).map(|i| i < mask_len).collect::<Vec<_>>(),
            "{what}"
        );
        assert_eq!(prompt.ids.len(), mask_len, "{what}");
        let warned = case["warned"].as_bool().unwrap();
        assert_eq!(prompt.truncated_from.is_some(), warned, "{what}");
        truncated += usize::from(warned);
        states += usize::from(state.is_some());
    }
    assert!(
        truncated > 10 && states > 50,
        "{truncated} truncated, {states} with a state"
    );
}

#[test]
fn state_bins_equal_numpy_digitize() {
    let doc = json("openpi.json");
    let cases = doc["digitize"].as_array().unwrap();
    let values: Vec<f32> = cases
        .iter()
        .map(|c| c["value"].as_f64().unwrap() as f32)
        .collect();
    let want: Vec<i32> = cases
        .iter()
        .map(|c| c["bin"].as_i64().unwrap() as i32)
        .collect();
    assert!(values.len() > 700, "every edge and its neighbours");
    assert_eq!(discretize_state(&values), want);
}

#[test]
fn a_cut_prompt_says_so() {
    let tok = load("test.model");
    let long = "pick up the red cup and put it in the basket ".repeat(20);
    let p = encode_prompt(&tok, PromptFormat::Text, &long, None, 200).unwrap();
    assert_eq!(p.ids.len(), 200);
    let n = p.truncated_from.expect("cut");
    assert!(n > 200);
    let warning = p.warning().unwrap();
    assert!(
        warning.contains(&format!("({n})")) && warning.contains("(200)"),
        "{warning}"
    );

    let short = encode_prompt(&tok, PromptFormat::Text, "pick", None, 200).unwrap();
    assert_eq!(short.truncated_from, None);
    assert_eq!(short.warning(), None);
    assert_eq!(short.ids[0], tok.bos());

    // Exactly max_len: not cut, no warning (openpi warns only when longer).
    let exact = encode_prompt(&tok, PromptFormat::Text, &long, None, n).unwrap();
    assert_eq!((exact.ids.len(), exact.truncated_from), (n, None));
}

#[test]
fn prompt_input_errors() {
    let tok = load("test.model");
    let e = encode_prompt(&tok, PromptFormat::Pi05State, "pick", None, 200).unwrap_err();
    assert!(
        matches!(&e, EngineError::Input(m) if m.contains("state")),
        "{e}"
    );
    let e = encode_prompt(
        &tok,
        PromptFormat::Pi05State,
        "pick",
        Some(&[0.1, f32::NAN]),
        200,
    )
    .unwrap_err();
    assert!(
        matches!(&e, EngineError::Input(m) if m.contains("state[1]")),
        "{e}"
    );
    let e = encode_prompt(&tok, PromptFormat::Text, "pick", None, 0).unwrap_err();
    assert!(matches!(e, EngineError::Input(_)), "{e}");
    assert_eq!(
        encode_prompt(&tok, PromptFormat::Text, "pick", Some(&[0.5]), 200).unwrap(),
        encode_prompt(&tok, PromptFormat::Text, "pick", None, 200).unwrap(),
        "the text format does not read the state"
    );
}

fn expect_bad_file(name: &str, bytes: &[u8]) {
    let dir = std::env::temp_dir().join(format!("d2vla-tok-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    let e = Tokenizer::load(&path).expect_err(name);
    let msg = e.to_string();
    assert!(
        matches!(e, EngineError::Config(_)) && msg.contains(&path.display().to_string()),
        "{name}: {msg}"
    );
    assert!(msg.contains("SentencePiece"), "{name}: {msg}");
    assert!(Tokenizer::from_bytes(bytes).is_err(), "{name} as bytes");
}

#[test]
fn files_that_are_not_sentencepiece_models_are_refused() {
    expect_bad_file("empty.model", b"");
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let random: Vec<u8> = (0..4096)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        })
        .collect();
    expect_bad_file("random.model", &random);
    let good = std::fs::read(fixtures().join("test.model")).unwrap();
    expect_bad_file("truncated.model", &good[..good.len() / 2]);
    expect_bad_file(
        "ids.json",
        &std::fs::read(fixtures().join("ids.json")).unwrap()[..4096],
    );
    expect_bad_file("text.model", b"pick up the red cup\n");

    let missing = fixtures().join("no-such.model");
    let e = Tokenizer::load(&missing).unwrap_err();
    assert!(matches!(e, EngineError::Io { .. }), "{e}");
}

#[test]
fn vocabulary_check() {
    let tok = load("test.model");
    assert_eq!(tok.vocab_size(), 300);
    tok.check_vocab(300).expect("fits the tiny checkpoint");
    tok.check_vocab(257_152).expect("fits PaliGemma's");
    let e = tok.check_vocab(299).unwrap_err();
    assert!(
        matches!(&e, EngineError::Config(m) if m.contains("300") && m.contains("299")),
        "{e}"
    );
}

// ------------------------------------------------------------------ CLI

fn d2vla(args: &[&std::ffi::OsStr]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_d2vla"))
        .args(args)
        .output()
        .expect("run d2vla")
}

fn os(args: &[&str]) -> Vec<std::ffi::OsString> {
    args.iter().map(|a| a.into()).collect()
}

fn run(args: &[&str]) -> std::process::Output {
    let a = os(args);
    d2vla(&a.iter().map(|s| s.as_os_str()).collect::<Vec<_>>())
}

fn stdout_ids(out: &std::process::Output) -> Vec<u32> {
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    ids_of(&serde_json::from_str(text.trim()).expect("a JSON array on stdout"))
}

#[test]
fn cli_tokenize_prints_the_ids() {
    let model = fixtures().join("test.model");
    let model = model.to_str().unwrap();
    let tok = load("test.model");
    let ids = |p: Prompt| p.ids;

    let out = run(&["tokenize", "--tokenizer", model, "pick up the red cup"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want = encode_prompt(&tok, PromptFormat::Text, "pick up the red cup", None, 200).unwrap();
    assert_eq!(stdout_ids(&out), ids(want));
    assert!(
        out.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let out = run(&[
        "tokenize",
        "--tokenizer",
        model,
        "--format",
        "pi05-state",
        "--state=-0.5,0.2,-1.5,1",
        "open the drawer",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let state = [-0.5, 0.2, -1.5, 1.0];
    let want = encode_prompt(
        &tok,
        PromptFormat::Pi05State,
        "open the drawer",
        Some(&state),
        200,
    )
    .unwrap();
    assert_eq!(stdout_ids(&out), ids(want));

    let out = run(&[
        "tokenize",
        "--tokenizer",
        model,
        "--max-len",
        "5",
        "pick up the red cup",
    ]);
    assert!(out.status.success());
    assert_eq!(stdout_ids(&out).len(), 5);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("exceeds max length (5)"), "{err}");
}

#[test]
fn cli_tokenize_refuses_bad_input() {
    let model = fixtures().join("test.model");
    let model = model.to_str().unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let bad = std::ffi::OsStr::from_bytes(b"pick \xff up");
        let args = os(&["tokenize", "--tokenizer", model]);
        let mut a: Vec<&std::ffi::OsStr> = args.iter().map(|s| s.as_os_str()).collect();
        a.push(bad);
        let out = d2vla(&a);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("UTF-8"), "{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    for (args, needle) in [
        (vec!["--format", "pi05-state", "pick"], "state"),
        (vec!["--format", "pi05-state", "--state=0.1,x", "pick"], "x"),
        (vec!["--format", "tokens", "pick"], "tokens"),
        (vec!["--max-len", "0", "pick"], "max length"),
    ] {
        let mut all = vec!["tokenize", "--tokenizer", model];
        all.extend(args);
        let out = run(&all);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "{all:?}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
    let json = fixtures().join("ids.json");
    let out = run(&["tokenize", "--tokenizer", json.to_str().unwrap(), "pick"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("ids.json"), "{err}");
}
