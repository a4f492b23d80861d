//! Tensor handle semantics: views share storage, casts, determinism across thread counts, errors.

use lgaa_tensor::{DType, Device, Tensor};

fn cpu() -> Device {
    Device::Cpu
}

#[test]
fn views_share_storage_and_never_copy() {
    let x = Tensor::arange(0.0, 24.0, 1.0, DType::F32, &cpu())
        .unwrap()
        .reshape(&[2, 3, 4])
        .unwrap();
    let views = [
        x.permute(&[2, 0, 1]).unwrap(),
        x.transpose(0, 2).unwrap(),
        x.narrow(2, 1, 2).unwrap(),
        x.narrow(1, 1, 1)
            .unwrap()
            .broadcast_to(&[5, 2, 3, 4])
            .unwrap(),
        x.reshape(&[6, 4]).unwrap(),
        x.unsqueeze(1).unwrap(),
        x.chunk(2, 2).unwrap()[1].clone(),
    ];
    for v in &views {
        assert!(v.same_storage(&x), "{v:?} copied");
    }
    // Values of a view equal the gathered values.
    let p = x.permute(&[2, 0, 1]).unwrap().to_vec::<f32>().unwrap();
    assert_eq!(&p[..6], &[0.0, 4.0, 8.0, 12.0, 16.0, 20.0]);
    // Reshape of a non-contiguous view copies (as torch reshape), contiguous() of a contiguous one does not.
    let t = x.transpose(1, 2).unwrap();
    assert!(!t.reshape(&[24]).unwrap().same_storage(&x));
    assert!(x.contiguous().unwrap().same_storage(&x));
}

#[test]
fn casts_round_to_nearest_even_and_truncate_to_ints() {
    let x = Tensor::from_vec(vec![1.0f64 + 2f64.powi(-11), 65504.0, -2.7, 3.5], &[4]).unwrap();
    let h = x.to_dtype(DType::F16).unwrap().to_vec::<f64>().unwrap();
    assert_eq!(h, vec![1.0, 65504.0, -2.69921875, 3.5]);
    let b = x.to_dtype(DType::BF16).unwrap().to_vec::<f64>().unwrap();
    assert_eq!(b[0], 1.0);
    assert_eq!(
        x.to_dtype(DType::I64).unwrap().to_vec::<i64>().unwrap(),
        vec![1, 65504, -2, 3]
    );
    // f32 → f16 through f32 is RNE on the f32 value.
    let f = Tensor::from_vec(vec![1.0f32 + 3.0 * 2f32.powi(-11)], &[1]).unwrap();
    assert_eq!(
        f.to_dtype(DType::F16).unwrap().to_vec::<f64>().unwrap(),
        vec![1.0 + 2f64.powi(-9)]
    );
}

#[test]
fn half_inputs_compute_in_f32_and_keep_their_dtype() {
    let x = Tensor::randn(5, 0.0, 1.0, &[4, 8], DType::F32, &cpu()).unwrap();
    let h = x.to_dtype(DType::BF16).unwrap();
    let y = h.exp().unwrap();
    assert_eq!(y.dtype(), DType::BF16);
    let w = h.matmul(&h.t().unwrap()).unwrap();
    assert_eq!(w.dtype(), DType::BF16);
    let reference = h
        .to_dtype(DType::F32)
        .unwrap()
        .exp()
        .unwrap()
        .to_dtype(DType::BF16)
        .unwrap();
    assert_eq!(
        y.to_vec::<f32>().unwrap(),
        reference.to_vec::<f32>().unwrap()
    );
}

