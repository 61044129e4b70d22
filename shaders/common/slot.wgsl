// Ring slots as data (kernels/src/slot.rs): an element offset fixed when the
// dispatch is recorded, or read per call from a small u32 table the host
// writes before each submission, so one recording serves every ring slot:
//
//   offset = base + min(slot_table[word], last) · stride
//
// `last` is the last slot the host checked the access for: a bad table value
// is clamped there and cannot leave the tensor. A fixed offset has stride 0.
// Joined into every module with SlotRef offsets; the module declares
// `slot_table` (u32) at a binding of its own. With SLOTTED false (every
// offset of the dispatch fixed) the offset is `base` and the table unread.

struct SlotRef {
    base: u32,
    word: u32,
    stride: u32,
    last: u32,
}

override SLOTTED: bool = false;

fn slot_at(s: SlotRef) -> u32 {
    if (SLOTTED) { return s.base + min(slot_table[s.word], s.last) * s.stride; }
    return s.base;
}
