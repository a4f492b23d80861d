//! The conformance suite: every engine op, forward and backward, from one list of cases (the
//! fixtures `tests/reference/ops_reference.py` writes from torch CPU) on every device — the CPU,
//! wgpu, and wgpu opened with a 16 KiB per-binding limit (so tensors past it take the split
//! paths) — against torch and, on a device, against the CPU's result for the same case. Outputs
//! and the gradients with respect to every input under a random upstream gradient.
//!
//! Error measure per element: `|ours − torch| / (|torch| + 0.01·max|torch|)`, so tiny reference values
//! are judged against the tensor's scale. Tolerances: f64 1e-10, f32 1e-5 (per-op overrides below;
//! wgpu's own below those). Cases a device cannot run are counted, not skipped silently: f64
//! (wgpu stores no f64) — their f32 twins run there.

use lgaa_autodiff::Var;
use lgaa_tensor::ops::reduce::ReduceOp;
use lgaa_tensor::wgpu::WgpuDevice;
use lgaa_tensor::{
    safetensors, BinaryOp, CmpOp, Conv2dParams, ConvTranspose2dParams, DType, Device, Error,
    PadMode, Pool2dParams, Result, Tensor, UnaryOp,
};
use serde_json::Value;
use std::sync::OnceLock;

mod common;
use common::{compare, fixtures_dir};

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|x| x.as_u64().map(|x| x as usize))
                .collect()
        })
        .unwrap_or_default()
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64()
        .unwrap_or_else(|| panic!("fixture arg `{k}` missing in {v}"))
}

fn pair(v: &Value, k: &str) -> (usize, usize) {
    let p = usizes(&v[k]);
    (p[0], p[1])
}

