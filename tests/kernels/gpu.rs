//! The GPU context: adapters from the environment or an application's own
//! device, and wgpu failures turned into errors that leave things usable.

use crate::common;

use common::backends;
use d2vla::kernels::{gemm, run, DType, Epilogue, Error, Gpu, GpuOptions, Kernels, Tensor};

/// 2×3 · (2×3)ᵀ, small enough to check by hand.
fn tiny_gemm(k: &Kernels) -> Vec<f32> {
    let gpu = k.gpu();
    let x = Tensor::from_f32(gpu, &[2, 3], &[1., 2., 3., 4., 5., 6.]).unwrap();
    let w = Tensor::weight(gpu, [2, 3], DType::F32, &[1., 0., -1., 0.5, 0.5, 0.5]).unwrap();
    let y = Tensor::zeros(gpu, &[2, 2], DType::F32).unwrap();
    let d = gemm::gemm(k, &x, &w, None, Epilogue::None, &y).unwrap();
    run(gpu, &d.iter().collect::<Vec<_>>()).unwrap();
    y.to_vec(gpu).unwrap()
}

#[test]
fn runs_on_a_device_the_application_owns() {
    for b in backends() {
        let backend = b.gpu().info().backend;
        // The application opens its own device, as an app with a renderer would.
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: backend.into(),
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapter = pollster::block_on(instance.request_adapter(&Default::default())).unwrap();
        let (device, queue) =
            pollster::block_on(adapter.request_device(&Default::default())).unwrap();
        let gpu = Gpu::from_device(device, queue);
        assert_eq!(gpu.info().backend, backend);
        let k = Kernels::new(&gpu).unwrap();
        assert_eq!(tiny_gemm(&k), vec![-2., 3., -2., 7.5], "{}", b.name);
    }
}

#[test]
fn validation_errors_are_results_and_the_device_stays_usable() {
    for b in backends() {
        let gpu = b.gpu();
        let err = gpu
            .scoped("a bad buffer", || {
                // MAP_READ may only pair with COPY_DST: invalid on purpose.
                gpu.device().create_buffer(&wgpu::BufferDescriptor {
                    label: None,
                    size: 64,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::STORAGE,
                    mapped_at_creation: false,
                })
            })
            .unwrap_err();
        assert!(matches!(err, Error::Validation { .. }), "{}: {err}", b.name);
        assert_eq!(tiny_gemm(&b.kernels), vec![-2., 3., -2., 7.5], "{}", b.name);
    }
}

#[test]
fn bad_shapes_are_errors_naming_the_problem() {
    for b in backends() {
        let gpu = b.gpu();
        let x = Tensor::from_f32(gpu, &[2, 3], &[0.0; 6]).unwrap();
        let w = Tensor::weight(gpu, [4, 5], DType::F32, &[0.0; 20]).unwrap();
        let y = Tensor::zeros(gpu, &[2, 4], DType::F32).unwrap();
        let err = gemm::gemm(&b.kernels, &x, &w, None, Epilogue::None, &y).unwrap_err();
        assert!(
            matches!(err, Error::Shape { .. }) && err.to_string().contains("[4, 5]"),
            "{err}"
        );
        let w = Tensor::weight(gpu, [4, 3], DType::F32, &[0.0; 12]).unwrap();
        let y_bad = Tensor::zeros(gpu, &[2, 5], DType::F32).unwrap();
        let err = gemm::gemm(&b.kernels, &x, &w, None, Epilogue::None, &y_bad).unwrap_err();
        assert!(err.to_string().contains("Y must be [2, 4]"), "{err}");
        let err = gemm::gemm(&b.kernels, &x, &w, None, Epilogue::GeGlu, &y).unwrap_err();
        assert!(err.to_string().contains("Y must be [2, 2]"), "{err}");
        let err = Tensor::from_f32(gpu, &[2, 3], &[0.0; 5]).unwrap_err();
        assert!(matches!(err, Error::Shape { .. }), "{err}");
    }
}

#[test]
fn a_destroyed_device_gives_errors_not_panics() {
    for b in backends() {
        let backend = b.gpu().info().backend;
        let gpu = Gpu::with_options(&GpuOptions::backend(backend.into())).unwrap();
        let k = Kernels::new(&gpu).unwrap();
        assert_eq!(tiny_gemm(&k), vec![-2., 3., -2., 7.5]);
        gpu.destroy_device();
        let x = Tensor::from_f32(&gpu, &[2, 3], &[0.0; 6]);
        let failed = match x {
            Err(_) => true,
            Ok(x) => x.to_vec(&gpu).is_err(),
        };
        assert!(
            failed,
            "{}: work on a destroyed device reported success",
            b.name
        );
    }
}

#[test]
fn wgpu_adapter_name_that_matches_nothing_is_a_clear_error() {
    let err = Gpu::with_options(&GpuOptions {
        adapter_name: Some("no-such-adapter-xyz".into()),
        ..GpuOptions::default()
    })
    .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("no-such-adapter-xyz") && msg.contains("found:"),
        "{msg}"
    );
}

/// Versions forced in process through `D2VLA_KERNELS`'s grammar: the choice
/// follows, the report says who forced what, and an unknown family or
/// version is an error naming it and listing the known ones.
#[test]
fn versions_are_forced_through_with_choice_and_reported() {
    use d2vla::kernels::attention::AttentionVariant;
    use d2vla::kernels::GemmVariant;
    for b in backends() {
        let k = Kernels::new(b.gpu())
            .unwrap()
            .with_choice("gemm=rb16, attention=portable,norm_fusion=apart,mha_keys=32")
            .unwrap();
        let c = k.choice();
        assert_eq!(c.gemm, GemmVariant::RegisterBlocked, "{}", b.name);
        assert_eq!(c.gemm_block, Some(16));
        assert_eq!(c.attention, AttentionVariant::Portable);
        assert!(!c.fuse_norms);
        assert_eq!(c.mha.keys, 32);
        assert_eq!(tiny_gemm(&k), vec![-2., 3., -2., 7.5], "{}", b.name);
        let report = k.report();
        let line = |f: &str| report.iter().find(|c| c.family == f).unwrap().clone();
        assert_eq!(line("gemm").version, "rb16");
        assert!(line("gemm").why.contains("with_choice"), "{}", line("gemm"));
        assert_eq!(line("resize").version, "separable");
        assert!(!line("resize").why.contains("forced"), "{}", line("resize"));
        use d2vla::kernels::choice::{FAMILIES, SINGLE};
        assert_eq!(report.len(), FAMILIES.len() + SINGLE.len());
        assert_eq!(line("softmax").why, SINGLE[0].2);
        for (spec, words) in [
            ("gemm=sg2", ["gemm", "'sg2'", "rb16"]),
            ("attention=fast", ["attention", "'fast'", "portable"]),
            ("row_lanes=3", ["row_lanes", "'3'", "power of two"]),
            ("mha_rows=8", ["mha_rows", "'8'", "16 or 32"]),
            ("gpu=fast", ["'gpu'", "known", "attention_stats"]),
        ] {
            let e = Kernels::new(b.gpu())
                .unwrap()
                .with_choice(spec)
                .err()
                .unwrap_or_else(|| panic!("{spec} was accepted"))
                .to_string();
            for w in words {
                assert!(e.contains("D2VLA_KERNELS") && e.contains(w), "{spec}: {e}");
            }
        }
    }
}
