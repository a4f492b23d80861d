//! The DDIM sampler and classifier-free guidance against diffusers' `DDIMScheduler`
//! (tests/reference/ddim_reference.py): timesteps for every spacing, single steps (η = 0, 0.5, 1;
//! epsilon, v and sample prediction) and whole guided sampling runs driven by a fixed pseudo model.
//! Everything in f64. Tolerances (worst element `|ours − ref| / (|ref| + 0.01·max|ref|)`):
//! 1e-9 for steps and whole runs. The runs step on ldm's float64 ᾱ table (the fixture's
//! `alphas_cumprod_f64`, computed there in plain Python so that it is the same on every CPU), which
//! our `NoiseSchedule::default` must reproduce; diffusers' own float32 table (`alphas_cumprod`)
//! differs from it by a relative 1e-5 at most.

mod common;

use common::compare;
use lgaa_models::{guided, Ddim, DdimConfig, NoiseSchedule, Prediction, TimestepSpacing};
use lgaa_tensor::{safetensors, Result, Tensor};
use std::collections::BTreeMap;

struct Fixture {
    t: BTreeMap<String, Tensor>,
    runs: serde_json::Value,
    model: serde_json::Value,
}

fn fixture() -> Fixture {
    let st = safetensors::load(common::fixtures_dir().join("ddim.safetensors")).unwrap();
    let meta: serde_json::Value = serde_json::from_str(&st.metadata["config"]).unwrap();
    let s = &meta["scheduler"];
    // The fixture's scheduler is the one DdimConfig::sd21 + NoiseSchedule::default describe.
    assert_eq!(s["num_train_timesteps"], 1000);
    assert_eq!(s["beta_schedule"], "scaled_linear");
    assert_eq!(s["beta_start"], 0.00085);
    assert_eq!(s["beta_end"], 0.012);
    assert_eq!(s["steps_offset"], 1);
    assert_eq!(s["set_alpha_to_one"], false);
    assert_eq!(s["timestep_spacing"], "leading");
    Fixture {
        t: st.tensors,
        runs: meta["runs"].clone(),
        model: meta["model"].clone(),
    }
}

fn prediction(s: &str) -> Prediction {
    match s {
        "epsilon" => Prediction::Epsilon,
        "v_prediction" => Prediction::VPrediction,
        "sample" => Prediction::Sample,
        _ => panic!("unknown prediction {s}"),
    }
}

/// NoiseSchedule with the fixture's stepping table (betas unused by DDIM).
fn fixture_schedule(f: &Fixture) -> NoiseSchedule {
    let a = f.t["alphas_cumprod_f64"].to_vec_f64().unwrap();
    NoiseSchedule {
        betas: vec![0.0; a.len()],
        alphas_cumprod: a,
    }
}

#[test]
fn timesteps_match_diffusers_for_every_spacing() {
    let f = fixture();
    let mut n_checked = 0;
    for (k, v) in &f.t {
        let Some(rest) = k.strip_prefix("timesteps/") else {
            continue;
        };
        let (spacing, n) = rest.split_once('/').unwrap();
        let mut cfg = DdimConfig::sd21(n.parse().unwrap());
        cfg.spacing = match spacing {
            "leading" => TimestepSpacing::Leading,
            "trailing" => TimestepSpacing::Trailing,
            "linspace" => TimestepSpacing::Linspace,
            _ => panic!("{k}"),
        };
        let d = Ddim::new(NoiseSchedule::default(), cfg).unwrap();
        let want: Vec<usize> = v
            .to_vec::<i64>()
            .unwrap()
            .into_iter()
            .map(|t| t as usize)
            .collect();
        assert_eq!(d.timesteps(), &want[..], "{k}");
        n_checked += 1;
    }
    assert_eq!(n_checked, 21);
}

#[test]
fn schedule_matches_diffusers_alphas_cumprod() {
    let f = fixture();
    let theirs = f.t["alphas_cumprod"].to_vec_f64().unwrap();
    let ours = NoiseSchedule::default().alphas_cumprod;
    assert_eq!(ours.len(), theirs.len());
    let worst = ours
        .iter()
        .zip(&theirs)
        .map(|(a, b)| (a - b).abs() / b)
        .fold(0.0f64, f64::max);
    assert!(worst < 1e-5, "relative ᾱ gap {worst:.2e}");
}

#[test]
fn schedule_matches_the_float64_reference_table() {
    let f = fixture();
    let theirs = fixture_schedule(&f).alphas_cumprod;
    let ours = NoiseSchedule::default().alphas_cumprod;
    assert_eq!(ours.len(), theirs.len());
    for (t, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        assert!(
            (a - b).abs() <= 1e-15 * b,
            "ᾱ_{t}: ours {a:e}, reference {b:e}"
        );
    }
}

fn run_config(f: &Fixture, name: &str) -> (DdimConfig, f64) {
    let r = &f.runs[name];
    let mut cfg = DdimConfig::sd21(r["steps"].as_u64().unwrap() as usize);
    cfg.eta = r["eta"].as_f64().unwrap();
    cfg.prediction = prediction(r["prediction"].as_str().unwrap());
    (cfg, r["guidance"].as_f64().unwrap())
}

