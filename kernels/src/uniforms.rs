//! Uniform structs, defined once in Rust and checked against every WGSL
//! module that declares them.
//!
//! Each kernel's `Params` (and the shared [`crate::slot::SlotRef`]) is
//! written with [`uniform!`], which emits the `#[repr(C)]`, `bytemuck::Pod`
//! struct and a [`UniformLayout`] whose fields are read with
//! `core::mem::offset_of!` / `size_of` from the struct itself, so the
//! description cannot drift from the definition. The WGSL side is the
//! hand-written `struct Params` of each shader (kept, as the shader's own
//! documentation). The unit test below parses every module the crate builds
//! ([`crate::all_shaders`]: every version's composition of files) with naga,
//! finds the struct behind its `var<uniform>`, and requires it to match the
//! Rust layout: the same non-padding fields, in order, with the same names,
//! byte offsets, sizes and scalar types, nested structs likewise, and the
//! same total size. Fields whose names start with `_` are padding: their
//! names may differ (`_pad: [u32; 2]` against `_pad0`, `_pad1`), the
//! offsets and the total size may not.

/// One field of a uniform struct, as Rust lays it out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    /// Bytes from the start of the struct.
    pub offset: usize,
    pub size: usize,
    /// The Rust type as written (`u32`, `f32`, `SlotRef`, `[u32; 2]`).
    pub ty: &'static str,
}

/// A uniform struct's layout as Rust defines it.
pub trait UniformLayout {
    /// The struct's name in WGSL (the Rust name).
    const WGSL_NAME: &'static str;
    const SIZE: usize;
    fn fields() -> Vec<Field>;
}

/// The size of a field, through an accessor (the field's type is not
/// written twice).
pub fn size_of_field<S, F>(_: impl Fn(&S) -> &F) -> usize {
    std::mem::size_of::<F>()
}