/// A frozen weight held in f16/bf16 meets f32 activations: matmul, conv, elementwise, `where` and
/// `cat` widen it for that op and give exactly what the f32 copy of the same values gives, in f32;
/// pairs that do not mix (f32 with f64, floats with ints) are still errors.
#[test]
fn half_weights_widen_exactly_next_to_f32_operands() {
    let r =
        |seed, shape: &[usize]| Tensor::randn(seed, 0.0, 1.0, shape, DType::F32, &cpu()).unwrap();
    let same = |a: &Tensor, b: &Tensor| {
        assert_eq!(a.dtype(), DType::F32);
        assert_eq!(a.to_vec::<f32>().unwrap(), b.to_vec::<f32>().unwrap());
    };
    for half in [DType::BF16, DType::F16] {
        let x = r(1, &[6, 8]);
        let wh = r(2, &[5, 8]).to_dtype(half).unwrap();
        let wf = wh.to_dtype(DType::F32).unwrap();
        // A transposed half view, as Linear uses it.
        same(
            &x.matmul(&wh.t().unwrap()).unwrap(),
            &x.matmul(&wf.t().unwrap()).unwrap(),
        );
        same(
            &wh.matmul(&x.t().unwrap()).unwrap(),
            &wf.matmul(&x.t().unwrap()).unwrap(),
        );
        let img = r(3, &[2, 3, 7, 7]);
        let kh = r(4, &[4, 3, 3, 3]).to_dtype(half).unwrap();
        let bh = r(5, &[4]).to_dtype(half).unwrap();
        let (kf, bf) = (
            kh.to_dtype(DType::F32).unwrap(),
            bh.to_dtype(DType::F32).unwrap(),
        );
        let p = lgaa_tensor::Conv2dParams {
            padding: (1, 1),
            ..Default::default()
        };
        same(
            &img.conv2d(&kh, Some(&bh), p).unwrap(),
            &img.conv2d(&kf, Some(&bf), p).unwrap(),
        );
        let g = r(6, &[2, 4, 7, 7]);
        let (dx_h, _, _) =
            lgaa_tensor::ops::conv::conv2d_backward(&img, &kh, &g, p, (true, false, false))
                .unwrap();
        let (dx_f, _, _) =
            lgaa_tensor::ops::conv::conv2d_backward(&img, &kf, &g, p, (true, false, false))
                .unwrap();
        same(&dx_h.unwrap(), &dx_f.unwrap());
        let row = r(7, &[1, 8]).to_dtype(half).unwrap();
        let row_f = row.to_dtype(DType::F32).unwrap();
        same(
            &x.broadcast_mul(&row).unwrap(),
            &x.broadcast_mul(&row_f).unwrap(),
        );
        same(
            &row.broadcast_sub(&x).unwrap(),
            &row_f.broadcast_sub(&x).unwrap(),
        );
        let zero = Tensor::zeros(&[], DType::F32, &cpu()).unwrap();
        let mask = x.cmp(&zero, lgaa_tensor::CmpOp::Gt).unwrap();
        let full = row.broadcast_to(&[6, 8]).unwrap();
        same(
            &Tensor::where_cond(&mask, &x, &full).unwrap(),
            &Tensor::where_cond(&mask, &x, &row_f.broadcast_to(&[6, 8]).unwrap()).unwrap(),
        );
        same(
            &Tensor::cat(&[&x, &row], 0).unwrap(),
            &Tensor::cat(&[&x, &row_f], 0).unwrap(),
        );
        // Two half operands stay half.
        assert_eq!(wh.matmul(&wh.t().unwrap()).unwrap().dtype(), half);
    }
    let x64 = r(8, &[2, 2]).to_dtype(DType::F64).unwrap();
    assert!(r(9, &[2, 2]).matmul(&x64).is_err());
    let ids = Tensor::from_vec(vec![1u32, 2, 3, 4], &[2, 2]).unwrap();
    assert!(r(9, &[2, 2]).add(&ids).is_err());
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let a = Tensor::randn(11, 0.0, 1.0, &[300, 257], DType::F32, &cpu()).unwrap();
            let b = Tensor::rand(12, -1.0, 1.0, &[257, 190], DType::F32, &cpu()).unwrap();
            let c = a.matmul(&b).unwrap().tanh().unwrap();
            let s = c.sum(&[0], false).unwrap().softmax(0).unwrap();
            (
                a.to_vec::<f32>().unwrap(),
                c.to_vec::<f32>().unwrap(),
                s.to_vec::<f32>().unwrap(),
            )
        })
    };
    assert!(run(1) == run(2), "results changed with the thread count");
    assert!(run(2) == run(3), "results changed with the thread count");
}

#[test]
fn errors_name_the_op_shapes_and_dtypes() {
    let a = Tensor::zeros(&[2, 3], DType::F32, &cpu()).unwrap();
    let b = Tensor::zeros(&[4, 5], DType::F32, &cpu()).unwrap();
    let e = a.matmul(&b).unwrap_err().to_string();
    assert!(
        e.contains("matmul") && e.contains("[2, 3]") && e.contains("[4, 5]"),
        "{e}"
    );
    let e = a.add(&b).unwrap_err().to_string();
    assert!(e.contains("add") && e.contains("broadcast_add"), "{e}");
    let e = a.broadcast_add(&b).unwrap_err().to_string();
    assert!(e.contains("do not broadcast"), "{e}");
    let c = Tensor::zeros(&[2, 3], DType::F64, &cpu()).unwrap();
    let e = a.add(&c).unwrap_err().to_string();
    assert!(e.contains("f32") && e.contains("f64"), "{e}");
    let i = Tensor::zeros(&[2, 3], DType::I64, &cpu()).unwrap();
    let e = i.exp().unwrap_err().to_string();
    assert!(e.contains("exp") && e.contains("i64"), "{e}");
    let e = a.reshape(&[7]).unwrap_err().to_string();
    assert!(e.contains("reshape") && e.contains("[7]"), "{e}");
    let idx = Tensor::from_vec(vec![0i64, 5], &[2]).unwrap();
    let e = a.index_select(&idx, 1).unwrap_err().to_string();
    assert!(e.contains("index 5 out of range for size 3"), "{e}");
    let e = Tensor::from_vec(vec![1.0f32; 5], &[2, 3])
        .unwrap_err()
        .to_string();
    assert!(e.contains("5 elements") && e.contains("[2, 3]"), "{e}");
}

#[test]
fn in_place_access_only_for_uniquely_owned_storage() {
    let mut x = Tensor::zeros(&[4], DType::F32, &cpu()).unwrap();
    x.cpu_data_mut::<f32>().unwrap()[1] = 3.0;
    assert_eq!(x.to_vec::<f32>().unwrap(), vec![0.0, 3.0, 0.0, 0.0]);
    let view = x.clone();
    assert!(
        x.cpu_data_mut::<f32>().is_none(),
        "shared storage must not be written in place"
    );
    drop(view);
}
