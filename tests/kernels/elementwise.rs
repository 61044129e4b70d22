//! Elementwise add, in-place add and (scaled) copies with offsets against
//! their f64 references on every backend: odd counts and offsets (scalar
//! version), multiples of 4 (vec4 version), more workgroups than one grid
//! dimension holds, and the argument errors.

use crate::common;

use common::{assert_close, backends, Rng};
use d2vla::kernels::elementwise as ew;
use d2vla::kernels::{run, DType, Error, Tensor};

// One f32 rounding of an exact f64 result: half an ulp, 2⁻²⁴ relative.
// Copies with scale 1 must be exact.
const RTOL: f64 = 6.0e-8;

fn as_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

#[test]
fn add_and_add_inplace_match_reference() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &n) in [1usize, 3, 255, 257, 1000, 1024, 4097].iter().enumerate() {
            let mut rng = Rng::new(1 + i as u64);
            let a = rng.vec(n, 10.0);
            let c = rng.vec(n, 1.0);
            let shape = [n];
            let at = Tensor::from_f32(gpu, &shape, &a).unwrap();
            let ct = Tensor::from_f32(gpu, &shape, &c).unwrap();
            let out = Tensor::from_f32(gpu, &shape, &vec![f32::NAN; n]).unwrap();
            run(gpu, &[&ew::add(k, &at, &ct, &out).unwrap()]).unwrap();
            let want = ew::add_reference(&a, &c);
            assert_close(
                &format!("{} add n={n}", b.name),
                &out.to_vec(gpu).unwrap(),
                &want,
                0.0,
                RTOL,
            );
            // Twice in place: a + 2c, checked against the GPU's own first sum
            // so that each step is one rounding.
            let once = at.to_vec(gpu).unwrap();
            assert_eq!(once, a, "add must not write its inputs");
            let add = ew::add_inplace(k, &at, &ct).unwrap();
            run(gpu, &[&add]).unwrap();
            let step1 = at.to_vec(gpu).unwrap();
            assert_close(
                &format!("{} add_inplace n={n}", b.name),
                &step1,
                &want,
                0.0,
                RTOL,
            );
            run(gpu, &[&add]).unwrap();
            let want2 = ew::add_reference(&step1, &c);
            assert_close(
                &format!("{} add_inplace twice n={n}", b.name),
                &at.to_vec(gpu).unwrap(),
                &want2,
                0.0,
                RTOL,
            );
        }
    }
}

#[test]
fn copies_with_offsets_match_reference() {
    // (src len, src offset, dst len, dst offset, n, scale)
    let cases = [
        (10, 0, 10, 0, 10, 1.0),
        (100, 3, 50, 7, 37, 1.0),
        (4096, 1024, 8192, 2048, 2048, 1.0),
        (4096, 1028, 8192, 2052, 1000, 45.254833),
        (1000, 999, 1, 0, 1, -0.5),
        (300, 17, 700, 400, 283, 0.125),
        (64, 0, 64, 0, 0, 1.0),
    ];
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        for (i, &(ns, so, nd, dof, n, scale)) in cases.iter().enumerate() {
            let mut rng = Rng::new(20 + i as u64);
            let src = rng.vec(ns, 3.0);
            let dst = rng.vec(nd, 1.0);
            let st = Tensor::from_f32(gpu, &[ns], &src).unwrap();
            let dt = Tensor::from_f32(gpu, &[nd], &dst).unwrap();
            run(
                gpu,
                &[&ew::scaled_copy(k, &st, so, &dt, dof, n, scale).unwrap()],
            )
            .unwrap();
            let want = ew::copy_reference(&src, so, &dst, dof, n, scale);
            let what = format!("{} copy {n} from {so} to {dof} scale {scale}", b.name);
            let got = dt.to_vec(gpu).unwrap();
            if scale == 1.0 {
                assert_eq!(as_f64(&got), want, "{what}: a plain copy is exact");
            } else {
                assert_close(&what, &got, &want, 0.0, RTOL);
            }
        }
        // 2-D tensors are flat storage: copy row 2 of a [5, 9] into row 0 of a [3, 9].
        let src: Vec<f32> = (0..45).map(|i| i as f32).collect();
        let st = Tensor::from_f32(gpu, &[5, 9], &src).unwrap();
        let dt = Tensor::zeros(gpu, &[3, 9], DType::F32).unwrap();
        run(gpu, &[&ew::copy(k, &st, 18, &dt, 0, 9).unwrap()]).unwrap();
        let got = dt.to_vec(gpu).unwrap();
        assert_eq!(&got[..9], &src[18..27], "{}: row copy", b.name);
        assert!(
            got[9..].iter().all(|&v| v == 0.0),
            "{}: copy wrote past its range",
            b.name
        );
    }
}

