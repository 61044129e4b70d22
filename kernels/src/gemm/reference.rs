//! CPU references of the gemm family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

pub fn gelu_tanh(v: f64) -> f64 {
    let c = (2.0 / std::f64::consts::PI).sqrt();
    0.5 * v * (1.0 + (c * (v + 0.044715 * v * v * v)).tanh())
}

pub fn silu(v: f64) -> f64 {
    v / (1.0 + (-v).exp())
}

/// The epilogue as the reference applies it; the gate is a plain slice.
#[derive(Clone, Copy, Debug)]
pub enum RefEpilogue<'a> {
    None,
    GeluTanh,
    Silu,
    Residual,
    GatedResidual {
        gate: &'a [f32],
        offset: usize,
        row_stride: usize,
    },
    GeGlu,
    /// Row 0 is `row[offset + j]`; the others `a`.
    FirstRowFrom {
        row: &'a [f32],
        offset: usize,
    },
}

/// `a[m][n] = Σ_k X[m][k]·W[n][k] + bias[n]` in f64.
fn pre_activation(x: &[f32], w: &[f32], bias: Option<&[f32]>, k: usize, m: usize, n: usize) -> f64 {
    let xr = &x[m * k..(m + 1) * k];
    let wr = &w[n * k..(n + 1) * k];
    let s: f64 = xr.iter().zip(wr).map(|(&a, &b)| a as f64 * b as f64).sum();
    s + bias.map_or(0.0, |b| b[n] as f64)
}

/// CPU reference for the output entry (row `m`, output column `j`), given
/// the value `y_old` Y held before (for the residual epilogues).
#[allow(clippy::too_many_arguments)]
pub fn reference_entry(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    k: usize,
    epilogue: RefEpilogue<'_>,
    m: usize,
    j: usize,
    y_old: f32,
) -> f64 {
    apply_epilogue(
        epilogue,
        |n| pre_activation(x, w, bias, k, m, n),
        m,
        j,
        y_old,
    )
}

/// The epilogue applied to the pre-activations `a(n)` of row `m`, for output column `j`.
fn apply_epilogue(
    epilogue: RefEpilogue<'_>,
    a: impl Fn(usize) -> f64,
    m: usize,
    j: usize,
    y_old: f32,
) -> f64 {
    match epilogue {
        RefEpilogue::None => a(j),
        RefEpilogue::GeluTanh => gelu_tanh(a(j)),
        RefEpilogue::Silu => silu(a(j)),
        RefEpilogue::Residual => y_old as f64 + a(j),
        RefEpilogue::GatedResidual {
            gate,
            offset,
            row_stride,
        } => y_old as f64 + gate[offset + m * row_stride + j] as f64 * a(j),
        RefEpilogue::GeGlu => gelu_tanh(a(2 * j)) * a(2 * j + 1),
        RefEpilogue::FirstRowFrom { row, offset } if m == 0 => row[offset + j] as f64,
        RefEpilogue::FirstRowFrom { .. } => a(j),
    }
}

/// CPU reference for the whole GEMM: `y` holds the old Y on entry
/// (`[M, N]`, or `[M, N/2]` for GeGLU) and the result on return.
#[allow(clippy::too_many_arguments)]
pub fn reference(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    m: usize,
    n: usize,
    k: usize,
    epilogue: RefEpilogue<'_>,
    y: &mut [f32],
) {
    reference_with(m, n, epilogue, y, |mi, ni| {
        pre_activation(x, w, bias, k, mi, ni)
    });
}

/// Y from the pre-activations `a(m, n)` through the epilogue.
fn reference_with(
    m: usize,
    n: usize,
    epilogue: RefEpilogue<'_>,
    y: &mut [f32],
    a: impl Fn(usize, usize) -> f64,
) {
    let n_out = if matches!(epilogue, RefEpilogue::GeGlu) {
        n / 2
    } else {
        n
    };
    for mi in 0..m {
        for j in 0..n_out {
            let i = mi * n_out + j;
            y[i] = apply_epilogue(epilogue, |ni| a(mi, ni), mi, j, y[i]) as f32;
        }
    }
}

/// [`RowNorm`] as the reference applies it: the gain from its offset
/// (`[K]`), the bias from its offset (`[N]`).
#[derive(Clone, Copy, Debug)]
pub struct RefNorm<'a> {
    pub gain: &'a [f32],
    pub eps: f32,
    pub bias: Option<&'a [f32]>,
}

/// CPU reference for [`gemm_normed`]: each row normalized in f64
/// (`x·r·(1 + gain)`, as `norm::rms_norm_reference`), then the GEMM in f64.
#[allow(clippy::too_many_arguments)]
pub fn reference_normed(
    x: &[f32],
    norm: RefNorm<'_>,
    w: &[f32],
    m: usize,
    n: usize,
    k: usize,
    epilogue: RefEpilogue<'_>,
    y: &mut [f32],
) {
    let xn: Vec<Vec<f64>> = x
        .chunks(k)
        .take(m)
        .map(|row| {
            let ss: f64 = row.iter().map(|&v| v as f64 * v as f64).sum();
            let r = 1.0 / (ss / k as f64 + norm.eps as f64).sqrt();
            row.iter()
                .zip(norm.gain)
                .map(|(&v, &g)| v as f64 * r * (1.0 + g as f64))
                .collect()
        })
        .collect();
    reference_with(m, n, epilogue, y, |mi, ni| {
        let wr = &w[ni * k..(ni + 1) * k];
        let s: f64 = xn[mi].iter().zip(wr).map(|(a, &b)| a * b as f64).sum();
        s + norm.bias.map_or(0.0, |b| b[ni] as f64)
    });
}
