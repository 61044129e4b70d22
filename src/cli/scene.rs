//! The demo's synthetic scene, shared by `demo`, `bench` and the robot
//! inputs: three cameras, each watching its own coloured discs drift and
//! bounce across its image (a different background per camera); camera 2
//! drops out for two calls (one fast call and the slow call after it). The
//! state is a slow sinusoid per joint.

use d2vla::engine::ModelConfig;

/// The calls at which camera 2 is unavailable.
pub const DROPOUT: [usize; 2] = [5, 6];

/// A disc: start (fractions of the image), velocity per call, radius, RGB in [-1, 1].
struct Disc {
    x: f32,
    y: f32,
    vx: f32,
    vy: f32,
    r: f32,
    rgb: [f32; 3],
}

const RED: [f32; 3] = [0.9, -0.8, -0.8];
const GREEN: [f32; 3] = [-0.7, 0.8, -0.6];
const BLUE: [f32; 3] = [-0.8, -0.5, 0.9];
const YELLOW: [f32; 3] = [0.9, 0.8, -0.9];

/// Procedurally drawn frames: per camera a background tint and its discs.
pub struct Scene {
    side: usize,
    cameras: Vec<(f32, [f32; 3], Vec<Disc>)>,
}

/// Folds `p` into `[lo, hi]` as a ball bouncing between two walls.
fn bounce(p: f32, lo: f32, hi: f32) -> f32 {
    let span = (hi - lo).max(1e-6);
    let m = (p - lo).rem_euclid(2.0 * span);
    lo + if m < span { m } else { 2.0 * span - m }
}

impl Scene {
    pub fn new(cfg: &ModelConfig) -> Self {
        let disc = |x, y, vx, vy, r, rgb| Disc {
            x,
            y,
            vx,
            vy,
            r,
            rgb,
        };
        let mut cameras = vec![
            (
                -0.6,
                [0.1, 0.1, 0.3],
                vec![
                    disc(0.2, 0.3, 0.07, 0.03, 0.14, RED),
                    disc(0.7, 0.6, -0.04, 0.05, 0.10, GREEN),
                ],
            ),
            (
                -0.5,
                [0.2, 0.15, 0.0],
                vec![
                    disc(0.5, 0.5, 0.05, -0.06, 0.16, BLUE),
                    disc(0.3, 0.8, 0.03, 0.02, 0.08, RED),
                ],
            ),
            (
                -0.7,
                [0.0, 0.2, 0.1],
                vec![
                    disc(0.4, 0.2, -0.06, 0.07, 0.18, YELLOW),
                    disc(0.8, 0.4, 0.02, -0.03, 0.11, BLUE),
                ],
            ),
        ];
        // Models with more cameras: repeat the views, shifted.
        while cameras.len() < cfg.cameras {
            let i = cameras.len();
            let (lum, tint, discs) = &cameras[i % 3];
            let moved = discs
                .iter()
                .map(|d| disc(d.y, d.x, d.vy, d.vx, d.r, d.rgb))
                .collect();
            cameras.push((*lum, *tint, moved));
        }
        cameras.truncate(cfg.cameras);
        Scene {
            side: cfg.vision.image_size,
            cameras,
        }
    }

    /// Camera `c`'s disc centres at call `call`.
    fn centres(&self, c: usize, call: usize) -> Vec<(f32, f32)> {
        let t = call as f32;
        self.cameras[c]
            .2
            .iter()
            .map(|d| {
                (
                    bounce(d.x + d.vx * t, d.r, 1.0 - d.r),
                    bounce(d.y + d.vy * t, d.r, 1.0 - d.r),
                )
            })
            .collect()
    }

    /// Camera `c`'s pixel at `(u, v)` (fractions of the image) in [-1, 1],
    /// with one pixel of soft edge at `scale` pixels per image.
    fn pixel(&self, c: usize, centres: &[(f32, f32)], u: f32, v: f32, scale: f32) -> [f32; 3] {
        let (lum, tint, discs) = &self.cameras[c];
        // A vertical gradient under a per-camera tint.
        let mut px = [0usize, 1, 2].map(|ch| lum + 0.3 * v + tint[ch]);
        for (d, &(cx, cy)) in discs.iter().zip(centres) {
            let dist = ((u - cx).powi(2) + (v - cy).powi(2)).sqrt();
            let cover = ((d.r - dist) * scale + 0.5).clamp(0.0, 1.0);
            for (p, c) in px.iter_mut().zip(d.rgb) {
                *p = *p * (1.0 - cover) + c * cover;
            }
        }
        px.map(|p| p.clamp(-1.0, 1.0))
    }

    /// Whether camera `c` sees anything at call `call` (camera 2 drops out).
    pub fn available(&self, call: usize) -> Vec<bool> {
        (0..self.cameras.len())
            .map(|c| !(c == 2 && DROPOUT.contains(&call)))
            .collect()
    }

    /// Call `call`'s images `[C, 3, side, side]` in [-1, 1] and camera flags.
    pub fn frame(&self, call: usize) -> (Vec<f32>, Vec<bool>) {
        let s = self.side;
        let mut images = vec![-1.0f32; self.cameras.len() * 3 * s * s];
        let available = self.available(call);
        for c in 0..self.cameras.len() {
            if !available[c] {
                continue; // the frame stays black
            }
            let img = &mut images[c * 3 * s * s..(c + 1) * 3 * s * s];
            let centres = self.centres(c, call);
            for y in 0..s {
                for x in 0..s {
                    let (u, v) = ((x as f32 + 0.5) / s as f32, (y as f32 + 0.5) / s as f32);
                    let px = self.pixel(c, &centres, u, v, s as f32);
                    for ch in 0..3 {
                        img[(ch * s + y) * s + x] = px[ch];
                    }
                }
            }
        }
        (images, available)
    }

    /// Camera `c`'s frame at call `call` as a camera gives it: uint8 RGB,
    /// HWC, `height × width`.
    pub fn frame_u8(&self, c: usize, call: usize, height: usize, width: usize) -> Vec<u8> {
        let centres = self.centres(c % self.cameras.len(), call);
        let scale = height.max(width) as f32;
        let mut out = Vec::with_capacity(height * width * 3);
        for y in 0..height {
            for x in 0..width {
                let (u, v) = (
                    (x as f32 + 0.5) / width as f32,
                    (y as f32 + 0.5) / height as f32,
                );
                let px = self.pixel(c % self.cameras.len(), &centres, u, v, scale);
                out.extend(px.map(|p| ((p + 1.0) * 127.5).round() as u8));
            }
        }
        out
    }
}

/// Call `call`'s normalized state: a slow sinusoid per joint, zero-padded to `D`.
pub fn state(cfg: &ModelConfig, call: usize) -> Vec<f32> {
    let joints = cfg.action_dim.min(8);
    (0..cfg.action_dim)
        .map(|j| {
            if j < joints {
                0.6 * (0.35 * call as f32 + j as f32 * 0.8).sin()
            } else {
                0.0
            }
        })
        .collect()
}
