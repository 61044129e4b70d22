//! `d2vla tokenize`: a prompt through the checkpoint's tokenizer, as openpi
//! builds it (engine::prompt), printed as a JSON array of ids; a warning on
//! stderr when it was cut to the instruction slots.

use std::ffi::OsString;
use std::path::PathBuf;

use d2vla::engine::prompt::{encode_prompt, PromptFormat};
use d2vla::engine::Tokenizer;

use crate::cli::failure::{fail, Res};

// No doc comment: the subcommand's help is the `Tokenize` variant's, in main.rs.
#[derive(clap::Args)]
pub struct Args {
    /// The SentencePiece model file (PaliGemma's paligemma_tokenizer.model).
    #[arg(long)]
    pub tokenizer: PathBuf,
    /// Prompt format.
    #[arg(long, default_value = "text", value_parser = clap::builder::PossibleValuesParser::new(["text", "pi05-state"]))]
    pub format: String,
    /// The normalized state, comma-separated (negatives allowed: --state=-0.5,0.2); pi05-state needs it.
    #[arg(long, allow_hyphen_values = true)]
    pub state: Option<String>,
    /// The checkpoint's instruction slots (π0.5: 200, π0: 48).
    #[arg(long, default_value_t = 200)]
    pub max_len: usize,
    /// The prompt text.
    pub text: OsString,
}

/// `"-0.5,0.2"` → `[-0.5, 0.2]`, naming a value that is not a number.
fn parse_state(s: &str) -> Res<Vec<f32>> {
    s.split(',')
        .map(|v| {
            let v = v.trim();
            match v.parse::<f32>() {
                Ok(x) if x.is_finite() => Ok(x),
                _ => fail(format!("--state: '{v}' is not a finite number")),
            }
        })
        .collect()
}

pub fn run(args: &Args) -> Res<()> {
    let Some(text) = args.text.to_str() else {
        return fail(format!(
            "the prompt is not valid UTF-8 text: {}",
            args.text.to_string_lossy()
        ));
    };
    let format: PromptFormat = args.format.parse()?;
    let state = args.state.as_deref().map(parse_state).transpose()?;
    let tok = Tokenizer::load(&args.tokenizer)?;
    let prompt = encode_prompt(&tok, format, text, state.as_deref(), args.max_len)?;
    if let Some(w) = prompt.warning() {
        eprintln!("warning: {w}");
    }
    let ids: Vec<String> = prompt.ids.iter().map(u32::to_string).collect();
    println!("[{}]", ids.join(", "));
    Ok(())
}
