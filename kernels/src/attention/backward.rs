//! The attention's input gradient (shader `attention_backward.wgsl`, after
//! `attention_common.wgsl`): for the forward [`super::attention`] over a
//! read view and the own tokens, [`attention_backward`] computes the
//! gradients of the own tokens' pre-RoPE queries, keys and values from the
//! output's gradient, the view's keys and values fixed — real-time
//! chunking's vector–Jacobian product through the action expert (SPEC §10),
//! where the view is the prefix and only the suffix depends on the actions.
//! It reads the forward's own inputs ([`AttentionArgs`], with `out` and
//! `lse` as the forward wrote them).
//!
//! One dispatch of 8-invocation workgroups, portable (no workgroup memory,
//! no subgroups, no f16): `dQ` in blocks of one KV head's group rows (so a
//! workgroup's key loads coincide), then one invocation per own token and KV
//! head for `dK`, `dV`. `dQ` has three versions ([`DqVersion`]): `Lane`, 8
//! rows a lane in the forward's one-softmax-per-lane layout, for head dims
//! up to [`super::LANE_MAX_HEAD_DIM`]; `SgLane`, the same with each key
//! loaded once and broadcast (8-lane subgroups); and `Row`, a row a lane,
//! for any.

use super::shaders::ATTENTION_CONSTS;
use super::AttentionArgs;
use crate::dispatch::{dispatch, grid_1d, Dispatch};
use crate::error::{Error, Result};
use crate::gpu::Binding;
use crate::shader::{common, Shader};
use crate::tensor::{DType, Tensor};
use crate::wgsl;
use crate::Kernels;

/// Invocations per workgroup (the shader's `@workgroup_size`).
const WG: usize = 8;

/// How [`attention_backward`] computes `dQ`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DqVersion {
    /// 8 rows a lane, 64 a workgroup, every lane loading every key
    /// (`attention_backward_lane.wgsl`, `attention_backward_lane_keys.wgsl`);
    /// head dims up to [`super::LANE_MAX_HEAD_DIM`].
    Lane,
    /// `Lane` with each key loaded by one lane of a tile of 8 and broadcast
    /// (`attention_backward_sg_lane.wgsl`): 8-lane subgroups.
    SgLane,
    /// One row a lane (`attention_backward_row.wgsl`); any head dim.
    Row,
}

impl DqVersion {
    /// The version [`attention_backward`] runs at head dim `dh` on `gpu`:
    /// `SgLane` where subgroups have 8 lanes, else `Lane`, up to
    /// [`super::LANE_MAX_HEAD_DIM`]; `Row` above.
    pub fn choose(gpu: &crate::gpu::Gpu, dh: usize) -> DqVersion {
        match (
            dh <= super::LANE_MAX_HEAD_DIM,
            gpu.subgroup_size() == Some(8),
        ) {
            (true, true) => DqVersion::SgLane,
            (true, false) => DqVersion::Lane,
            (false, _) => DqVersion::Row,
        }
    }
}

/// The gradients [`attention_backward`] reads and writes.
pub struct AttentionGrads<'a> {
    /// `dO` `[nq, nh, dh]`.
    pub dout: &'a Tensor,
    /// `dQ` `[nq, nh, dh]` (written), pre-RoPE.
    pub dq: &'a Tensor,
    /// `dK` of the own tokens, `[nq, nkv, dh]` (written), pre-RoPE.
    pub dk: &'a Tensor,
    /// `dV` of the own tokens, `[nq, nkv, dh]` (written).
    pub dv: &'a Tensor,
}

fn check(what: &str, t: &Tensor, shape: &[usize]) -> Result<()> {
    if t.dtype() != DType::F32 || t.shape() != shape {
        return Err(Error::shape(
            "attention_backward",
            format!(
                "{what} must be f32 {shape:?}, got {} {:?}",
                t.dtype(),
                t.shape()
            ),
        ));
    }
    Ok(())
}

