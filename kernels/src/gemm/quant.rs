//! Quantized GEMM weights (SPEC §11): weight-only, symmetric, group-wise
//! along K. `w[n][k] = q[n][k] · scale[n][⌊k/G⌋]`, `q` in −127..127 (int8)
//! or −8..7 (int4), a group's scale `max|w| / 127` (or `/ 7`).
//!
//! On the host a weight is [`QuantRows`]: one `i8` per value and the
//! scales, rows joined or interleaved like f32 rows (the engine's joined
//! projections). In a file, int8 is I8 `[out, in]` and int4 U8
//! `[out, ⌈in/2⌉]` (the even k in the low nibble, value = nibble − 8), the
//! scales f32 `[out, ⌈in/G⌉]` beside it.
//!
//! On the device ([`DType::Int8`] / [`DType::Int4`]) each row is its
//! values in whole 16-byte loads — 16 int8 or 32 int4 values a load, k in
//! order from the low byte (nibble) of each little-endian word, zero past
//! K — then its scales as f32 words, padded to 16 bytes. A row carries its
//! own scales, so a weight split into parts needs nothing more, and one
//! binding serves both. G is a multiple of the values one load holds, so a
//! load lies in one group and takes one scale.

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::tensor::{DType, Tensor};

/// A quantization scheme of SPEC §11.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Scheme {
    Int8,
    Int4,
}

impl Scheme {
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "int8" => Some(Scheme::Int8),
            "int4" => Some(Scheme::Int4),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Scheme::Int8 => "int8",
            Scheme::Int4 => "int4",
        }
    }

    /// The largest |q| the quantizer writes (127 or 7; a file's int4 may
    /// also hold −8).
    pub fn qmax(self) -> f32 {
        match self {
            Scheme::Int8 => 127.0,
            Scheme::Int4 => 7.0,
        }
    }

    /// The range of q a file may hold.
    pub fn q_range(self) -> (i8, i8) {
        match self {
            Scheme::Int8 => (-127, 127),
            Scheme::Int4 => (-8, 7),
        }
    }

    /// The group size by default: 128 for int8, 32 for int4.
    pub fn default_group(self) -> u32 {
        match self {
            Scheme::Int8 => 128,
            Scheme::Int4 => 32,
        }
    }

    /// Values one 16-byte load of the GEMM holds; a group is a multiple.
    pub fn load_values(self) -> u32 {
        match self {
            Scheme::Int8 => 16,
            Scheme::Int4 => 32,
        }
    }

    /// The device dtype of a weight in this scheme and group.
    pub fn dtype(self, group: u32) -> DType {
        match self {
            Scheme::Int8 => DType::Int8 { group },
            Scheme::Int4 => DType::Int4 { group },
        }
    }

    /// The scheme and group of a quantized dtype.
    pub fn of(dtype: DType) -> Option<(Scheme, u32)> {
        match dtype {
            DType::Int8 { group } => Some((Scheme::Int8, group)),
            DType::Int4 { group } => Some((Scheme::Int4, group)),
            _ => None,
        }
    }

    /// Checks a group size: positive and a multiple of [`Scheme::load_values`].
    pub fn check_group(self, group: u32) -> Result<()> {
        if group == 0 || !group.is_multiple_of(self.load_values()) {
            return Err(Error::Invalid {
                op: "quantize",
                detail: format!(
                    "{} group {group}: must be a positive multiple of {} (the values one load holds)",
                    self.name(),
                    self.load_values()
                ),
            });
        }
        Ok(())
    }

    /// Bytes a row of `k` values takes in a file (I8 `k`, U8 `⌈k/2⌉`).
    pub fn file_row_bytes(self, k: usize) -> usize {
        match self {
            Scheme::Int8 => k,
            Scheme::Int4 => k.div_ceil(2),
        }
    }
}

/// A quantized weight `[rows, k]` on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantRows {
    pub rows: usize,
    pub k: usize,
    pub scheme: Scheme,
    pub group: u32,
    /// `[rows, k]`, one value each.
    pub q: Vec<i8>,
    /// `[rows, ⌈k/G⌉]`.
    pub scales: Vec<f32>,
}

impl QuantRows {
    /// Groups a row: `⌈k/G⌉` (the last may be shorter).
    pub fn groups(&self) -> usize {
        self.k.div_ceil(self.group as usize)
    }

