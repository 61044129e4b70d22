//! openpi's prompts, as `src/openpi/models/tokenizer.py`
//! (`PaligemmaTokenizer.tokenize`) builds them: the text cleaned, BOS, then
//! either the text format (π0, `pi05_libero`: `encode(text) + encode("\n")`)
//! or π0.5's discrete-state format (`"Task: {text}, State: {bins};\nAction: "`,
//! the normalized state cut into 256 bins), cut to the checkpoint's
//! instruction slots. Which format a checkpoint wants is the caller's choice.

use std::fmt;
use std::str::FromStr;

use crate::error::{EngineError, Result};
use crate::tokenizer::Tokenizer;

/// How a prompt is laid out in the instruction slots.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PromptFormat {
    /// `[BOS] encode(text) encode("\n")`: π0, `pi05_libero`, D²-VLA checkpoints.
    Text,
    /// `[BOS] encode("Task: {text}, State: {bins};\nAction: ")`: π0.5 with
    /// `discrete_state_input` (pi05_droid, pi05_aloha, pi05_base).
    Pi05State,
}

impl PromptFormat {
    /// The name `FromStr` takes and `Display` writes.
    pub fn name(self) -> &'static str {
        match self {
            PromptFormat::Text => "text",
            PromptFormat::Pi05State => "pi05-state",
        }
    }
}

impl fmt::Display for PromptFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for PromptFormat {
    type Err = EngineError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "text" => Ok(PromptFormat::Text),
            "pi05-state" => Ok(PromptFormat::Pi05State),
            _ => Err(EngineError::Input(format!(
                "unknown prompt format '{s}' (text, pi05-state)"
            ))),
        }
    }
}

/// Python's `str.isspace`, what `str.strip()` removes: Unicode's White_Space
/// (Rust's `char::is_whitespace`) and the four separators U+001C..U+001F,
/// which Python counts (bidirectional class B/S) and Rust does not.
fn is_python_space(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

/// openpi's cleaning: `prompt.strip().replace("_", " ").replace("\n", " ")`
/// (stripped first: a trailing `_` becomes a trailing space).
pub fn clean(text: &str) -> String {
    text.trim_matches(is_python_space)
        .chars()
        .map(|c| if c == '_' || c == '\n' { ' ' } else { c })
        .collect()
}

/// Bins of the discrete state.
pub const STATE_BINS: usize = 256;

/// The bin edges `np.linspace(-1, 1, 257)[:-1]`: −1 + i/128, each exact in
/// f64 (and f32), as numpy computes them (`arange · step + start`, step 2/256).
fn state_edges() -> [f64; STATE_BINS] {
    std::array::from_fn(|i| i as f64 * (2.0 / STATE_BINS as f64) - 1.0)
}

/// `np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1` on an f32 state:
/// the number of edges at or below the value, minus one. numpy compares the
/// f32 value widened to f64 with the f64 edges, exactly as done here: a value
/// below −1 gives −1, one at or above 1 − 2/256 gives 255, an exact edge
/// −1 + i/128 gives i. NaN gives 255 as numpy's (NaN sorts last);
/// [`encode_prompt`] refuses non-finite states before they get here.
pub fn discretize_state(state: &[f32]) -> Vec<i32> {
    let edges = state_edges();
    state
        .iter()
        .map(|&v| {
            let v = f64::from(v);
            let at_or_below = if v.is_nan() {
                STATE_BINS
            } else {
                edges.partition_point(|&e| e <= v)
            };
            at_or_below as i32 - 1
        })
        .collect()
}

/// The prompt's token ids, BOS first, at most `max_len` of them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Prompt {
    pub ids: Vec<u32>,
    /// The length before it was cut to `max_len` (`ids.len()`), when it was:
    /// the caller shows [`Prompt::warning`].
    pub truncated_from: Option<usize>,
}