/// Runs fixture op `op` on `xs` (the Rust mirror of the lambda in ops_reference.py).
pub fn run_op(op: &str, a: &Value, xs: &[Var], raw: &[Tensor]) -> Result<Var> {
    let unary = |u: UnaryOp| xs[0].unary(u);
    let binary = |b: BinaryOp| xs[0].broadcast_binary(&xs[1], b);
    let reduce = |r: ReduceOp| {
        xs[0].reduce(
            r,
            &usizes(&a["axes"]),
            a["keepdim"].as_bool().unwrap_or(false),
        )
    };
    match op {
        "neg" => unary(UnaryOp::Neg),
        "abs" => unary(UnaryOp::Abs),
        "exp" => unary(UnaryOp::Exp),
        "log" => unary(UnaryOp::Log),
        "sqrt" => unary(UnaryOp::Sqrt),
        "rsqrt" => unary(UnaryOp::Rsqrt),
        "sin" => unary(UnaryOp::Sin),
        "cos" => unary(UnaryOp::Cos),
        "tanh" => unary(UnaryOp::Tanh),
        "sigmoid" => unary(UnaryOp::Sigmoid),
        "relu" => unary(UnaryOp::Relu),
        "silu" => unary(UnaryOp::Silu),
        "gelu" => unary(UnaryOp::GeluErf),
        "gelu_tanh" => unary(UnaryOp::GeluTanh),
        "softplus" => unary(UnaryOp::Softplus {
            beta: f(a, "beta"),
            threshold: f(a, "threshold"),
        }),
        "clamp" => unary(UnaryOp::Clamp {
            lo: f(a, "lo"),
            hi: f(a, "hi"),
        }),
        "powf" => unary(UnaryOp::Powf(f(a, "e"))),
        "sign" => unary(UnaryOp::Sign),
        "add_scalar" => unary(UnaryOp::AddScalar(f(a, "s"))),
        "mul_scalar" => unary(UnaryOp::MulScalar(f(a, "s"))),
        "add" => binary(BinaryOp::Add),
        "sub" => binary(BinaryOp::Sub),
        "mul" => binary(BinaryOp::Mul),
        "div" => binary(BinaryOp::Div),
        "maximum" => binary(BinaryOp::Maximum),
        "minimum" => binary(BinaryOp::Minimum),
        "pow" => binary(BinaryOp::Pow),
        "cmp" => {
            let c = match a["cmp"].as_str().unwrap_or("") {
                "eq" => CmpOp::Eq,
                "ne" => CmpOp::Ne,
                "lt" => CmpOp::Lt,
                "le" => CmpOp::Le,
                "gt" => CmpOp::Gt,
                _ => CmpOp::Ge,
            };
            Ok(Var::constant(
                raw[0].cmp(&raw[1], c)?.to_dtype(raw[0].dtype())?,
            ))
        }
        "where" => Var::where_cond(&raw[0], &xs[1], &xs[2]),
        "masked_fill" => xs[0].masked_fill(&raw[1], f(a, "value")),
        "sum" => reduce(ReduceOp::Sum),
        "mean" => reduce(ReduceOp::Mean),
        "max" => reduce(ReduceOp::Max),
        "min" => reduce(ReduceOp::Min),
        "var" => reduce(ReduceOp::Var {
            unbiased: a["unbiased"].as_bool().unwrap_or(true),
        }),
        "logsumexp" => reduce(ReduceOp::LogSumExp),
        "argmax" => Ok(Var::constant(
            raw[0]
                .argmax(f(a, "axis") as usize, false)?
                .to_dtype(DType::F64)?,
        )),
        "softmax" => xs[0].softmax(f(a, "axis") as usize),
        "log_softmax" => xs[0].log_softmax(f(a, "axis") as usize),
        "matmul" => xs[0].matmul(&xs[1]),
        "permute" => xs[0].permute(&usizes(&a["dims"]))?.contiguous(),
        "reshape" => xs[0].reshape(&usizes(&a["shape"])),
        "narrow" => xs[0].narrow(
            f(a, "dim") as usize,
            f(a, "start") as usize,
            f(a, "len") as usize,
        ),
        "broadcast_to" => xs[0].broadcast_to(&usizes(&a["shape"])),
        "cat" => Var::cat(&xs.iter().collect::<Vec<_>>(), f(a, "dim") as usize),
        "stack" => Var::stack(&xs.iter().collect::<Vec<_>>(), f(a, "dim") as usize),
        "index_select" => xs[0].index_select(&raw[1], f(a, "dim") as usize),
        "gather" => xs[0].gather(&raw[1], f(a, "dim") as usize),
        "scatter_add" => xs[0].scatter_add(&raw[1], &xs[2], f(a, "dim") as usize),
        "conv2d" => {
            let p = Conv2dParams {
                stride: pair(a, "stride"),
                padding: pair(a, "padding"),
                dilation: pair(a, "dilation"),
                groups: f(a, "groups") as usize,
            };
            xs[0].conv2d(&xs[1], xs.get(2), p)
        }
        "conv_transpose2d" => {
            let p = ConvTranspose2dParams {
                stride: pair(a, "stride"),
                padding: pair(a, "padding"),
                output_padding: pair(a, "output_padding"),
                dilation: pair(a, "dilation"),
                groups: f(a, "groups") as usize,
            };
            xs[0].conv_transpose2d(&xs[1], xs.get(2), p)
        }
        "max_pool2d" => xs[0].max_pool2d(Pool2dParams {
            kernel: pair(a, "kernel"),
            stride: pair(a, "stride"),
            padding: pair(a, "padding"),
        }),
        "avg_pool2d" => xs[0].avg_pool2d(
            Pool2dParams {
                kernel: pair(a, "kernel"),
                stride: pair(a, "stride"),
                padding: pair(a, "padding"),
            },
            a["count_include_pad"].as_bool().unwrap_or(true),
        ),
        "upsample_nearest2x" => xs[0].upsample_nearest2x(),
        "resize_bilinear" => xs[0].resize_bilinear(f(a, "out_h") as usize, f(a, "out_w") as usize),
        "pad2d" => {
            let p = usizes(&a["pad"]);
            let mode = match a["mode"].as_str() {
                Some("reflect") => PadMode::Reflect,
                Some("replicate") => PadMode::Replicate,
                _ => PadMode::Zero,
            };
            xs[0].pad2d(p[0], p[1], p[2], p[3], mode)
        }
        "group_norm" => {
            xs[0].group_norm(f(a, "groups") as usize, xs.get(1), xs.get(2), f(a, "eps"))
        }
        "layer_norm" => xs[0].layer_norm(
            f(a, "normalized_len") as usize,
            xs.get(1),
            xs.get(2),
            f(a, "eps"),
        ),
        "sdpa" => Var::sdpa(
            &xs[0],
            &xs[1],
            &xs[2],
            f(a, "scale"),
            a["causal"].as_bool().unwrap_or(false),
        ),
        other => Err(Error::arg(
            "torch_parity",
            format!("fixture op `{other}` has no Rust mirror"),
        )),
    }
}

/// The devices every case runs on.
#[derive(Clone, Copy, Debug)]
enum Dev {
    Cpu,
    Wgpu,
    /// wgpu with a 16 KiB per-binding limit.
    WgpuSmall,
}

const DEVICES: [Dev; 3] = [Dev::Cpu, Dev::Wgpu, Dev::WgpuSmall];

