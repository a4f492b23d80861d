//! `lgaa bench io`: reading a checkpoint-sized safetensors file and a 262k-splat `.ply` with our
//! readers (`lgaa_tensor::safetensors`: one memory map, zero-copy `Tensor`s over it) next to the
//! `safetensors` crate (the same map, `&[u8]` views), for the README's table of what the project
//! writes by hand. Two cases: `open` (map + header + every tensor's handle) and `read` (open, then
//! every element summed in f64, as a first use of all the weights would). For the crate, `read`
//! takes each view's bytes as f32 the way a user of it must when the view may be unaligned: a
//! copy into a `Vec<f32>`. One JSON line per case, with the CPU features the run had.

use crate::bench::median;
use lgaa_tensor::{safetensors as ours, DType, Device, Tensor};
use std::collections::BTreeMap;
use std::time::Instant;

fn time(runs: usize, mut f: impl FnMut() -> Result<f64, String>) -> Result<(f64, f64), String> {
    let check = f()?; // warm-up (the file is in the page cache for every timed run)
    let mut ts = vec![];
    for _ in 0..runs {
        let t = Instant::now();
        let v = f()?;
        ts.push(t.elapsed().as_secs_f64() * 1e3);
        if v != check {
            return Err(format!("results differ between runs: {v} vs {check}"));
        }
    }
    Ok((median(ts), check))
}

/// The x86-64 SIMD levels detected (what the kernels may dispatch to), or the architecture.
pub fn cpu_features() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let f = [
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
        ];
        let on: Vec<&str> = f.iter().filter(|(_, on)| *on).map(|(n, _)| *n).collect();
        format!("x86_64 {}", on.join(" "))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH.to_string()
    }
}

