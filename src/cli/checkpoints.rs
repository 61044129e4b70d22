//! The checkpoints `demo` and `bench` write once and cache, per preset.

use std::path::{Path, PathBuf};

use d2vla::engine::{init_checkpoint, Checkpoint, ModelConfig, StoreDType};

use super::failure::{fail, Res};

/// The seed of the checkpoints `demo` and `bench` write and cache.
pub const CACHED_SEED: u64 = 0;

/// The storage dtype a preset's checkpoint is written in by default.
pub fn default_dtype(preset: &str) -> StoreDType {
    // pi05 in f32 would be 13 GB; bf16 is what the GPU keeps matmul weights in.
    if preset == "pi05" {
        StoreDType::BF16
    } else {
        StoreDType::F32
    }
}

/// Where `demo` and `bench` cache their checkpoints, in order of preference:
/// `$XDG_CACHE_HOME/d2vla`, `~/.cache/d2vla`, then the temp directory.
fn cache_dirs() -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    let absolute = |v: std::ffi::OsString| Some(PathBuf::from(v)).filter(|p| p.is_absolute());
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME").and_then(absolute) {
        dirs.push(x.join("d2vla"));
    }
    if let Some(h) = std::env::var_os("HOME").and_then(absolute) {
        dirs.push(h.join(".cache").join("d2vla"));
    }
    dirs.push(std::env::temp_dir().join("d2vla"));
    dirs
}

/// The preset's checkpoint of seed [`CACHED_SEED`]: reused from the cache
/// when it opens and holds the preset's config, else written there (the
/// first cache directory that takes it). Says on stderr when it writes.
pub fn cached_checkpoint(preset: &str) -> Res<Checkpoint> {
    let cfg = ModelConfig::preset(preset)?;
    let name = format!("{preset}-seed{CACHED_SEED}.safetensors");
    let mut tried = Vec::new();
    for dir in cache_dirs() {
        let path = dir.join(&name);
        if path.is_file() {
            if let Ok(ckpt) = Checkpoint::open(&path, None) {
                if ckpt.config() == &cfg {
                    return Ok(ckpt);
                }
            }
        }
        if let Err(e) = std::fs::create_dir_all(&dir) {
            tried.push(format!("{}: {e}", dir.display()));
            continue;
        }
        eprintln!(
            "writing the {preset} checkpoint (seed {CACHED_SEED}) to {}",
            path.display()
        );
        match init_checkpoint(&cfg, CACHED_SEED, &path, default_dtype(preset)) {
            Ok(()) => return Ok(Checkpoint::open(&path, None)?),
            Err(e) => tried.push(e.to_string()),
        }
    }
    fail(format!(
        "no cache directory takes the {preset} checkpoint ({}); pass --checkpoint",
        tried.join("; ")
    ))
}

/// Opens `--checkpoint` if given, else the preset's cached one.
pub fn checkpoint_or_cached(path: Option<&Path>, preset: &str) -> Res<Checkpoint> {
    match path {
        Some(p) => Ok(Checkpoint::open(p, None)?),
        None => cached_checkpoint(preset),
    }
}