impl Dev {
    fn device(self) -> Device {
        static SMALL: OnceLock<WgpuDevice> = OnceLock::new();
        match self {
            Dev::Cpu => Device::Cpu,
            Dev::Wgpu => Device::wgpu().expect("a wgpu adapter (CI installs lavapipe)"),
            Dev::WgpuSmall => Device::Wgpu(
                SMALL
                    .get_or_init(|| {
                        WgpuDevice::with_binding_limit(16 * 1024)
                            .expect("a wgpu adapter (CI installs lavapipe)")
                    })
                    .clone(),
            ),
        }
    }
}

/// A fixture input on `dev`: an integer index as u32 (the index dtype every backend stores),
/// moved explicitly.
fn on_device(t: &Tensor, dev: &Device) -> Tensor {
    let t = if dev.is_cpu() || t.dtype().is_float() {
        t.clone()
    } else {
        t.to_dtype(DType::U32).unwrap()
    };
    t.to_device(dev).unwrap()
}

/// The bound on a device: the CPU's, or wgpu's f32 kernels' where looser (its transcendental
/// functions and summation orders differ from torch's in the last bits).
fn device_tolerance(op: &str, dtype: &str, dev: Dev) -> f64 {
    let cpu = tolerance(op, dtype);
    match dev {
        Dev::Cpu => cpu,
        Dev::Wgpu | Dev::WgpuSmall => cpu.max(wgpu_tolerance(op)),
    }
}

fn wgpu_tolerance(op: &str) -> f64 {
    match op {
        // The backward's Σ g·y along the axis runs in f32 on the device (f64 on the CPU).
        "softmax" | "log_softmax" => 5e-5,
        _ => 1e-5,
    }
}

/// Cases whose tensors the 16 KiB device cannot hold and the op cannot split (attention splits
/// along batch and heads only, not along one head's keys): refused there with an error naming
/// the limit, which is what is checked instead. `wgpu_split.rs` covers attention past the limit.
const CANNOT_SPLIT_AT_16_KIB: &[&str] = &["sdpa_cross_f32"];

fn tolerance(op: &str, dtype: &str) -> f64 {
    match (op, dtype) {
        (_, "float64") => 1e-10,
        // torch sums f32 with a different (cascade) order than our f64 accumulation.
        // Attention sums exp-weighted terms over hundreds of keys (and its exp is a polynomial kernel).
        ("sdpa", "float32") => 5e-5,
        (
            "var" | "logsumexp" | "softmax" | "log_softmax" | "matmul" | "conv2d"
            | "conv_transpose2d" | "group_norm" | "layer_norm",
            "float32",
        ) => 2e-5,
        _ => 1e-5,
    }
}

/// Checks every case of one fixture family; returns the failures. `expected` is the number of cases
/// `tests/reference/ops_reference.py` writes for the family: a fixture that lost cases (or a
/// metadata list the loop misreads) fails instead of passing on what is left.
/// One case's output and the gradients of `Σ out·up` for the inputs it differentiates, evaluated
/// on `device` and brought back to the host.
struct Eval {
    out: Tensor,
    grads: Vec<(usize, Option<Tensor>)>,
}

fn eval(st: &safetensors::SafeTensors, c: &Value, device: &Device) -> Result<Eval> {
    let name = c["name"].as_str().unwrap();
    let views = c["views"].as_array().cloned().unwrap_or_default();
    let mut raw = vec![];
    for i in 0.. {
        let Ok(t) = st.get(&format!("{name}/in{i}")) else {
            break;
        };
        let t = on_device(t, device);
        raw.push(match views.get(i) {
            Some(p) if !p.is_null() => t.permute(&usizes(p))?,
            _ => t,
        });
    }
    let grad = c["grad"].as_bool() == Some(true);
    let xs: Vec<Var> = raw
        .iter()
        .map(|t| match t.dtype().is_float() && grad {
            true => Var::param(t.clone()),
            false => Var::constant(t.clone()),
        })
        .collect();
    let out = run_op(c["op"].as_str().unwrap(), &c["args"], &xs, &raw)?;
    let host = |t: &Tensor| t.to_device(&Device::Cpu);
    let mut grads = vec![];
    if grad {
        let up = Var::constant(on_device(st.get(&format!("{name}/up"))?, device));
        let g = out.mul(&up)?.sum_all()?.backward()?;
        for (i, x) in xs.iter().enumerate().filter(|(_, x)| x.is_param()) {
            grads.push((i, g.get(x).map(host).transpose()?));
        }
    }
    Ok(Eval {
        out: host(out.value())?,
        grads,
    })
}