    /// Quantizes f32 rows `[rows, k]`: per group `scale = max|w| / qmax`,
    /// `q = round(w / scale)` (0 where the scale is 0). A value that is not
    /// finite is an error.
    pub fn quantize(
        data: &[f32],
        rows: usize,
        k: usize,
        scheme: Scheme,
        group: u32,
    ) -> Result<Self> {
        scheme.check_group(group)?;
        if data.len() != rows * k {
            return Err(Error::shape(
                "quantize",
                format!(
                    "[{rows}, {k}] holds {} values, got {}",
                    rows * k,
                    data.len()
                ),
            ));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(Error::Invalid {
                op: "quantize",
                detail: format!("value {} at [{}, {}] is not finite", data[i], i / k, i % k),
            });
        }
        let g = group as usize;
        let mut q = vec![0i8; rows * k];
        let mut scales = Vec::with_capacity(rows * k.div_ceil(g));
        for (row, qrow) in data.chunks(k.max(1)).zip(q.chunks_mut(k.max(1))) {
            for (vals, qs) in row.chunks(g).zip(qrow.chunks_mut(g)) {
                let max = vals.iter().fold(0f32, |m, v| m.max(v.abs()));
                let scale = max / scheme.qmax();
                scales.push(scale);
                if scale > 0.0 {
                    for (o, v) in qs.iter_mut().zip(vals) {
                        *o = (v / scale).round().clamp(-scheme.qmax(), scheme.qmax()) as i8;
                    }
                }
            }
        }
        Ok(QuantRows {
            rows,
            k,
            scheme,
            group,
            q,
            scales,
        })
    }

    /// The values the weight stands for, `q · scale` in f32 (what the GPU
    /// multiplies X by).
    pub fn dequantize(&self) -> Vec<f32> {
        let (g, groups) = (self.group as usize, self.groups());
        self.q
            .iter()
            .enumerate()
            .map(|(i, &q)| {
                let (r, c) = (i / self.k, i % self.k);
                q as f32 * self.scales[r * groups + c / g]
            })
            .collect()
    }

    /// Rows of several weights of one K, scheme and group, in order.
    pub fn concat(parts: &[QuantRows]) -> Result<Self> {
        let first = parts.first().ok_or_else(|| Error::Invalid {
            op: "quantize",
            detail: "nothing to join".into(),
        })?;
        let mut out = QuantRows {
            rows: 0,
            q: Vec::new(),
            scales: Vec::new(),
            ..first.clone()
        };
        for p in parts {
            if (p.k, p.scheme, p.group) != (first.k, first.scheme, first.group) {
                return Err(Error::shape(
                    "quantize",
                    format!(
                        "joining a [{}, {}] {} G{} weight to [{}, {}] {} G{}",
                        p.rows,
                        p.k,
                        p.scheme.name(),
                        p.group,
                        first.rows,
                        first.k,
                        first.scheme.name(),
                        first.group
                    ),
                ));
            }
            out.rows += p.rows;
            out.q.extend_from_slice(&p.q);
            out.scales.extend_from_slice(&p.scales);
        }
        Ok(out)
    }

    /// Row `2j` from `a`'s row `j`, row `2j+1` from `b`'s (as
    /// [`super::geglu_interleave`] joins f32 rows).
    pub fn interleave(a: &QuantRows, b: &QuantRows) -> Result<Self> {
        let joined = Self::concat(&[a.clone(), b.clone()])?;
        if a.rows != b.rows {
            return Err(Error::shape(
                "quantize",
                format!("interleaving {} rows with {}", a.rows, b.rows),
            ));
        }
        let (k, groups) = (a.k, a.groups());
        let mut out = QuantRows {
            q: Vec::with_capacity(joined.q.len()),
            scales: Vec::with_capacity(joined.scales.len()),
            ..joined
        };
        for j in 0..a.rows {
            for src in [a, b] {
                out.q.extend_from_slice(&src.q[j * k..(j + 1) * k]);
                out.scales
                    .extend_from_slice(&src.scales[j * groups..(j + 1) * groups]);
            }
        }
        Ok(out)
    }

    /// The values as a file stores them: I8 `[rows, k]` (int8) or U8
    /// `[rows, ⌈k/2⌉]` (int4: even k low, nibble = q + 8, an odd K's last
    /// high nibble 8, i.e. 0).
    pub fn file_bytes(&self) -> Vec<u8> {
        match self.scheme {
            Scheme::Int8 => self.q.iter().map(|&q| q as u8).collect(),
            Scheme::Int4 => self
                .q
                .chunks(self.k.max(1))
                .flat_map(|row| {
                    row.chunks(2).map(|p| {
                        let lo = (p[0] + 8) as u8;
                        let hi = (p.get(1).copied().unwrap_or(0) + 8) as u8;
                        lo | (hi << 4)
                    })
                })
                .collect(),
        }
    }