pub fn main(runs: usize) -> Result<(), String> {
    let e = |e: lgaa_tensor::Error| e.to_string();
    // 256 tensors of 1 MiB (f32): 256 MiB, the size of a mid-sized checkpoint's shard.
    let (count, elems) = (256usize, 1usize << 18);
    let dir = std::env::temp_dir().join(format!("lgaa-bench-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let path = dir.join("weights.safetensors");
    let tensors: Vec<(String, Tensor)> = (0..count)
        .map(|i| {
            let t = Tensor::rand(i as u64, -1.0, 1.0, &[elems], DType::F32, &Device::Cpu)?;
            Ok((format!("block.{i}.weight"), t))
        })
        .collect::<lgaa_tensor::Result<_>>()
        .map_err(e)?;
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    ours::save(&path, &refs, &BTreeMap::new()).map_err(e)?;
    let bytes = std::fs::metadata(&path).map_err(|e| e.to_string())?.len();
    let crate_open = |sum: bool| -> Result<f64, String> {
        let f = std::fs::File::open(&path).map_err(|e| e.to_string())?;
        // SAFETY: the benchmark's own file, not modified while mapped.
        let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| e.to_string())?;
        let st = safetensors::SafeTensors::deserialize(&map).map_err(|e| e.to_string())?;
        let mut total = 0.0f64;
        let mut views = st.tensors();
        views.sort_by(|a, b| a.0.cmp(&b.0)); // one summation order for both readers
        for (_, view) in views {
            if sum {
                let v: Vec<f32> = view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                total += v.iter().map(|&x| x as f64).sum::<f64>();
            } else {
                total += view.shape()[0] as f64;
            }
        }
        Ok(total)
    };
    let ours_open = |sum: bool| -> Result<f64, String> {
        let st = ours::load(&path).map_err(e)?;
        let mut total = 0.0f64;
        let mut names: Vec<&String> = st.tensors.keys().collect();
        names.sort();
        for t in names.into_iter().map(|n| &st.tensors[n]) {
            if sum {
                let v = t.cpu_data::<f32>("bench io").map_err(e)?;
                total += v.iter().map(|&x| x as f64).sum::<f64>();
            } else {
                total += t.shape()[0] as f64;
            }
        }
        Ok(total)
    };
    let features = cpu_features();
    for (case, sum) in [("safetensors_open", false), ("safetensors_read", true)] {
        let (o, vo) = time(runs, || ours_open(sum))?;
        let (c, vc) = time(runs, || crate_open(sum))?;
        if vo != vc {
            return Err(format!("{case}: ours read {vo}, the crate {vc}"));
        }
        println!(
            "{}",
            serde_json::json!({
                "case": case, "bytes": bytes, "tensors": count, "ours_ms": o,
                "safetensors_crate_ms": c, "ratio": o / c, "runs": runs, "cpu": features,
            })
        );
    }
    ply_case(&dir, runs, &features)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// Reading a 262,144-splat `.ply` (the 3DGS layout with our PBR properties, 21 floats a splat)
/// into per-property arrays: ours (`SplatAsset::read_ply`) next to `ply-rs-bw`, the maintained
/// fork of `ply-rs`, through its generic element maps (what its parser gives a caller).
fn ply_case(dir: &std::path::Path, runs: usize, features: &str) -> Result<(), String> {
    use lgaa_render::SplatAsset;
    let n = 1usize << 18;
    let f = |i: usize, k: usize| ((i * 7 + k * 13) % 101) as f32 / 101.0;
    let asset = SplatAsset {
        positions: (0..n).map(|i| [f(i, 0), f(i, 1), f(i, 2)]).collect(),
        quaternions: (0..n).map(|i| [1.0, f(i, 3), f(i, 4), f(i, 5)]).collect(),
        scales: (0..n).map(|i| [0.01 + f(i, 6), 0.01 + f(i, 7)]).collect(),
        opacity: (0..n).map(|i| 0.05 + 0.9 * f(i, 8)).collect(),
        colour: (0..n).map(|i| [f(i, 9), f(i, 10), f(i, 11)]).collect(),
        albedo: (0..n).map(|i| [f(i, 12), f(i, 13), f(i, 14)]).collect(),
        metallic: (0..n).map(|i| f(i, 15)).collect(),
        roughness: (0..n).map(|i| f(i, 16)).collect(),
    };
    let path = dir.join("splats.ply");
    asset.write_ply(&path).map_err(|e| e.to_string())?;
    let bytes = std::fs::metadata(&path).map_err(|e| e.to_string())?.len();
    let ours = || -> Result<f64, String> {
        let a = SplatAsset::read_ply(&path).map_err(|e| e.to_string())?;
        Ok(a.positions.iter().map(|p| p[0] as f64).sum())
    };
    let theirs = || -> Result<f64, String> {
        use ply_rs_bw::ply::{DefaultElement, Property};
        let file = std::fs::File::open(&path).map_err(|e| e.to_string())?;
        let mut r = std::io::BufReader::new(file);
        let ply = ply_rs_bw::parser::Parser::<DefaultElement>::new()
            .read_ply(&mut r)
            .map_err(|e| e.to_string())?;
        let vertices = ply.payload.get("vertex").ok_or("no vertex element")?;
        // The same per-property arrays ours returns, from the element maps.
        let mut columns: Vec<Vec<f32>> = (0..21)
            .map(|_| Vec::with_capacity(vertices.len()))
            .collect();
        let names = ply.header.elements["vertex"].properties.keys().cloned();
        let names: Vec<String> = names.collect();
        for v in vertices {
            for (c, name) in columns.iter_mut().zip(&names) {
                match v.get(name) {
                    Some(Property::Float(x)) => c.push(*x),
                    _ => return Err(format!("property {name} is not a float")),
                }
            }
        }
        Ok(columns[0].iter().map(|&x| x as f64).sum())
    };
    let (o, vo) = time(runs, ours)?;
    let (t, vt) = time(runs, theirs)?;
    if vo != vt {
        return Err(format!("ply_read: ours read Σx = {vo}, ply-rs-bw {vt}"));
    }
    println!(
        "{}",
        serde_json::json!({
            "case": "ply_read", "bytes": bytes, "splats": n, "ours_ms": o, "ply_rs_bw_ms": t,
            "ratio": o / t, "runs": runs, "cpu": features,
        })
    );
    Ok(())
}
