//! SSIM and the pixel losses against central finite differences in f64.

use lgaa_autodiff::{gradcheck, Var};
use lgaa_losses::{bce, bce_with_logits, l1, mse, ssim_loss, ssim_map, SsimVariant};
use lgaa_tensor::{DType, Device, Tensor};

fn rand(seed: u64, shape: &[usize]) -> Tensor {
    Tensor::rand(seed, 0.05, 0.95, shape, DType::F64, &Device::Cpu).unwrap()
}

#[test]
fn ssim_gradients_match_finite_differences_for_both_variants() {
    let (x, y) = (rand(1, &[1, 2, 7, 6]), rand(2, &[1, 2, 7, 6]));
    for v in [SsimVariant::Gs3d, SsimVariant::Kornia] {
        let r = gradcheck(|a| ssim_map(&a[0], &a[1], v), &[x.clone(), y.clone()], 1e-6).unwrap();
        assert!(r.worst_error < 1e-7, "{v:?} map: {r}");
        let r = gradcheck(
            |a| ssim_loss(&a[0], &a[1], v),
            &[x.clone(), y.clone()],
            1e-6,
        )
        .unwrap();
        assert!(r.worst_error < 1e-7, "{v:?} loss: {r}");
    }
}

#[test]
fn pixel_losses_match_finite_differences() {
    let (x, y) = (rand(3, &[2, 3, 4]), rand(4, &[2, 3, 4]));
    let w = Tensor::rand(5, 0.0, 2.0, &[2, 1, 4], DType::F64, &Device::Cpu).unwrap();
    type Loss<'a> = Box<dyn Fn(&[Var]) -> lgaa_tensor::Result<Var> + 'a>;
    let checks: Vec<(&str, Loss)> = vec![
        ("mse", Box::new(|a: &[Var]| mse(&a[0], &a[1], None))),
        (
            "mse_weighted",
            Box::new(|a: &[Var]| mse(&a[0], &a[1], Some(&w))),
        ),
        ("l1", Box::new(|a: &[Var]| l1(&a[0], &a[1], Some(&w)))),
        ("bce", Box::new(|a: &[Var]| bce(&a[0], &a[1], None))),
        (
            "bce_with_logits",
            Box::new(|a: &[Var]| bce_with_logits(&a[0].scale(8.0)?.add_scalar(-4.0)?, &a[1], None)),
        ),
    ];
    for (name, f) in checks {
        let r = gradcheck(f, &[x.clone(), y.clone()], 1e-6).unwrap();
        assert!(r.worst_error < 1e-7, "{name}: {r}");
    }
}

#[test]
fn bad_inputs_are_clear_errors() {
    let a = Var::constant(rand(6, &[1, 3, 8, 8]));
    let b = Var::constant(rand(7, &[1, 3, 8, 9]));
    let e = ssim_map(&a, &b, SsimVariant::Kornia)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ssim") && e.contains("[1, 3, 8, 9]"), "{e}");
    let e = mse(&a, &b, None).unwrap_err().to_string();
    assert!(e.contains("mse") && e.contains("[1, 3, 8, 9]"), "{e}");
    let p = Var::constant(Tensor::from_vec(vec![0.5f64, 1.5], &[2]).unwrap());
    let t = Var::constant(Tensor::from_vec(vec![0.0f64, 1.0], &[2]).unwrap());
    let e = bce(&p, &t, None).unwrap_err().to_string();
    assert!(e.contains("[0, 1]") && e.contains("1.5"), "{e}");
    let z = Tensor::zeros(&[2], DType::F64, &Device::Cpu).unwrap();
    assert!(mse(&p, &t, Some(&z))
        .unwrap_err()
        .to_string()
        .contains("weights sum to 0"));
}