    /// From a file's bytes ([`QuantRows::file_bytes`]) and scales, checked:
    /// the byte count, finite scales, q in the scheme's range. Errors say
    /// what was expected and what was found (the caller names the tensor).
    pub fn from_file(
        bytes: &[u8],
        scales: Vec<f32>,
        (rows, k): (usize, usize),
        scheme: Scheme,
        group: u32,
    ) -> std::result::Result<Self, String> {
        let want = rows * scheme.file_row_bytes(k);
        if bytes.len() != want {
            return Err(format!("expected {want} bytes, found {}", bytes.len()));
        }
        let groups = k.div_ceil(group as usize);
        if scales.len() != rows * groups {
            return Err(format!(
                "expected {} scales, found {}",
                rows * groups,
                scales.len()
            ));
        }
        if let Some(i) = scales.iter().position(|s| !s.is_finite()) {
            return Err(format!(
                "scale [{}, {}] is {}: expected a finite value",
                i / groups.max(1),
                i % groups.max(1),
                scales[i]
            ));
        }
        let q: Vec<i8> = match scheme {
            Scheme::Int8 => bytes.iter().map(|&b| b as i8).collect(),
            Scheme::Int4 => bytes
                .chunks(scheme.file_row_bytes(k).max(1))
                .flat_map(|row| (0..k).map(move |j| ((row[j / 2] >> (4 * (j % 2))) & 15) as i8 - 8))
                .collect(),
        };
        let (lo, _) = scheme.q_range();
        if let Some(i) = q.iter().position(|&v| v < lo) {
            return Err(format!(
                "value [{}, {}] is {}: expected {}..{}",
                i / k,
                i % k,
                q[i],
                lo,
                -lo
            ));
        }
        Ok(QuantRows {
            rows,
            k,
            scheme,
            group,
            q,
            scales,
        })
    }

    /// The device dtype.
    pub fn dtype(&self) -> DType {
        self.scheme.dtype(self.group)
    }

    /// The device rows (see the module's doc): values, then scales.
    pub fn words(&self) -> Vec<u32> {
        let dtype = self.dtype();
        let (row_words, loads) = (dtype.words(self.k), dtype.quant_loads(self.k));
        let groups = self.groups();
        let mut out = vec![0u32; self.rows * row_words];
        for r in 0..self.rows {
            let row = &mut out[r * row_words..(r + 1) * row_words];
            let q = &self.q[r * self.k..(r + 1) * self.k];
            for (j, &v) in q.iter().enumerate() {
                match self.scheme {
                    Scheme::Int8 => row[j / 4] |= (v as u8 as u32) << (8 * (j % 4)),
                    Scheme::Int4 => row[j / 8] |= (((v + 8) as u32) & 15) << (4 * (j % 8)),
                }
            }
            for (i, s) in self.scales[r * groups..(r + 1) * groups].iter().enumerate() {
                row[4 * loads + i] = s.to_bits();
            }
        }
        out
    }

    /// Bytes on the device.
    pub fn device_bytes(&self) -> u64 {
        (self.rows * self.dtype().words(self.k) * 4) as u64
    }
}

/// A quantized weight on the device, ready for the GEMM.
pub fn quant_weight(gpu: &Gpu, w: &QuantRows) -> Result<Tensor> {
    Tensor::weight_from_words(gpu, [w.rows, w.k], w.dtype(), &w.words())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantize_rounds_each_group_to_its_scale() {
        let k = 45;
        let data: Vec<f32> = (0..2 * k)
            .map(|i| ((i * 37 % 91) as f32 - 45.0) / 7.0)
            .collect();
        for (scheme, group) in [(Scheme::Int8, 16), (Scheme::Int4, 32)] {
            let q = QuantRows::quantize(&data, 2, k, scheme, group).unwrap();
            assert_eq!(q.scales.len(), 2 * k.div_ceil(group as usize));
            for (i, (w, d)) in data.iter().zip(q.dequantize()).enumerate() {
                let s = q.scales[(i / k) * q.groups() + (i % k) / group as usize];
                assert!((w - d).abs() <= s * 0.5 + 1e-6, "{scheme:?} {i}: {w} {d}");
            }
            let back =
                QuantRows::from_file(&q.file_bytes(), q.scales.clone(), (2, k), scheme, group)
                    .unwrap();
            assert_eq!(back, q);
        }
    }

    #[test]
    fn a_zero_group_has_scale_zero_and_a_bad_group_is_an_error() {
        let q = QuantRows::quantize(&[0.0; 40], 1, 40, Scheme::Int8, 16).unwrap();
        assert!(q.scales.iter().all(|&s| s == 0.0) && q.q.iter().all(|&v| v == 0));
        for g in [0, 8, 48] {
            assert!(Scheme::Int4.check_group(g).is_err(), "{g}");
        }
        assert!(Scheme::Int8.check_group(48).is_ok());
        assert!(QuantRows::quantize(&[f32::NAN; 16], 1, 16, Scheme::Int8, 16).is_err());
    }
}
