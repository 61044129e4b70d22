// Row normalizations, vec4 version: four f32 per load, for widths (and
// condition offsets and strides) that are multiples of 4. On CPU adapters a
// lane's load is a scalar access whatever its width, so this cuts the loads
// four-fold. Prepended to norm.wgsl (which documents the kernels).
alias V = vec4<f32>;
fn hsum(v: V) -> f32 { return v.x + v.y + v.z + v.w; }
