//! A WGSL module as the kernels build it: hand-written files joined in
//! order, after `const` declarations generated from the host's constants.
//!
//! Every family declares its own modules beside its code
//! (`kernels/src/<family>/`), from the files of its own folder
//! `shaders/<family>/` ([`wgsl!`]) and, where it shares WGSL with another
//! family, the snippets of `shaders/common/` it names from [`common`]. The
//! module's source is exactly those files concatenated: there is no other
//! include step.
//!
//! Numbers the host and a shader must agree on (tile sizes, rows per
//! workgroup, epilogue codes, sentinels, array bounds) are Rust constants,
//! written once in the family; each module lists them in [`Shader::consts`]
//! and [`Shader::source`] generates their WGSL `const` declarations ahead of
//! the files, so no shader file repeats them. Values chosen per adapter
//! (lanes per workgroup) are WGSL `override`s the host sets whenever it
//! builds a pipeline; their WGSL defaults only serve the translation test
//! (`tests/kernels/shaders.rs`). Uniform structs are checked against their Rust
//! definitions in [`crate::uniforms`].

/// The text of `shaders/<path>` (relative to the repository's `shaders/`
/// folder), embedded at compile time.
#[macro_export]
macro_rules! wgsl {
    ($path:literal) => {
        include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/../shaders/", $path))
    };
}

/// WGSL shared by several families (`shaders/common/`): a family joins the
/// ones it needs into its modules by naming them in [`Shader::files`].
pub mod common {
    /// Ring slots as data: offsets fixed or read from a slot table
    /// ([`crate::slot`]). Joined into every module whose kernels take a
    /// [`crate::Offset`] (gemm, elementwise, attention, mha).
    pub const SLOT: &str = wgsl!("common/slot.wgsl");
    /// The 8-lane subgroup broadcasts of the one-softmax-per-lane kernels
    /// (attention and mha lane versions).
    pub const LANE: &str = wgsl!("common/lane.wgsl");
    /// The online softmax one lane keeps for its rows (attention and mha
    /// lane versions).
    pub const LANE_SOFTMAX: &str = wgsl!("common/lane_softmax.wgsl");
    /// The vec4 walk of heads wider than 32 (attention and mha wide lane
    /// versions).
    pub const LANE_WIDE: &str = wgsl!("common/lane_wide.wgsl");
}

/// One shader module.
#[derive(Debug)]
pub struct Shader {
    pub name: &'static str,
    pub files: &'static [&'static str],
    /// Uses subgroup builtins: built only where the device has `SUBGROUP`.
    pub needs_subgroups: bool,
    /// `const NAME: u32` declarations generated ahead of the files, from
    /// the Rust constants of the same meaning.
    pub consts: &'static [(&'static str, u32)],
}

impl Shader {
    pub fn source(&self) -> String {
        let mut src = String::new();
        if !self.consts.is_empty() {
            src.push_str("// Generated from the host's constants (the family's Shader::consts).\n");
            for (name, value) in self.consts {
                src.push_str(&format!("const {name}: u32 = {value}u;\n"));
            }
        }
        src + &self.files.concat()
    }
}