impl Prompt {
    /// openpi's warning for a cut prompt, `None` when nothing was cut.
    pub fn warning(&self) -> Option<String> {
        self.truncated_from.map(|n| {
            format!(
                "prompt: token length ({n}) exceeds max length ({}), truncating",
                self.ids.len()
            )
        })
    }

    /// What openpi's tokenizer returns: the ids padded with 0 to `max_len`,
    /// and the mask (true on the prompt's ids, false on the padding).
    pub fn padded(&self, max_len: usize) -> (Vec<u32>, Vec<bool>) {
        let n = self.ids.len().min(max_len);
        let mut ids = self.ids[..n].to_vec();
        ids.resize(max_len, 0);
        let mut mask = vec![true; n];
        mask.resize(max_len, false);
        (ids, mask)
    }
}

/// The π0.5 state prompt's text: `"Task: {cleaned}, State: {b0 b1 …};\nAction: "`.
pub fn pi05_state_text(cleaned: &str, state: &[f32]) -> String {
    let bins: Vec<String> = discretize_state(state).iter().map(i32::to_string).collect();
    format!("Task: {cleaned}, State: {};\nAction: ", bins.join(" "))
}

/// Tokenizes `text` as openpi does for `format`, cut to `max_len` (the
/// checkpoint's instruction slots: π0.5 200, π0 48). `state` is the
/// normalized state before padding; the `pi05-state` format needs it, the
/// text format does not read it (π0 feeds the state to the action expert).
pub fn encode_prompt(
    tok: &Tokenizer,
    format: PromptFormat,
    text: &str,
    state: Option<&[f32]>,
    max_len: usize,
) -> Result<Prompt> {
    if max_len == 0 {
        return Err(EngineError::Input(
            "prompt: max length must be at least 1 (the BOS token)".into(),
        ));
    }
    let cleaned = clean(text);
    let mut ids = vec![tok.bos()];
    match format {
        PromptFormat::Text => {
            ids.extend(tok.encode(&cleaned));
            ids.extend(tok.encode("\n"));
        }
        PromptFormat::Pi05State => {
            let state = state.ok_or_else(|| {
                EngineError::Input(
                    "prompt: the pi05-state format needs the normalized state".into(),
                )
            })?;
            if let Some(i) = state.iter().position(|v| !v.is_finite()) {
                return Err(EngineError::Input(format!(
                    "prompt: state[{i}] is {}, not a finite number",
                    state[i]
                )));
            }
            ids.extend(tok.encode(&pi05_state_text(&cleaned, state)));
        }
    }
    let truncated_from = (ids.len() > max_len).then_some(ids.len());
    ids.truncate(max_len);
    Ok(Prompt {
        ids,
        truncated_from,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleans_as_python() {
        assert_eq!(clean("  Put_the_bowl\nin  "), "Put the bowl in");
        assert_eq!(clean("pick_"), "pick ");
        assert_eq!(clean("\u{1c}\u{3000} x \u{a0}\u{1f}"), "x");
        assert_eq!(clean("\u{200b}x"), "\u{200b}x");
    }

    #[test]
    fn bins_at_the_edges() {
        let edge = |i: i32| (i as f32) / 128.0 - 1.0;
        assert_eq!(
            discretize_state(&[-1.5, -1.0, edge(1), 0.0, 0.9921875, 0.9999, 1.0, 2.0]),
            [-1, 0, 1, 128, 255, 255, 255, 255]
        );
        let below = f32::from_bits(edge(200).to_bits() - 1);
        assert_eq!(discretize_state(&[below, edge(200)]), [199, 200]);
        assert_eq!(discretize_state(&[f32::NAN]), [255]);
    }

    #[test]
    fn formats_parse_and_print() {
        for f in [PromptFormat::Text, PromptFormat::Pi05State] {
            assert_eq!(f.to_string().parse::<PromptFormat>().unwrap(), f);
        }
        assert!("pi05".parse::<PromptFormat>().is_err());
    }
}