#[test]
fn add_folds_onto_a_second_grid_dimension() {
    for b in backends() {
        let (k, gpu) = (&b.kernels, b.gpu());
        // An odd count runs the scalar version, one value per invocation:
        // this many values need more workgroups than one dimension holds.
        let max = gpu.limits().max_compute_workgroups_per_dimension as usize;
        let n = max * ew::WORKGROUP_SIZE as usize + 3;
        let mut rng = Rng::new(99);
        let a = rng.vec(n, 1.0);
        let c = rng.vec(n, 1.0);
        let at = Tensor::from_f32(gpu, &[n], &a).unwrap();
        let ct = Tensor::from_f32(gpu, &[n], &c).unwrap();
        let out = Tensor::zeros(gpu, &[n], DType::F32).unwrap();
        let d = ew::add(k, &at, &ct, &out).unwrap();
        assert!(
            d.workgroups()[1] > 1,
            "{}: expected a 2-D grid, got {:?}",
            b.name,
            d.workgroups()
        );
        run(gpu, &[&d]).unwrap();
        assert_close(
            &format!("{} add n={n}", b.name),
            &out.to_vec(gpu).unwrap(),
            &ew::add_reference(&a, &c),
            0.0,
            RTOL,
        );
    }
}

#[test]
fn elementwise_rejects_bad_arguments() {
    // Holds the first backend (see common::backends) throughout.
    let b = common::first_backend();
    let (k, gpu) = (&b.kernels, b.gpu());
    let a = Tensor::zeros(gpu, &[4, 8], DType::F32).unwrap();
    let c = Tensor::zeros(gpu, &[4, 8], DType::F32).unwrap();
    let flat = Tensor::zeros(gpu, &[32], DType::F32).unwrap();
    let ids = Tensor::from_u32(gpu, &[32], &[0; 32]).unwrap();
    let weight = Tensor::weight(gpu, [4, 7], DType::F32, &[0.0; 28]).unwrap();
    assert!(matches!(
        ew::add(k, &a, &c, &flat),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(ew::add(k, &a, &c, &a), Err(Error::Invalid { .. })));
    assert!(matches!(
        ew::add_inplace(k, &a, &a),
        Err(Error::Invalid { .. })
    ));
    assert!(matches!(
        ew::add_inplace(k, &flat, &ids),
        Err(Error::DType { .. })
    ));
    assert!(matches!(
        ew::copy(k, &weight, 0, &flat, 0, 4),
        Err(Error::Invalid { .. })
    ));
    assert!(matches!(
        ew::copy(k, &a, 30, &flat, 0, 3),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        ew::copy(k, &a, 0, &flat, 30, 3),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        ew::copy(k, &a, usize::MAX, &flat, 0, 3),
        Err(Error::Shape { .. })
    ));
    assert!(matches!(
        ew::copy(k, &a, 0, &a, 16, 8),
        Err(Error::Invalid { .. })
    ));
    assert!(ew::copy(k, &a, 29, &flat, 0, 3).is_ok());
}