/// Defines a uniform struct (`#[repr(C)]`, `Clone`, `Copy`,
/// `bytemuck::Pod`, `Zeroable`) and its [`UniformLayout`].
macro_rules! uniform {
    (
        $(#[$m:meta])*
        $vis:vis struct $name:ident {
            $( $(#[$fm:meta])* $fvis:vis $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name {
            $( $(#[$fm])* $fvis $field: $ty ),*
        }

        impl $crate::uniforms::UniformLayout for $name {
            const WGSL_NAME: &'static str = stringify!($name);
            const SIZE: usize = ::core::mem::size_of::<$name>();
            fn fields() -> Vec<$crate::uniforms::Field> {
                vec![$(
                    $crate::uniforms::Field {
                        name: stringify!($field),
                        offset: ::core::mem::offset_of!($name, $field),
                        size: $crate::uniforms::size_of_field(|s: &$name| &s.$field),
                        ty: stringify!($ty),
                    }
                ),*]
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::{Field, UniformLayout};
    use crate::shader::Shader;
    use naga::{ScalarKind, TypeInner};

    /// A Rust uniform layout, by value.
    #[derive(Clone, Debug)]
    struct Layout {
        name: &'static str,
        size: usize,
        fields: Vec<Field>,
    }

    fn layout<T: UniformLayout>() -> Layout {
        Layout {
            name: T::WGSL_NAME,
            size: T::SIZE,
            fields: T::fields(),
        }
    }

    /// Every module the crate builds and the Rust struct its uniform holds.
    fn modules() -> Vec<(&'static Shader, Layout)> {
        use crate::*;
        let attention = layout::<attention::Params>();
        let backward = gemm::backward::BACKWARD_SHADERS
            .iter()
            .map(|&m| (m, layout::<gemm::backward::Params>()))
            .chain(
                attention::backward::BACKWARD_SHADERS
                    .iter()
                    .map(|&m| (m, layout::<attention::Params>())),
            );
        let mut all = vec![
            (&gemm::GEMM, layout::<gemm::Params>()),
            (&gemm::GEMM_SG, layout::<gemm::Params>()),
            (&gemm::GEMM_SPLIT, layout::<gemm::Params>()),
            (&gemm::GEMM_SG_SPLIT, layout::<gemm::Params>()),
            (&norm::NORM, layout::<norm::Params>()),
            (&norm::NORM_V4, layout::<norm::Params>()),
            (
                &norm::backward::ADA_RMS_NORM_BACKWARD,
                layout::<norm::backward::Params>(),
            ),
            (
                &elementwise::backward::ELEMENTWISE_BACKWARD,
                layout::<elementwise::backward::Params>(),
            ),
            (
                &elementwise::backward::RTC_ERROR,
                layout::<elementwise::backward::RtcParams>(),
            ),
            (
                &elementwise::backward::RTC_UPDATE,
                layout::<elementwise::backward::RtcParams>(),
            ),
            (&elementwise::ELEMENTWISE, layout::<elementwise::Params>()),
            (
                &elementwise::ELEMENTWISE_V4,
                layout::<elementwise::Params>(),
            ),
            (&softmax::SOFTMAX, layout::<softmax::Params>()),
            (&softmax::SOFTMAX_V4, layout::<softmax::Params>()),
            (&embed::EMBED, layout::<embed::Params>()),
            (&time::TIME, layout::<time::Params>()),
            (&patch::PATCH, layout::<patch::Params>()),
            (&resize::RESIZE, layout::<resize::Params>()),
            (
                &resize::RESIZE_SEPARABLE,
                layout::<resize::SeparableParams>(),
            ),
            (&select::SELECT, layout::<select::Params>()),
            (&score::SCORE, layout::<score::Params>()),
            (&attention::ATTENTION, attention.clone()),
            (&attention::ATTENTION_STATS, attention.clone()),
            (&attention::ATTENTION_SG, attention.clone()),
            (&attention::ATTENTION_SG_FREE, attention.clone()),
            (&attention::ATTENTION_SG_LANE, attention.clone()),
            (&attention::ATTENTION_LANE, attention.clone()),
            (&attention::ATTENTION_SG_LANE_WIDE, attention.clone()),
            (&attention::ATTENTION_STATS_LANE, attention.clone()),
            (&attention::ATTENTION_STATS_LANE_FREE, attention.clone()),
            (&attention::ATTENTION_STATS_LANE_WIDE, attention.clone()),
            (&attention::ATTENTION_STATS_SG, attention),
            (
                &attention::ATTENTION_STATS_STORED,
                layout::<attention::StoredParams>(),
            ),
            (&mha::MHA, layout::<mha::Params>()),
            (&mha::MHA_V4, layout::<mha::Params>()),
            (&mha::MHA_LANE, layout::<mha::Params>()),
            (&mha::MHA_LANE_FREE, layout::<mha::Params>()),
            (&mha::MHA_LANE_WIDE, layout::<mha::Params>()),
        ];
        all.extend(backward);
        all
    }

    /// Nested structs a uniform may hold, by name.
    fn nested(name: &str) -> Option<Layout> {
        match name {
            "SlotRef" => Some(layout::<crate::slot::SlotRef>()),
            _ => None,
        }
    }

    fn is_padding(name: &str) -> bool {
        name.starts_with('_')
    }

    /// The differences between a WGSL struct and its Rust layout (empty when
    /// they agree).
    fn compare(
        module: &naga::Module,
        ty: naga::Handle<naga::Type>,
        rust: &Layout,
        path: &str,
    ) -> Vec<String> {
        let t = &module.types[ty];
        let mut errors = Vec::new();
        let TypeInner::Struct { members, span } = &t.inner else {
            return vec![format!("{path}: WGSL type is not a struct")];
        };
        if t.name.as_deref() != Some(rust.name) {
            errors.push(format!(
                "{path}: WGSL struct {:?}, Rust struct {}",
                t.name, rust.name
            ));
        }
        if *span as usize != rust.size {
            errors.push(format!(
                "{path}: WGSL size {span} bytes, Rust size {}",
                rust.size
            ));
        }
        let wgsl: Vec<_> = members
            .iter()
            .filter(|m| !m.name.as_deref().is_some_and(is_padding))
            .collect();
        let ours: Vec<_> = rust.fields.iter().filter(|f| !is_padding(f.name)).collect();
        if wgsl.len() != ours.len() {
            errors.push(format!(
                "{path}: WGSL has {} fields ({:?}), Rust {} ({:?})",
                wgsl.len(),
                wgsl.iter()
                    .map(|m| m.name.clone().unwrap_or_default())
                    .collect::<Vec<_>>(),
                ours.len(),
                ours.iter().map(|f| f.name).collect::<Vec<_>>()
            ));
        }
        for (m, f) in wgsl.iter().zip(&ours) {
            let name = m.name.as_deref().unwrap_or("?");
            let inner = &module.types[m.ty].inner;
            let size = inner.size(module.to_ctx()) as usize;
            if name != f.name || m.offset as usize != f.offset || size != f.size {
                errors.push(format!(
                    "{path}: WGSL field {name} at byte {} ({size} bytes), Rust field {} at byte {} ({} bytes)",
                    m.offset, f.name, f.offset, f.size
                ));
                continue;
            }
            let field_path = format!("{path}.{name}");
            match inner {
                TypeInner::Scalar(s) => {
                    let kind = match s.kind {
                        ScalarKind::Uint => "u32",
                        ScalarKind::Sint => "i32",
                        ScalarKind::Float => "f32",
                        _ => "?",
                    };
                    if kind != f.ty {
                        errors.push(format!("{field_path}: WGSL {kind}, Rust {}", f.ty));
                    }
                }
                TypeInner::Array { base, .. } => {
                    // Sizes agree (checked above); the element's scalar kind must too
                    // (`array<vec4<u32>, 4>` against `[u32; 16]`).
                    let kind = match &module.types[*base].inner {
                        TypeInner::Scalar(s) | TypeInner::Vector { scalar: s, .. } => s.kind,
                        _ => ScalarKind::Bool,
                    };
                    let want = match kind {
                        ScalarKind::Uint => "[u32",
                        ScalarKind::Sint => "[i32",
                        ScalarKind::Float => "[f32",
                        _ => "?",
                    };
                    if !f.ty.starts_with(want) {
                        errors.push(format!(
                            "{field_path}: WGSL array of {kind:?}, Rust {}",
                            f.ty
                        ));
                    }
                }
                TypeInner::Struct { .. } => match nested(f.ty) {
                    Some(n) => errors.extend(compare(module, m.ty, &n, &field_path)),
                    None => errors.push(format!(
                        "{field_path}: Rust type {} is no known uniform struct",
                        f.ty
                    )),
                },
                other => errors.push(format!(
                    "{field_path}: WGSL type {other:?} is not checked; add it here"
                )),
            }
        }
        errors
    }

    #[test]
    fn every_uniform_struct_matches_its_rust_definition() {
        let table = modules();
        let mut names: Vec<_> = table.iter().map(|(s, _)| s.name).collect();
        let mut all: Vec<_> = crate::all_shaders().iter().map(|s| s.name).collect();
        names.sort();
        all.sort();
        assert_eq!(
            names, all,
            "every module of crate::all_shaders needs its Rust uniform here"
        );
        let mut errors = Vec::new();
        for (shader, rust) in &table {
            let module = naga::front::wgsl::parse_str(&shader.source()).unwrap_or_else(|e| {
                panic!("{}: {}", shader.name, e.emit_to_string(&shader.source()))
            });
            let uniforms: Vec<_> = module
                .global_variables
                .iter()
                .filter(|(_, g)| g.space == naga::AddressSpace::Uniform)
                .collect();
            if uniforms.len() != 1 {
                errors.push(format!(
                    "{}: {} uniform variables, expected 1",
                    shader.name,
                    uniforms.len()
                ));
                continue;
            }
            let (_, g) = uniforms[0];
            errors.extend(compare(&module, g.ty, rust, shader.name));
        }
        assert!(
            errors.is_empty(),
            "uniform structs disagree:\n{}",
            errors.join("\n")
        );
    }
}
