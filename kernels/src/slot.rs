//! Ring slots as data: an element offset that is either fixed when a
//! dispatch is recorded ([`Offset::Fixed`]) or read from a small u32 table
//! each time the dispatch runs ([`Offset::Slot`]), so one recording serves
//! every ring slot (shader `slot.wgsl`):
//!
//! `offset = base + table[word] · stride`
//!
//! The table is a [`Tensor`] the caller owns and writes before each
//! submission (`word` 0 the slot written, 1 the anchor slot, … — the caller
//! decides). At record time every slot the table may hold (`0..slots`) is
//! checked to keep the access inside its tensor; the shader clamps the table
//! value to `slots − 1`, so a bad value cannot reach outside the checked
//! range. Integer offsets only: a slot offset computes exactly what the fixed
//! offset of the same slot computes.
//!
//! All slot offsets of one dispatch read one table (one binding), and the
//! table and the tensors they address must be single buffers (not split into
//! parts, see [`crate::tensor`]): slot arithmetic inside one binding only.
//!
//! Kernels that take offsets this way: [`crate::gemm::gemm_into`]
//! ([`crate::gemm::OutSlice`]), the KV residual
//! ([`crate::gemm::KvResidual`]), [`crate::attention`] (own K/V) and
//! [`crate::mha`] (q, k, v, out).

use crate::error::{Error, Result};
use crate::tensor::{DType, Tensor};

/// An element offset: fixed, or chosen per call by a slot table.
#[derive(Clone, Copy, Debug)]
pub enum Offset<'a> {
    Fixed(usize),
    Slot(SlotOffset<'a>),
}

impl From<usize> for Offset<'_> {
    fn from(offset: usize) -> Self {
        Offset::Fixed(offset)
    }
}

impl<'a> From<SlotOffset<'a>> for Offset<'a> {
    fn from(slot: SlotOffset<'a>) -> Self {
        Offset::Slot(slot)
    }
}

/// `base + table[word]·stride` elements, for a table value below `slots`.
#[derive(Clone, Copy, Debug)]
pub struct SlotOffset<'a> {
    /// u32, written by the caller before each submission.
    pub table: &'a Tensor,
    /// Which entry of the table holds the slot.
    pub word: u32,
    /// Elements per slot.
    pub stride: usize,
    /// Element offset of slot 0.
    pub base: usize,
    /// Slots the table may name: `0..slots` (values above are clamped to `slots − 1`).
    pub slots: usize,
}

impl Offset<'_> {
    /// The offset when the table names `slot` (a fixed offset ignores it):
    /// what the kernel uses, for references and tests.
    pub fn at(&self, slot: usize) -> usize {
        match self {
            Offset::Fixed(o) => *o,
            Offset::Slot(s) => s.base + slot.min(s.slots.saturating_sub(1)) * s.stride,
        }
    }

    /// The largest offset any table value can give.
    pub(crate) fn max(&self, op: &'static str) -> Result<usize> {
        match self {
            Offset::Fixed(o) => Ok(*o),
            Offset::Slot(s) => {
                if s.slots == 0 {
                    return Err(Error::shape(op, "a slot offset needs at least one slot"));
                }
                (s.slots - 1)
                    .checked_mul(s.stride)
                    .and_then(|e| e.checked_add(s.base))
                    .ok_or_else(|| Error::shape(op, format!("slot offset {s:?} overflows")))
            }
        }
    }

    /// Every offset it can take is a multiple of `n` (vector loads).
    pub(crate) fn is_multiple_of(&self, n: usize) -> bool {
        match self {
            Offset::Fixed(o) => o.is_multiple_of(n),
            Offset::Slot(s) => s.base.is_multiple_of(n) && s.stride.is_multiple_of(n),
        }
    }

    /// `extent` elements from every offset it can take fit in `len`.
    pub(crate) fn check_fits(
        &self,
        op: &'static str,
        what: &str,
        extent: usize,
        len: usize,
    ) -> Result<()> {
        let end = self.max(op)?.checked_add(extent);
        match end {
            Some(end) if end <= len => Ok(()),
            _ => Err(Error::shape(
                op,
                format!(
                    "{what}: {extent} values at {} run past its {len} values",
                    self.describe()
                ),
            )),
        }
    }

    fn describe(&self) -> String {
        match self {
            Offset::Fixed(o) => format!("offset {o}"),
            Offset::Slot(s) => format!(
                "offset {} + slot·{} (slots 0..{}, table word {})",
                s.base, s.stride, s.slots, s.word
            ),
        }
    }
}

