//! The attention's arguments checked once: shapes, dtypes, offsets, the
//! uniform and the slot table, and the layout of stored scores.

use super::*;

impl<'a> AttentionArgs<'a> {
    pub(super) fn nq(&self) -> usize {
        self.q.shape().first().copied().unwrap_or(0)
    }

    /// The uniform, and the slot table the own offsets read (if any).
    pub(super) fn validate(&self) -> Result<(Params, SlotTable<'a>)> {
        const OP: &str = "attention";
        let (nh, nkv, dh) = (self.heads, self.kv_heads, self.head_dim);
        if nkv == 0 || nh % nkv != 0 {
            return Err(Error::shape(
                OP,
                format!("{nh} query heads cannot be grouped over {nkv} KV heads"),
            ));
        }
        if dh == 0 || dh % 8 != 0 || dh > 256 {
            return Err(Error::shape(
                OP,
                format!("head dim {dh} must be a multiple of 8, at most 256"),
            ));
        }
        let nq = self.nq();
        if self.q.shape() != [nq, nh, dh] {
            return Err(Error::shape(
                OP,
                format!("q must be [nq, {nh}, {dh}], got {:?}", self.q.shape()),
            ));
        }
        check_f32("q", self.q, nq * nh * dh)?;
        check_f32("out", self.out, nq * nh * dh)?;
        check_f32("lse", self.lse, nq * nh)?;
        let r = self.ring_layout;
        let block = r.slots * r.positions * nkv * dh;
        check_f32("ring", self.ring, r.k_offset.max(r.v_offset) + block)?;
        check_f32("own K/V", self.own, 0)?;
        self.own_k_offset
            .check_fits(OP, "own K", nq * nkv * dh, self.own.len())?;
        self.own_v_offset
            .check_fits(OP, "own V", nq * nkv * dh, self.own.len())?;
        check_whole(
            OP,
            "own K/V",
            self.own,
            &[self.own_k_offset, self.own_v_offset],
        )?;
        let mut slots = SlotTable::default();
        let own_k_off = slots.encode(OP, "own K offset", self.own_k_offset, 4)?;
        let own_v_off = slots.encode(OP, "own V offset", self.own_v_offset, 4)?;
        for (what, off) in [("ring K offset", r.k_offset), ("ring V offset", r.v_offset)] {
            if off % 4 != 0 {
                return Err(Error::shape(
                    OP,
                    format!("{what} {off} is not a multiple of 4"),
                ));
            }
        }
        let rows = self.check_view_and_rope(nq)?;
        let params = Params {
            nq: u32_of(nq)?,
            nh: u32_of(nh)?,
            nkv: u32_of(nkv)?,
            dh: u32_of(dh)?,
            ring_p: u32_of(r.positions)?,
            k_off: u32_of(r.k_offset / 4)?,
            v_off: u32_of(r.v_offset / 4)?,
            rope_rows: u32_of(rows)?,
            state_first: self.state_first as u32,
            a_off: 0,
            own_a_off: 0,
            view_tiles: 0,
            own_k_off,
            own_v_off,
            s_rows: 0,
            s_own: 0,
            s_lse: 0,
            _s_pad: 0,
        };
        Ok((params, slots))
    }

    /// The view, its length and the own ranks are u32 and long enough; the
    /// RoPE table is f32 `[rows, dh]` with a row for every position the
    /// view and own tokens take. Returns its rows.
    pub(super) fn check_view_and_rope(&self, nq: usize) -> Result<usize> {
        const OP: &str = "attention";
        let dh = self.head_dim;
        for (what, t, n) in [
            ("view", self.view, 2 * self.view_capacity),
            ("view_len", self.view_len, 1),
            ("own_rank", self.own_rank, nq),
        ] {
            if t.dtype() != DType::U32 || t.len() < n {
                return Err(Error::shape(
                    OP,
                    format!(
                        "{what} must be u32 with at least {n} values, got {} {:?}",
                        t.dtype(),
                        t.shape()
                    ),
                ));
            }
        }
        let rows = self.rope.shape().first().copied().unwrap_or(0);
        if self.rope.shape() != [rows, dh] || self.rope.dtype() != DType::F32 {
            return Err(Error::shape(
                OP,
                format!(
                    "rope table must be f32 [rows, {dh}], got {:?}",
                    self.rope.shape()
                ),
            ));
        }
        if rows < self.view_capacity + nq {
            return Err(Error::shape(
                OP,
                format!(
                    "rope table has {rows} positions; the view and own tokens need {}",
                    self.view_capacity + nq
                ),
            ));
        }
        Ok(rows)
    }

    /// The layout the scores are stored in, when [`AttentionArgs::scores`]
    /// is given (an error where this version and size store none, or the
    /// tensor is too short).
    pub(super) fn stored(&self, k: &Kernels) -> Result<Option<(ScoreLayout, &'a Tensor)>> {
        let Some(t) = self.scores else {
            return Ok(None);
        };
        let layout = score_layout(
            k,
            self.nq(),
            self.heads,
            self.kv_heads,
            self.head_dim,
            self.view_capacity,
        )
        .ok_or_else(|| Error::Invalid {
            op: "attention",
            detail: format!(
                "the {} attention at head dim {} does not store its scores (see score_layout)",
                k.variants().attention.name(),
                self.head_dim
            ),
        })?;
        check_f32("scores", t, layout.len())?;
        Ok(Some((layout, t)))
    }

    /// Bindings 1–10 of both passes (attention_common.wgsl): the inputs,
    /// then `out` (the attention's output, or the statistics' `a_sum`), lse
    /// and the slot table.
    pub(super) fn bindings<'b>(
        &'b self,
        out: &'b wgpu::Buffer,
        slot_table: &'b wgpu::Buffer,
    ) -> Result<Vec<&'b wgpu::Buffer>> {
        Ok(vec![
            self.q.buffer("attention q")?,
            self.ring.buffer("attention ring")?,
            self.own.buffer("attention own K/V")?,
            self.view.buffer("attention view")?,
            self.view_len.buffer("attention view length")?,
            self.own_rank.buffer("attention own ranks")?,
            self.rope.buffer("attention rope table")?,
            out,
            self.lse.buffer("attention lse")?,
            slot_table,
        ])
    }
}
