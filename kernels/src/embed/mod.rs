//! Embedding gather with scale (shader `embed.wgsl`):
//! `out[out_row + t] = scale·table[ids[t]]` for the `n` ids, the table
//! `[V, W]` f32 or bf16. Gemma's token embeddings use `scale = sqrt(W)`;
//! image tokens are not scaled (they never come through here).
//!
//! The token table (257152 × 2048 bf16, 1 GiB at `pi05`) exceeds one storage
//! binding, so [`Tensor`] splits it into row parts; [`embed`] returns one
//! dispatch per part, each writing only the tokens whose id lies in its
//! rows. Ids are checked against V on the host ([`check_ids`],
//! [`upload_ids`]); should an unchecked id ≥ V reach the GPU, its row comes
//! out zero and nothing is read out of bounds.

use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::shader::Shader;
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// Lanes per token, striding over its row.
const WG: u32 = 64;

uniform! {
    pub(crate) struct Params {
        n: u32,
        width: u32,
        row_words: u32,
        words: u32,
        row0: u32,
        part_rows: u32,
        vocab: u32,
        out_row0: u32,
        scale: f32,
        first_part: u32,
        _pad: [u32; 2],
    }
}

fn u32_of(op: &'static str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::shape(op, format!("size {v} does not fit in u32")))
}

/// An error naming the first id that is not below `vocab`.
pub fn check_ids(ids: &[u32], vocab: usize) -> Result<()> {
    match ids.iter().position(|&id| id as usize >= vocab) {
        Some(i) => Err(Error::Invalid {
            op: "embedding ids",
            detail: format!(
                "id {} at position {i} is outside the vocabulary of {vocab}",
                ids[i]
            ),
        }),
        None => Ok(()),
    }
}

/// Uploads token ids after [`check_ids`].
pub fn upload_ids(gpu: &Gpu, ids: &[u32], vocab: usize) -> Result<Tensor> {
    check_ids(ids, vocab)?;
    Tensor::from_u32(gpu, &[ids.len()], ids)
}

/// Overwrites an ids tensor from host data after [`check_ids`].
pub fn write_ids(gpu: &Gpu, tensor: &Tensor, ids: &[u32], vocab: usize) -> Result<()> {
    check_ids(ids, vocab)?;
    tensor.write_u32(gpu, ids)
}

/// The ids are u32 `[n]`, the table f32 or bf16 `[V, W]`, out dense f32
/// `[rows, W]` with room for `n` rows from `out_row`, the scale finite:
/// `(n, V, W)`.
fn check(
    ids: &Tensor,
    table: &Tensor,
    scale: f32,
    out: &Tensor,
    out_row: usize,
) -> Result<(usize, usize, usize)> {
    const OP: &str = "embed";
    if ids.dtype() != DType::U32 {
        return Err(Error::DType {
            op: OP,
            expected: "u32 ids".into(),
            found: ids.dtype().to_string(),
        });
    }
    let &[n] = ids.shape() else {
        return Err(Error::shape(
            OP,
            format!("ids must be 1-D, got {:?}", ids.shape()),
        ));
    };
    let &[vocab, width] = table.shape() else {
        return Err(Error::shape(
            OP,
            format!("the table must be [V, W], got {:?}", table.shape()),
        ));
    };
    if table.dtype() == DType::U32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 or bf16 table".into(),
            found: "u32".into(),
        });
    }
    if out.dtype() != DType::F32 {
        return Err(Error::DType {
            op: OP,
            expected: "f32 out".into(),
            found: out.dtype().to_string(),
        });
    }
    let &[out_rows, out_width] = out.shape() else {
        return Err(Error::shape(
            OP,
            format!("out must be [rows, {width}], got {:?}", out.shape()),
        ));
    };
    if out_width != width || out.row_words() != width {
        return Err(Error::shape(
            OP,
            format!("out must be dense [rows, {width}], got {:?}", out.shape()),
        ));
    }
    if out_row.checked_add(n).is_none_or(|end| end > out_rows) {
        return Err(Error::shape(
            OP,
            format!("{n} rows from row {out_row} do not fit in out's {out_rows} rows"),
        ));
    }
    if !scale.is_finite() {
        return Err(Error::Invalid {
            op: OP,
            detail: format!("scale must be finite, got {scale}"),
        });
    }
    Ok((n, vocab, width))
}

/// `out[out_row + t, :] = scale·table[ids[t], :]` for every id; `ids` u32
/// `[n]`, `table` f32 or bf16 `[V, W]` (any row padding, any number of
/// parts), `out` f32 `[rows, W]` with `out_row + n ≤ rows`. One dispatch
/// per part of the table.
pub fn embed(
    k: &Kernels,
    ids: &Tensor,
    table: &Tensor,
    scale: f32,
    out: &Tensor,
    out_row: usize,
) -> Result<Vec<Dispatch>> {
    const OP: &str = "embed";
    let (n, vocab, width) = check(ids, table, scale, out, out_row)?;
    let gpu = k.gpu();
    let (ids_buf, out_buf) = (ids.buffer("embedding ids")?, out.buffer("embedding out")?);
    let words = table.dtype().words(width);
    let bf16 = table.dtype() == DType::BF16;
    let pipeline = k.pipeline(
        &EMBED,
        "embed",
        &[("WG", WG as f64), ("TABLE_BF16", bf16 as u32 as f64)],
    )?;
    let groups = u32_of(OP, n)?;
    table
        .parts()
        .iter()
        .enumerate()
        .map(|(i, part)| {
            let params = Params {
                n: u32_of(OP, n)?,
                width: u32_of(OP, width)?,
                row_words: u32_of(OP, table.row_words())?,
                words: u32_of(OP, words)?,
                row0: u32_of(OP, part.rows.start)?,
                part_rows: u32_of(OP, part.rows.len())?,
                vocab: u32_of(OP, vocab)?,
                out_row0: u32_of(OP, out_row)?,
                scale,
                first_part: (i == 0) as u32,
                _pad: [0; 2],
            };
            dispatch(
                gpu,
                OP,
                pipeline.clone(),
                Some(&params),
                &[ids_buf, &part.buffer, out_buf],
                grid_1d(gpu, groups),
            )
        })
        .collect()
}

// ------------------------------------------------------------- CPU reference

#[cfg(any(test, feature = "reference"))]
mod reference;
#[cfg(any(test, feature = "reference"))]
pub use reference::*;

// The WGSL modules of this family (`shaders/embed/`), and the host constants
// generated into them.

pub const EMBED: Shader = Shader {
    name: "embed",
    files: &[wgsl!("embed/embed.wgsl")],
    needs_subgroups: false,
    consts: &[],
};

/// Every module of this family (for the translation and uniform tests).
pub const SHADERS: &[&Shader] = &[&EMBED];