/// `dQ`, `dK`, `dV` of the own tokens from `dO`, in one dispatch (`dQ`'s
/// workgroups, then `dK`'s and `dV`'s), `dQ` by the version for the head
/// dim and adapter ([`DqVersion::choose`]).
pub fn attention_backward(
    k: &Kernels,
    a: &AttentionArgs<'_>,
    g: &AttentionGrads<'_>,
) -> Result<Vec<Dispatch>> {
    attention_backward_with(k, a, g, DqVersion::choose(k.gpu(), a.head_dim))
}

/// [`attention_backward`] with `dQ` by `version` (an error where it does not
/// take the head dim).
pub fn attention_backward_with(
    k: &Kernels,
    a: &AttentionArgs<'_>,
    g: &AttentionGrads<'_>,
    version: DqVersion,
) -> Result<Vec<Dispatch>> {
    const OP: &str = "attention_backward";
    if version != DqVersion::Row && a.head_dim > super::LANE_MAX_HEAD_DIM {
        return Err(Error::Invalid {
            op: OP,
            detail: format!(
                "the {version:?} version of dQ takes head dims up to {}, got {}",
                super::LANE_MAX_HEAD_DIM,
                a.head_dim
            ),
        });
    }
    if version == DqVersion::SgLane && k.gpu().subgroup_size() != Some(8) {
        return Err(Error::Invalid {
            op: OP,
            detail: "the SgLane version of dQ needs subgroups of exactly 8 lanes".into(),
        });
    }
    let (params, slots) = a.validate()?;
    let n = k.gpu().limits().max_storage_buffers_per_shader_stage;
    if n < 13 {
        return Err(Error::Invalid {
            op: OP,
            detail: format!("needs 13 storage buffers per shader stage, the device allows {n}"),
        });
    }
    let (nq, nh, nkv, dh) = (a.nq(), a.heads, a.kv_heads, a.head_dim);
    check("dout", g.dout, &[nq, nh, dh])?;
    check("dq", g.dq, &[nq, nh, dh])?;
    check("dk", g.dk, &[nq, nkv, dh])?;
    check("dv", g.dv, &[nq, nkv, dh])?;
    let outs = [g.dq.buffer("dq")?, g.dk.buffer("dk")?, g.dv.buffer("dv")?];
    let inputs = [
        a.q.buffer("q")?,
        a.own.buffer("own K/V")?,
        g.dout.buffer("dout")?,
        a.out.buffer("out")?,
    ];
    let aliased = outs
        .iter()
        .enumerate()
        .any(|(i, &o)| outs[..i].contains(&o) || inputs.contains(&o));
    if aliased {
        return Err(Error::Invalid {
            op: OP,
            detail: "dq, dk and dv must be tensors of their own".into(),
        });
    }
    let slot_buf = slots.buffer(k.dummy.buffer("dummy")?)?;
    let mut buffers = a.bindings(a.out.buffer("attention out")?, slot_buf)?;
    buffers.push(g.dout.buffer("dout")?);
    buffers.extend(outs);
    use Binding::{Read, ReadWrite, Uniform};
    let layout = [
        Uniform, Read, Read, Read, Read, Read, Read, Read, Read, Read, Read, Read, ReadWrite,
        ReadWrite, ReadWrite,
    ];
    let (shader, constant, rows) = match version {
        DqVersion::Lane => (&ATTENTION_BACKWARD_LANE, ("HC", (dh / 8) as f64), 8 * WG),
        DqVersion::SgLane => (&ATTENTION_BACKWARD_SG_LANE, ("HC", (dh / 8) as f64), 8 * WG),
        DqVersion::Row => (&ATTENTION_BACKWARD_ROW, ("DQ_DH", dh as f64), WG),
    };
    let constants = [slots.constant(), constant];
    let pipeline = k.pipeline_with_layout(shader, "attention_backward", &constants, &layout)?;
    let groups = (nq * (nh / nkv)).div_ceil(rows) * nkv + (nq * nkv).div_ceil(WG);
    let groups = u32::try_from(groups)
        .map_err(|_| Error::shape(OP, format!("{groups} workgroups do not fit in u32")))?;
    Ok(vec![dispatch(
        k.gpu(),
        OP,
        pipeline,
        Some(&params),
        &buffers,
        grid_1d(k.gpu(), groups),
    )?])
}

