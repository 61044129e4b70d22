//! CPU references of the resize family: plain f64 loops to check the GPU
//! versions against, compiled only for tests and benches (the `reference`
//! feature).

use super::*;

/// The uint8 image openpi's `resize_with_pad` makes of the frame, `[side,
/// side, 3]`, on the host.
pub fn reference_u8(data: &[u8], height: usize, width: usize, side: usize) -> Result<Vec<u8>> {
    let plan = ResizePlan::new(height, width, side)?;
    check_data(data, height, width)?;
    Ok(plan.apply(data))
}

/// What the kernel writes: [`reference_u8`] as f32 CHW `[3, side, side]`
/// in [-1, 1].
pub fn reference(data: &[u8], height: usize, width: usize, side: usize) -> Result<Vec<f32>> {
    let u8s = reference_u8(data, height, width, side)?;
    Ok(to_chw(&u8s, side))
}

/// A `[side, side, 3]` uint8 image as the model's f32 CHW `[3, side, side]`.
pub fn to_chw(image: &[u8], side: usize) -> Vec<f32> {
    let plane = side * side;
    let mut out = vec![0.0f32; 3 * plane];
    for (p, px) in image.chunks_exact(3).enumerate() {
        for ch in 0..3 {
            out[ch * plane + p] = scaled(px[ch]);
        }
    }
    out
}