/// Checks every case of one fixture family on `dev`; returns the failures. `expected` is the
/// number of cases `tests/reference/ops_reference.py` writes for the family: a fixture that lost
/// cases (or a metadata list the loop misreads) fails instead of passing on what is left.
fn check_family(family: &str, expected: usize, dev: Dev) -> Vec<String> {
    let device = dev.device();
    let path = fixtures_dir().join(format!("ops_{family}.safetensors"));
    let st = safetensors::load(&path)
        .unwrap_or_else(|e| panic!("{e} (run tests/reference/ops_reference.py)"));
    let cases: Value = serde_json::from_str(&st.metadata["cases"]).expect("cases metadata");
    let cases = cases.as_array().expect("cases list");
    let mut failures = vec![];
    let (mut n, mut skipped, mut refused) = (0, 0, 0);
    for c in cases {
        let name = c["name"].as_str().unwrap();
        let (op, dtype) = (c["op"].as_str().unwrap(), c["dtype"].as_str().unwrap());
        if dtype == "float64" && !device.is_cpu() {
            skipped += 1;
            continue;
        }
        let ours = match eval(&st, c, &device) {
            Ok(e) => e,
            Err(e)
                if matches!(dev, Dev::WgpuSmall)
                    && CANNOT_SPLIT_AT_16_KIB.contains(&name)
                    && e.to_string().contains("max_storage_buffer_binding_size")
                    && e.to_string().contains("cannot split") =>
            {
                refused += 1;
                continue;
            }
            Err(e) => {
                failures.push(format!("{name} on {dev:?}: {e}"));
                continue;
            }
        };
        if matches!(dev, Dev::WgpuSmall) && CANNOT_SPLIT_AT_16_KIB.contains(&name) {
            failures.push(format!("{name} on {dev:?}: ran, but is listed as refused"));
        }
        n += 1;
        let tol = device_tolerance(op, dtype, dev);
        // On a device, the CPU's result for the same case is a second reference.
        let cpu = match dev {
            Dev::Cpu => None,
            _ => Some(eval(&st, c, &Device::Cpu).expect("the case runs on the CPU")),
        };
        let check = |what: String, t: &Tensor, torch: &Tensor, cpu: Option<&Tensor>| {
            let vs_torch = compare(&format!("{what} on {dev:?}"), t, torch, tol);
            let vs_cpu =
                cpu.and_then(|c| compare(&format!("{what} on {dev:?} vs the CPU"), t, c, tol));
            vs_torch.into_iter().chain(vs_cpu)
        };
        let expect = st.get(&format!("{name}/out")).unwrap();
        failures.extend(check(
            format!("{name} output"),
            &ours.out,
            expect,
            cpu.as_ref().map(|e| &e.out),
        ));
        // Every input we differentiate has torch's gradient in the fixture (zeros where torch
        // had none), and ours.
        for (k, (i, g)) in ours.grads.iter().enumerate() {
            let Ok(expect) = st.get(&format!("{name}/grad{i}")) else {
                failures.push(format!("{name}: the fixture has no grad{i}"));
                continue;
            };
            let Some(g) = g else {
                failures.push(format!("{name} on {dev:?}: no gradient for input {i}"));
                continue;
            };
            let cpu_g = cpu.as_ref().and_then(|e| e.grads[k].1.as_ref());
            failures.extend(check(format!("{name} grad{i}"), g, expect, cpu_g));
        }
    }
    println!(
        "{family} on {dev:?}: {n} cases checked, {skipped} not run (f64 off the CPU), {refused} \
         refused by name (past the binding limit), {} failures",
        failures.len()
    );
    if n == 0 {
        failures.push(format!("{family} on {dev:?}: no case ran"));
    }
    if cases.len() != expected {
        failures.push(format!(
            "{family}: the fixture lists {} cases, ops_reference.py writes {expected}",
            cases.len()
        ));
    }
    failures
}

fn assert_family(family: &str, expected: usize) {
    let f: Vec<String> = DEVICES
        .iter()
        .flat_map(|&d| check_family(family, expected, d))
        .collect();
    assert!(
        f.is_empty(),
        "{} {family} cases differ from torch:\n{}",
        f.len(),
        f.join("\n")
    );
}

#[test]
fn elementwise_ops_match_torch() {
    assert_family("elementwise", 70);
}

#[test]
fn reductions_and_softmax_match_torch() {
    assert_family("reduce", 113);
}

#[test]
fn matmul_matches_torch() {
    assert_family("matmul", 9);
}

#[test]
fn shape_and_index_ops_match_torch() {
    assert_family("shape", 10);
}

#[test]
fn conv_pool_resample_pad_match_torch() {
    assert_family("conv", 33);
}

#[test]
fn norms_and_attention_match_torch() {
    assert_family("norm", 14);
}