uniform! {
    /// What the shader's `struct SlotRef` holds (units of the binding's
    /// elements): `base + min(table[word], last)·stride`; a fixed offset is
    /// `stride` 0.
    #[derive(Debug, Default, PartialEq, Eq)]
    pub(crate) struct SlotRef {
        pub base: u32,
        pub word: u32,
        pub stride: u32,
        pub last: u32,
    }
}

/// The offsets of one dispatch as they are encoded: the table they share.
#[derive(Default)]
pub(crate) struct SlotTable<'a> {
    table: Option<&'a Tensor>,
}

impl<'a> SlotTable<'a> {
    /// Encodes `offset` in units of `unit` elements (the binding's element:
    /// 4 for vec4 bindings), checking that it divides, fits u32 and shares
    /// the dispatch's table. Bounds are the caller's (see [`Offset::check_fits`]).
    pub fn encode(
        &mut self,
        op: &'static str,
        what: &str,
        offset: Offset<'a>,
        unit: usize,
    ) -> Result<SlotRef> {
        if !offset.is_multiple_of(unit) {
            return Err(Error::shape(
                op,
                format!("{what} {} is not a multiple of {unit}", offset.describe()),
            ));
        }
        let u32_of = |v: usize| {
            u32::try_from(v / unit)
                .map_err(|_| Error::shape(op, format!("{what}: {v} does not fit in u32")))
        };
        match offset {
            Offset::Fixed(o) => {
                offset.max(op)?;
                Ok(SlotRef {
                    base: u32_of(o)?,
                    ..SlotRef::default()
                })
            }
            Offset::Slot(s) => {
                // The largest offset must fit too: the shader adds in u32.
                u32_of(offset.max(op)?)?;
                if s.table.dtype() != DType::U32 {
                    return Err(Error::DType {
                        op,
                        expected: "u32 slot table".into(),
                        found: s.table.dtype().to_string(),
                    });
                }
                if s.word as usize >= s.table.len() {
                    return Err(Error::shape(
                        op,
                        format!(
                            "{what}: slot table word {} is past its {} values",
                            s.word,
                            s.table.len()
                        ),
                    ));
                }
                match self.table {
                    Some(t) if t.buffer("slot table")? != s.table.buffer("slot table")? => {
                        return Err(Error::Invalid {
                            op,
                            detail: format!("{what}: every slot offset of one dispatch must read the same slot table"),
                        })
                    }
                    _ => self.table = Some(s.table),
                }
                Ok(SlotRef {
                    base: u32_of(s.base)?,
                    word: s.word,
                    stride: u32_of(s.stride)?,
                    last: u32::try_from(s.slots - 1)
                        .map_err(|_| Error::shape(op, "slot count does not fit in u32"))?,
                })
            }
        }
    }

    /// Whether any offset reads the table (the shader's `SLOTTED`).
    pub fn slotted(&self) -> bool {
        self.table.is_some()
    }

    /// The table's buffer, or `dummy` where no offset reads one. A split
    /// table is refused ([`Error::TooLarge`]).
    pub fn buffer<'b>(&self, dummy: &'b wgpu::Buffer) -> Result<&'b wgpu::Buffer>
    where
        'a: 'b,
    {
        match self.table {
            Some(t) => t.buffer("slot table"),
            None => Ok(dummy),
        }
    }

    /// The `SLOTTED` override constant.
    pub fn constant(&self) -> (&'static str, f64) {
        ("SLOTTED", self.slotted() as u32 as f64)
    }
}

/// A tensor a slot offset addresses: one buffer (slot arithmetic stays
/// inside one binding), or an error naming it.
pub(crate) fn check_whole(
    op: &'static str,
    what: &str,
    t: &Tensor,
    offsets: &[Offset<'_>],
) -> Result<()> {
    if offsets.iter().any(|o| matches!(o, Offset::Slot(_))) && t.parts().len() != 1 {
        return Err(Error::Invalid {
            op,
            detail: format!(
                "{what} is split into {} buffers; slot offsets need a single buffer",
                t.parts().len()
            ),
        });
    }
    Ok(())
}
