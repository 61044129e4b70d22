//! Reading episode files ([`EpisodeFile::from_bytes`]): every tensor's
//! dtype, rank and shape checked against the others, values finite, camera
//! flags 0 or 1; each problem an error naming the file and the tensor.

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use super::{input, tensor_err, EpisodeFile, EpisodeImages, Prompts, OPTIONS_KEY};
use crate::call::MAX_FRAME_SIDE;
use crate::checkpoint::shape_str;
use crate::error::Result;
use crate::options::EngineOptions;

impl EpisodeFile {
    /// [`EpisodeFile::read`] from bytes; `shown` names the file in errors.
    pub fn from_bytes(bytes: &[u8], shown: &str) -> Result<Self> {
        let path = shown;
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| input(path, format!("not a readable safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| input(path, format!("not a readable safetensors file: {e}")))?;
        let options = match meta.metadata().as_ref().and_then(|m| m.get(OPTIONS_KEY)) {
            Some(json) => EngineOptions::from_json(json).map_err(|e| input(path, e.to_string()))?,
            None => EngineOptions::default(),
        };
        let r = Read { path, st: &st };
        let prompt_t = r.get_ranks("prompt_tokens", &[Dtype::I32], &["n", "calls, S"])?;
        let state_t = r.get("state", &[Dtype::F32], "calls, D")?;
        let (images_t, u8_images) =
            match (st.tensor("images").is_ok(), st.tensor("images_u8").is_ok()) {
                (true, true) => {
                    return Err(input(
                        path,
                        "both images and images_u8: a file holds one form of images".into(),
                    ))
                }
                (false, true) => (r.get("images_u8", &[Dtype::U8], "calls, C, h, w, 3")?, true),
                _ => (
                    r.get("images", &[Dtype::F32], "calls, C, 3, side, side")?,
                    false,
                ),
            };
        let images_name = if u8_images { "images_u8" } else { "images" };
        let cams_t = r.get("camera_available", &[Dtype::U8, Dtype::BOOL], "calls, C")?;
        let noise_t = r.get("noise", &[Dtype::F32], "calls, H, D")?;

        let calls = state_t.shape()[0];
        check_calls(
            path,
            calls,
            [
                (images_name, &images_t),
                ("camera_available", &cams_t),
                ("noise", &noise_t),
            ],
        )?;
        let dim = state_t.shape()[1];
        let cameras = images_t.shape()[1];
        let images = read_images(path, &images_t, u8_images)?;
        if cams_t.shape()[1] != cameras {
            return Err(tensor_err(
                path,
                "camera_available",
                format!(
                    "{} cameras (shape {}), but {images_name} has {cameras}",
                    cams_t.shape()[1],
                    shape_str(cams_t.shape())
                ),
            ));
        }
        let horizon = noise_t.shape()[1];
        if noise_t.shape()[2] != dim || horizon == 0 || dim == 0 {
            return Err(tensor_err(
                path,
                "noise",
                format!(
                    "shape {}, expected [calls, H, {dim}] (D as in state)",
                    shape_str(noise_t.shape())
                ),
            ));
        }

        let (prompts, slots) = read_prompts(path, &prompt_t, calls)?;
        let camera_available = read_cameras(path, &cams_t, calls, cameras)?;
        let executed = match st.tensor("executed") {
            Ok(_) => Some(read_executed(
                path,
                &r.get("executed", &[Dtype::I32], "calls")?,
                calls,
            )?),
            Err(_) => None,
        };
        Ok(EpisodeFile {
            options,
            prompts,
            state: finite_f32(path, "state", &state_t, "call, d")?,
            images,
            camera_available,
            noise: finite_f32(path, "noise", &noise_t, "call, h, d")?,
            executed,
            calls,
            cameras,
            horizon,
            dim,
            slots,
            rtc: super::rtc::read_rtc(path, &st, calls, horizon, dim)?,
        })
    }
}

/// The episode has calls, and every per-call tensor has as many as `state`.
fn check_calls(path: &str, calls: usize, tensors: [(&str, &TensorView<'_>); 3]) -> Result<()> {
    if calls == 0 {
        return Err(tensor_err(
            path,
            "state",
            "the episode has no calls (shape [0, D])".into(),
        ));
    }
    for (name, t) in tensors {
        if t.shape()[0] != calls {
            return Err(tensor_err(
                path,
                name,
                format!(
                    "{} calls (shape {}), but state has {calls}",
                    t.shape()[0],
                    shape_str(t.shape())
                ),
            ));
        }
    }
    Ok(())
}

/// `images_u8` `[calls, C, h, w, 3]` (frames) or `images` `[calls, C, 3,
/// side, side]` (model space, finite).
fn read_images(path: &str, images_t: &TensorView<'_>, u8_images: bool) -> Result<EpisodeImages> {
    let sh = images_t.shape();
    let cameras = sh[1];
    Ok(if u8_images {
        let (height, width) = (sh[2], sh[3]);
        let sides = 1..=MAX_FRAME_SIDE;
        if sh[4] != 3 || cameras == 0 || !sides.contains(&height) || !sides.contains(&width) {
            return Err(tensor_err(
                path,
                "images_u8",
                format!(
                    "shape {}, expected [calls, C, h, w, 3] with 1 ≤ h, w ≤ {MAX_FRAME_SIDE}",
                    shape_str(sh)
                ),
            ));
        }
        EpisodeImages::Frames {
            height,
            width,
            data: images_t.data().to_vec(),
        }
    } else {
        let (channels, side, side_x) = (sh[2], sh[3], sh[4]);
        if channels != 3 || side != side_x || side == 0 || cameras == 0 {
            return Err(tensor_err(
                path,
                "images",
                format!(
                    "shape {}, expected [calls, C, 3, side, side] with square images",
                    shape_str(sh)
                ),
            ));
        }
        EpisodeImages::Model {
            side,
            data: finite_f32(path, "images", images_t, "call, camera, channel, y, x")?,
        }
    })
}

/// `executed` i32 `[calls]`: at least 1 each (SPEC §5).
fn read_executed(path: &str, t: &TensorView<'_>, calls: usize) -> Result<Vec<usize>> {
    if t.shape() != [calls] {
        return Err(tensor_err(
            path,
            "executed",
            format!(
                "shape {}, expected [{calls}] (calls as in state)",
                shape_str(t.shape())
            ),
        ));
    }
    t.data()
        .chunks_exact(4)
        .enumerate()
        .map(|(i, b)| {
            let k = i32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            usize::try_from(k).ok().filter(|&k| k >= 1).ok_or_else(|| {
                tensor_err(
                    path,
                    "executed",
                    format!("call {i}: {k} environment steps; each call's must be at least 1"),
                )
            })
        })
        .collect()
}

/// `camera_available`: 0 or 1 each, at least one camera in every call.
fn read_cameras(
    path: &str,
    cams_t: &TensorView<'_>,
    calls: usize,
    cameras: usize,
) -> Result<Vec<bool>> {
    let camera_available = cams_t
        .data()
        .iter()
        .enumerate()
        .map(|(i, &b)| match b {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(tensor_err(
                path,
                "camera_available",
                format!(
                    "value {other} at [call {}, camera {}] is neither 0 nor 1",
                    i / cameras,
                    i % cameras
                ),
            )),
        })
        .collect::<Result<Vec<bool>>>()?;
    if let Some(call) = (0..calls).find(|&c| {
        !camera_available[c * cameras..(c + 1) * cameras]
            .iter()
            .any(|&a| a)
    }) {
        return Err(tensor_err(
            path,
            "camera_available",
            format!("call {call} has no camera available"),
        ));
    }
    Ok(camera_available)
}

/// A tensor of the file, its dtype and rank checked.
struct Read<'a> {
    path: &'a str,
    st: &'a SafeTensors<'a>,
}

impl<'a> Read<'a> {
    /// [`Read::get`] for a tensor that may have either of several ranks.
    fn get_ranks(&self, name: &str, dtypes: &[Dtype], dims: &[&str]) -> Result<TensorView<'a>> {
        let rank = self.st.tensor(name).map(|t| t.shape().len()).unwrap_or(0);
        let pick = dims
            .iter()
            .find(|d| d.split(',').count() == rank)
            .unwrap_or(&dims[0]);
        self.get(name, dtypes, pick).map_err(|e| match rank {
            0 => e,
            _ if dims.iter().any(|d| d.split(',').count() == rank) => e,
            _ => tensor_err(
                self.path,
                name,
                format!("{rank} dimensions, expected [{}]", dims.join("] or [")),
            ),
        })
    }

    fn get(&self, name: &str, dtypes: &[Dtype], dims: &str) -> Result<TensorView<'a>> {
        let rank = dims.split(',').count();
        let t = self.st.tensor(name).map_err(|_| {
            tensor_err(
                self.path,
                name,
                format!("missing (expected {} [{dims}])", dtype_name(dtypes[0])),
            )
        })?;
        if !dtypes.contains(&t.dtype()) {
            let want: Vec<&str> = dtypes.iter().map(|&d| dtype_name(d)).collect();
            return Err(tensor_err(
                self.path,
                name,
                format!(
                    "dtype {}, expected {}",
                    dtype_name(t.dtype()),
                    want.join(" or ")
                ),
            ));
        }
        if t.shape().len() != rank {
            return Err(tensor_err(
                self.path,
                name,
                format!(
                    "shape {} has {} dimensions, expected [{dims}]",
                    shape_str(t.shape()),
                    t.shape().len()
                ),
            ));
        }
        Ok(t)
    }
}

/// `prompt_tokens`: `[n]` (the same ids at every call) or `[calls, S]`
/// (each call's ids, −1 after the last); ids are never negative otherwise,
/// and no call's prompt is empty. Also the width of a per-call tensor.
fn read_prompts(path: &str, t: &TensorView<'_>, calls: usize) -> Result<(Prompts, usize)> {
    let bad = |m: String| Err(tensor_err(path, "prompt_tokens", m));
    let values: Vec<i32> = t
        .data()
        .chunks_exact(4)
        .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if t.shape().len() == 1 {
        if values.is_empty() {
            return bad("the prompt is empty".into());
        }
        if let Some(i) = values.iter().position(|&v| v < 0) {
            return bad(format!("token {i} is {}, a negative id", values[i]));
        }
        let ids: Vec<u32> = values.iter().map(|&v| v as u32).collect();
        let n = ids.len();
        return Ok((Prompts::Same(ids), n));
    }
    let (rows, width) = (t.shape()[0], t.shape()[1]);
    if rows != calls {
        return bad(format!(
            "{rows} calls (shape {}), but state has {calls}",
            shape_str(t.shape())
        ));
    }
    let mut ids = Vec::with_capacity(calls);
    for (call, row) in values.chunks(width.max(1)).take(calls).enumerate() {
        let n = row.iter().position(|&v| v == -1).unwrap_or(row.len());
        if n == 0 {
            return bad(format!("call {call} has an empty prompt"));
        }
        if let Some(i) = row[..n].iter().position(|&v| v < 0) {
            return bad(format!(
                "call {call}: token {i} is {}, a negative id",
                row[i]
            ));
        }
        if let Some(i) = row[n..].iter().position(|&v| v != -1) {
            return bad(format!(
                "call {call}: token {} is {} after the −1 that ends the prompt",
                n + i,
                row[n + i]
            ));
        }
        ids.push(row[..n].iter().map(|&v| v as u32).collect());
    }
    if width == 0 {
        return bad("the prompts are empty (shape [calls, 0])".into());
    }
    Ok((Prompts::PerCall { ids, width }, width))
}

fn dtype_name(d: Dtype) -> &'static str {
    match d {
        Dtype::BOOL => "BOOL",
        Dtype::U8 => "U8",
        Dtype::I8 => "I8",
        Dtype::I16 => "I16",
        Dtype::U16 => "U16",
        Dtype::F16 => "F16",
        Dtype::BF16 => "BF16",
        Dtype::I32 => "I32",
        Dtype::U32 => "U32",
        Dtype::F32 => "F32",
        Dtype::F64 => "F64",
        Dtype::I64 => "I64",
        Dtype::U64 => "U64",
        _ => "an 8-bit float",
    }
}

/// f32 values of a checked F32 tensor, each finite (the error names the
/// first that is not, by its index in `dims`).
fn finite_f32(path: &str, name: &str, t: &TensorView<'_>, dims: &str) -> Result<Vec<f32>> {
    let values: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let mut index = Vec::new();
        let mut rest = i;
        for &d in t.shape().iter().rev() {
            index.push(rest % d.max(1));
            rest /= d.max(1);
        }
        index.reverse();
        return Err(tensor_err(
            path,
            name,
            format!(
                "value at {} ([{dims}]) is {}: every value must be finite",
                shape_str(&index),
                values[i]
            ),
        ));
    }
    Ok(values)
}