#[test]
fn every_step_matches_diffusers() {
    let f = fixture();
    let mut fails = vec![];
    let names: Vec<String> = f.runs.as_object().unwrap().keys().cloned().collect();
    assert_eq!(names.len(), 5);
    for name in &names {
        let (cfg, _) = run_config(&f, name);
        let d = Ddim::new(fixture_schedule(&f), cfg).unwrap();
        for (i, &t) in d.timesteps().iter().enumerate() {
            let g = |what: &str| &f.t[&format!("run/{name}/{what}/{i}")];
            let z = f.t.get(&format!("run/{name}/z/{i}"));
            let s = d.step(g("out"), t, g("x"), z).unwrap();
            fails.extend(compare(
                &format!("{name} step {i} (t = {t}) prev"),
                &s.prev_sample,
                g("prev"),
                1e-9,
            ));
            fails.extend(compare(
                &format!("{name} step {i} pred_original"),
                &s.pred_original,
                g("pred_original"),
                1e-9,
            ));
        }
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

/// `a_c · tanh(x) + sin(t/97 + φ_c) · base_c` on a batch `[uncond; cond]` (the doubled batch of
/// classifier-free guidance).
fn pseudo_model(f: &Fixture) -> impl FnMut(&Tensor, usize) -> Result<Tensor> + '_ {
    let coef = |which: &str| {
        let p = f.model[which].as_array().unwrap();
        (p[0].as_f64().unwrap(), p[1].as_f64().unwrap())
    };
    let (au, pu) = coef("uncond");
    let (ac, pc) = coef("cond");
    move |x2: &Tensor, t: usize| {
        let n = x2.shape()[0] / 2;
        let part = |x: &Tensor, a: f64, phi: f64, base: &Tensor| -> Result<Tensor> {
            x.tanh()?
                .scale(a)?
                .add(&base.scale((t as f64 / 97.0 + phi).sin())?)
        };
        let u = part(&x2.narrow(0, 0, n)?, au, pu, &f.t["base_uncond"])?;
        let c = part(&x2.narrow(0, n, n)?, ac, pc, &f.t["base_cond"])?;
        Tensor::cat(&[&u, &c], 0)
    }
}

/// Whole guided sampling runs on our schedule (which equals the runs' table, see above).
fn guided_runs(tol: f64) {
    let f = fixture();
    let mut fails = vec![];
    for name in f.runs.as_object().unwrap().keys() {
        let (cfg, scale) = run_config(&f, name);
        let d = Ddim::new(NoiseSchedule::default(), cfg).unwrap();
        let steps = d.timesteps().len();
        // Record the latent the model sees at every step: the trajectory.
        let mut seen: Vec<Tensor> = vec![];
        let mut model = guided(scale, pseudo_model(&f));
        let x0 = d
            .sample_with_noise(
                &f.t[&format!("run/{name}/x_T")],
                0,
                |x, t| {
                    seen.push(x.clone());
                    model(x, t)
                },
                |i, _| Ok(f.t[&format!("run/{name}/z/{i}")].clone()),
            )
            .unwrap();
        assert_eq!(seen.len(), steps);
        for (i, x) in seen.iter().enumerate() {
            fails.extend(compare(
                &format!("{name} x at step {i}"),
                x,
                &f.t[&format!("run/{name}/x/{i}")],
                tol,
            ));
        }
        fails.extend(compare(
            &format!("{name} final"),
            &x0,
            &f.t[&format!("run/{name}/final")],
            tol,
        ));
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn guided_sampling_on_our_schedule_reproduces_diffusers_trajectories() {
    guided_runs(1e-9);
}

#[test]
fn bad_inputs_are_clear_errors() {
    let d = Ddim::new(
        NoiseSchedule::default(),
        DdimConfig {
            eta: 0.5,
            ..DdimConfig::sd21(10)
        },
    )
    .unwrap();
    let x = Tensor::zeros(
        &[1, 4, 2, 2],
        lgaa_tensor::DType::F64,
        &lgaa_tensor::Device::Cpu,
    )
    .unwrap();
    let e = d.step(&x, 901, &x, None).unwrap_err().to_string();
    assert!(e.contains("variance noise"), "{e}");
    let y = Tensor::zeros(
        &[1, 4, 2, 3],
        lgaa_tensor::DType::F64,
        &lgaa_tensor::Device::Cpu,
    )
    .unwrap();
    assert!(d.step(&y, 901, &x, None).is_err());
    assert!(Ddim::new(NoiseSchedule::default(), DdimConfig::sd21(0)).is_err());
    let mut bad = guided(2.0, |x: &Tensor, _| Ok(x.narrow(0, 0, 1)?.clone()));
    let e = bad(&x, 901).unwrap_err().to_string();
    assert!(e.contains("doubled batch"), "{e}");
}
