//! The GPU context: adapters from the environment or an application's own
//! device, and wgpu failures turned into errors that leave things usable.

mod common;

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
