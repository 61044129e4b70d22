//! The checkpoint's SentencePiece tokenizer (PaliGemma's
//! `paligemma_tokenizer.model`: 257,152 pieces, BPE with byte fallback),
//! loaded from a file the user gives: never a download (openpi downloads it at
//! run time, and that download failing has hurt its users).
//!
//! The ids must be those of Python's `sentencepiece`, which openpi uses, to the
//! last tie between equal scores; so this wraps SentencePiece's own C++ library
//! (the `sentencepiece` crate) rather than a reimplementation: the pure-Rust
//! crates tried differed on the fixtures (tests/engine/tokenizer.rs, the report of
//! issue 11).

use std::path::Path;

use sentencepiece::SentencePieceProcessor;

use crate::error::{EngineError, Result};

/// A loaded SentencePiece model.
pub struct Tokenizer {
    spp: SentencePieceProcessor,
    bos: u32,
    vocab_size: usize,
    /// Where it came from, for messages.
    source: String,
}

impl std::fmt::Debug for Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokenizer")
            .field("source", &self.source)
            .field("vocab_size", &self.vocab_size)
            .field("bos", &self.bos)
            .finish()
    }
}

impl Tokenizer {
    /// Loads a SentencePiece `.model` file. A file that cannot be read is an
    /// I/O error; one that is not a SentencePiece model a config error naming
    /// the file.
    pub fn load(path: &Path) -> Result<Tokenizer> {
        let bytes = std::fs::read(path).map_err(|source| EngineError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&bytes, path.display().to_string())
    }

    /// A SentencePiece model from the bytes of a `.model` file.
    pub fn from_bytes(bytes: &[u8]) -> Result<Tokenizer> {
        Self::parse(bytes, "<bytes>".to_string())
    }

    fn parse(bytes: &[u8], source: String) -> Result<Tokenizer> {
        let bad = |detail: String| {
            EngineError::Config(format!(
                "tokenizer {source}: not a SentencePiece model ({detail})"
            ))
        };
        // An empty protobuf message parses as a model with no pieces; refuse
        // it here with the rest.
        if bytes.is_empty() {
            return Err(bad("the file is empty".into()));
        }
        let spp = SentencePieceProcessor::from_serialized_proto(bytes)
            .map_err(|e| bad(format!("SentencePiece's loader refused it: {e}")))?;
        let vocab_size = spp.len();
        if vocab_size == 0 {
            return Err(bad("it has no pieces".into()));
        }
        let bos = spp.bos_id().ok_or_else(|| {
            EngineError::Config(format!(
                "tokenizer {source}: the model has no BOS piece, and openpi's prompts start with one"
            ))
        })?;
        Ok(Tokenizer {
            spp,
            bos,
            vocab_size,
            source,
        })
    }

    /// The ids of `text`, as Python's `sentencepiece` `encode(text)` gives
    /// them: no BOS, no EOS.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        // SentencePiece takes the text with its length (NULs included) and
        // fails only on a model it could not initialize, which `parse` refused.
        match self.spp.encode(text) {
            Ok(pieces) => pieces.into_iter().map(|p| p.id).collect(),
            Err(_) => Vec::new(),
        }
    }

    /// The BOS id (PaliGemma's: 2).
    pub fn bos(&self) -> u32 {
        self.bos
    }

    /// Pieces in the model: every id it gives is below this.
    pub fn vocab_size(&self) -> usize {
        self.vocab_size
    }

    /// Where the tokenizer came from (the file, or `<bytes>`).
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Refuses a tokenizer whose ids can reach past the checkpoint's
    /// embedding table of `checkpoint_vocab` rows.
    pub fn check_vocab(&self, checkpoint_vocab: usize) -> Result<()> {
        if self.vocab_size > checkpoint_vocab {
            return Err(EngineError::Config(format!(
                "tokenizer {}: {} pieces, but the checkpoint's vocabulary has {checkpoint_vocab}: \
                 its ids would index past the embedding table (a tokenizer of another model?)",
                self.source, self.vocab_size
            )));
        }
        Ok(())
    }
}