/// [`DqVersion::Lane`]'s module.
pub const ATTENTION_BACKWARD_LANE: Shader = Shader {
    name: "attention_backward_lane",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_core.wgsl"),
        wgsl!("attention/attention_lane_rows.wgsl"),
        wgsl!("attention/attention_backward.wgsl"),
        wgsl!("attention/attention_backward_lane.wgsl"),
        wgsl!("attention/attention_backward_lane_keys.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};

/// [`DqVersion::SgLane`]'s module.
pub const ATTENTION_BACKWARD_SG_LANE: Shader = Shader {
    name: "attention_backward_sg_lane",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        common::LANE,
        common::LANE_SOFTMAX,
        wgsl!("attention/attention_lane_key.wgsl"),
        wgsl!("attention/attention_lane_core.wgsl"),
        wgsl!("attention/attention_lane_bcast.wgsl"),
        wgsl!("attention/attention_lane_rows.wgsl"),
        wgsl!("attention/attention_backward.wgsl"),
        wgsl!("attention/attention_backward_lane.wgsl"),
        wgsl!("attention/attention_backward_sg_lane.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: true,
    consts: ATTENTION_CONSTS,
};

/// [`DqVersion::Row`]'s module.
pub const ATTENTION_BACKWARD_ROW: Shader = Shader {
    name: "attention_backward_row",
    files: &[
        wgsl!("attention/attention_common.wgsl"),
        wgsl!("attention/attention_backward.wgsl"),
        wgsl!("attention/attention_backward_row.wgsl"),
        common::SLOT,
    ],
    needs_subgroups: false,
    consts: ATTENTION_CONSTS,
};

/// The backward modules of this family (for the translation and uniform tests).
pub const BACKWARD_SHADERS: &[&Shader] = &[
    &ATTENTION_BACKWARD_LANE,
    &ATTENTION_BACKWARD_SG_LANE,
    &ATTENTION_BACKWARD_ROW,
];

/// The CPU reference in f64 of [`attention_backward`]: `(dQ, dK, dV)`
/// (pre-RoPE) of [`super::reference`]'s attention for its inputs and `dO`
/// `[nq, nh, dh]`; own tokens only (the view's keys are constants).
#[cfg(any(test, feature = "reference"))]
pub fn attention_backward_reference(
    r: &super::RefInputs<'_>,
    dout: &[f32],
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (nh, nkv, dh) = (r.heads, r.kv_heads, r.head_dim);
    let nq = r.own_valid.len();
    let group = nh / nkv;
    let n_view = r.view.len();
    let ranks = super::own_ranks(r.own_valid);
    let rope = |x: &[f32], pos: usize, inv: bool| -> Vec<f64> {
        let x: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        rope64(&x, pos, r.theta, inv)
    };
    // Roped keys and raw values: view entries, then own tokens (None: invalid).
    let mut keys: Vec<Option<RefKey>> = Vec::new();
    for (i, &(slot, tok)) in r.view.iter().enumerate() {
        let b = (slot * r.positions + tok) * nkv * dh;
        let roped: Vec<f64> = (0..nkv)
            .flat_map(|g| rope(&r.ring_k[b + g * dh..b + (g + 1) * dh], i, false))
            .collect();
        let values = r.ring_v[b..b + nkv * dh]
            .iter()
            .map(|&v| v as f64)
            .collect();
        keys.push(Some(RefKey {
            k: roped,
            v: values,
            own: false,
            idx: i,
        }));
    }
    for (j, &rank) in ranks.iter().enumerate() {
        keys.push((rank != super::INVALID).then(|| {
            let b = j * nkv * dh;
            let pos = n_view + rank as usize;
            RefKey {
                k: (0..nkv)
                    .flat_map(|g| rope(&r.own_k[b + g * dh..b + (g + 1) * dh], pos, false))
                    .collect(),
                v: r.own_v[b..b + nkv * dh].iter().map(|&v| v as f64).collect(),
                own: true,
                idx: j,
            }
        }));
    }
    let scale = 1.0 / (dh as f64).sqrt();
    let (mut dq, mut dk, mut dv) = (
        vec![0.0; nq * nh * dh],
        vec![0.0; nq * nkv * dh],
        vec![0.0; nq * nkv * dh],
    );
    for qi in (0..nq).filter(|&i| ranks[i] != super::INVALID) {
        let qpos = n_view + ranks[qi] as usize;
        for h in 0..nh {
            let g = h / group;
            let row = (qi * nh + h) * dh;
            let qr = rope(&r.q[row..row + dh], qpos, false);
            let d_o: Vec<f64> = dout[row..row + dh].iter().map(|&v| v as f64).collect();
            let seen: Vec<&RefKey> = keys
                .iter()
                .flatten()
                .filter(|k| !(k.own && r.state_first && qi == 0 && k.idx != 0))
                .collect();
            let s: Vec<f64> = seen
                .iter()
                .map(|k| (0..dh).map(|d| qr[d] * k.k[g * dh + d]).sum::<f64>() * scale)
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let l: f64 = s.iter().map(|x| (x - m).exp()).sum();
            let p: Vec<f64> = s.iter().map(|x| (x - m).exp() / l).collect();
            let dp: Vec<f64> = seen
                .iter()
                .map(|k| (0..dh).map(|d| d_o[d] * k.v[g * dh + d]).sum())
                .collect();
            let delta: f64 = p.iter().zip(&dp).map(|(a, b)| a * b).sum();
            let mut gq = vec![0.0; dh];
            for (t, key) in seen.iter().enumerate() {
                let ds = p[t] * (dp[t] - delta) * scale;
                for (gd, kd) in gq.iter_mut().zip(&key.k[g * dh..(g + 1) * dh]) {
                    *gd += ds * kd;
                }
                if key.own {
                    let b = (key.idx * nkv + g) * dh;
                    let kpos = n_view + ranks[key.idx] as usize;
                    let scaled: Vec<f64> = qr.iter().map(|v| v * ds).collect();
                    let back = rope64(&scaled, kpos, r.theta, true);
                    for d in 0..dh {
                        dk[b + d] += back[d];
                        dv[b + d] += p[t] * d_o[d];
                    }
                }
            }
            let back = rope64(&gq, qpos, r.theta, true);
            dq[row..row + dh].copy_from_slice(&back);
        }
    }
    (dq, dk, dv)
}

/// A key of the reference: roped K and raw V of every KV head, whether it is
/// an own token, and its index (view entry or own token).
#[cfg(any(test, feature = "reference"))]
struct RefKey {
    k: Vec<f64>,
    v: Vec<f64>,
    own: bool,
    idx: usize,
}

/// RoPE (or its inverse) of one head vector in f64, rotate-half layout.
#[cfg(any(test, feature = "reference"))]
fn rope64(x: &[f64], pos: usize, theta: f64, inverse: bool) -> Vec<f64> {
    let dh = x.len();
    let half = dh / 2;
    let mut out = vec![0.0; dh];
    for i in 0..half {
        let a = pos as f64 * theta.powf(-2.0 * i as f64 / dh as f64);
        let (s, c) = a.sin_cos();
        let s = if inverse { -s } else { s };
        out[i] = x[i] * c - x[i + half] * s;
        out[i + half] = x[i + half] * c + x[i] * s;
    }
    out
}
