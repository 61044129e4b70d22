//! Portability without a GPU: every embedded WGSL module parses and validates
//! with naga, and every entry point translates to SPIR-V (Vulkan), MSL
//! (Metal), HLSL (DX12) and GLSL ES 3.1 (GL) — the last except for modules
//! that need subgroups, which are only built where the device has them.

use d2vla::kernels::all_shaders;
use d2vla::kernels::shader::Shader;
use naga::back::{glsl, hlsl, msl, spv};
use naga::valid::{Capabilities, ValidationFlags, Validator};

/// Override sets to translate with: the defaults, and every boolean switched on.
fn override_sets(module: &naga::Module) -> Vec<Vec<(String, f64)>> {
    let bools: Vec<(String, f64)> = module
        .overrides
        .iter()
        .filter(|(_, o)| matches!(module.types[o.ty].inner, naga::TypeInner::Scalar(s) if s.kind == naga::ScalarKind::Bool))
        .filter_map(|(_, o)| Some((o.name.clone()?, 1.0)))
        .collect();
    vec![Vec::new(), bools]
}

fn translate(shader: &Shader) -> Vec<String> {
    let src = shader.source();
    let module = naga::front::wgsl::parse_str(&src)
        .unwrap_or_else(|e| panic!("{}: {}", shader.name, e.emit_to_string(&src)));
    let caps = if shader.needs_subgroups {
        Capabilities::SUBGROUP
    } else {
        Capabilities::empty()
    };
    let info = Validator::new(ValidationFlags::all(), caps)
        .subgroup_stages(naga::valid::ShaderStages::COMPUTE)
        .subgroup_operations(naga::valid::SubgroupOperationSet::all())
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}: {}", shader.name, e.emit_to_string(&src)));
    let mut done = Vec::new();
    for ep in &module.entry_points {
        for set in override_sets(&module) {
            let constants = set.iter().cloned().collect();
            let (m, i) = naga::back::pipeline_constants::process_overrides(
                &module,
                &info,
                Some((ep.stage, &ep.name)),
                &constants,
            )
            .unwrap_or_else(|e| panic!("{}::{} overrides {set:?}: {e}", shader.name, ep.name));
            let at = format!("{}::{} with {set:?}", shader.name, ep.name);

            spv::write_vec(
                &m,
                &i,
                &spv::Options::default(),
                Some(&spv::PipelineOptions {
                    shader_stage: ep.stage,
                    entry_point: ep.name.clone(),
                }),
            )
            .unwrap_or_else(|e| panic!("{at} → SPIR-V: {e}"));

            msl::write_string(
                &m,
                &i,
                &msl::Options {
                    lang_version: (2, 4),
                    ..Default::default()
                },
                &msl::PipelineOptions {
                    entry_point: Some((ep.stage, ep.name.clone())),
                    ..Default::default()
                },
            )
            .unwrap_or_else(|e| panic!("{at} → MSL: {e}"));

            let mut out = String::new();
            let opts = hlsl::Options {
                shader_model: hlsl::ShaderModel::V6_0,
                ..Default::default()
            };
            let popts = hlsl::PipelineOptions {
                entry_point: Some((ep.stage, ep.name.clone())),
            };
            hlsl::Writer::new(&mut out, &opts, &popts)
                .write(&m, &i, None)
                .unwrap_or_else(|e| panic!("{at} → HLSL: {e}"));

            if !shader.needs_subgroups {
                let mut out = String::new();
                let opts = glsl::Options {
                    version: glsl::Version::Embedded {
                        version: 310,
                        is_webgl: false,
                    },
                    ..Default::default()
                };
                let popts = glsl::PipelineOptions {
                    shader_stage: ep.stage,
                    entry_point: ep.name.clone(),
                    multiview: None,
                };
                glsl::Writer::new(&mut out, &m, &i, &opts, &popts, Default::default())
                    .and_then(|mut w| w.write())
                    .unwrap_or_else(|e| panic!("{at} → GLSL ES 3.1: {e}"));
            }
        }
        done.push(ep.name.clone());
    }
    done
}

#[test]
fn every_shader_validates_and_translates_to_every_backend() {
    let mut entries = 0;
    for shader in all_shaders() {
        let done = translate(shader);
        assert!(!done.is_empty(), "{} has no entry point", shader.name);
        entries += done.len();
    }
    assert!(entries >= 3, "only {entries} entry points found");
}

#[test]
fn every_wgsl_file_is_embedded() {
    // A shader file that no module embeds would escape this test. Each
    // family's files lie in `shaders/<family>/`, shared ones in `shaders/common/`.
    let all = all_shaders();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut seen = 0;
    for folder in std::fs::read_dir(&dir).unwrap() {
        let folder = folder.unwrap().path();
        assert!(
            folder.is_dir(),
            "{} lies outside a family folder",
            folder.display()
        );
        for entry in std::fs::read_dir(&folder).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "wgsl") {
                let text = std::fs::read_to_string(&path).unwrap();
                assert!(
                    all.iter().any(|s| s.files.contains(&text.as_str())),
                    "{} is not part of any family's module (kernels::all_shaders)",
                    path.display()
                );
                seen += 1;
            }
        }
    }
    assert!(seen >= 55, "only {seen} WGSL files found");
}
