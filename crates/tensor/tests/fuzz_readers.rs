//! Hostile safetensors files: thousands of mutations of files written by our writer (every dtype,
//! metadata) and of a committed torch-written fixture give `Err` naming the file or tensors whose
//! bytes lie inside the file, never a panic or an allocation sized by the header.

use lgaa_tensor::fuzz::{Campaign, LimitAlloc, Rng, ScratchDir, HUGE_TEXT};
use lgaa_tensor::{safetensors, Tensor};
use std::collections::BTreeMap;

#[global_allocator]
static ALLOC: LimitAlloc = LimitAlloc;

fn ours(dir: &std::path::Path) -> Vec<u8> {
    let p = dir.join("seed.safetensors");
    let a = Tensor::from_vec((0..12).map(|i| i as f32 * 0.5).collect(), &[3, 4]).unwrap();
    let b = Tensor::from_vec(vec![1e-3f64, -2.0], &[2]).unwrap();
    let c = Tensor::from_vec(vec![7u32, 8, 9], &[3, 1]).unwrap();
    let d = Tensor::from_vec(vec![-5i64], &[]).unwrap();
    let e = a.to_dtype(lgaa_tensor::DType::BF16).unwrap();
    let meta = BTreeMap::from([("format".to_string(), "pt".to_string())]);
    safetensors::save(
        &p,
        &[("a", &a), ("b", &b), ("c", &c), ("d", &d), ("e", &e)],
        &meta,
    )
    .unwrap();
    std::fs::read(&p).unwrap()
}

/// Header length and parsed JSON header of a valid file.
fn header(b: &[u8]) -> Option<(usize, serde_json::Map<String, serde_json::Value>)> {
    let n = u64::from_le_bytes(b.get(..8)?.try_into().ok()?) as usize;
    let v: serde_json::Value = serde_json::from_slice(b.get(8..8usize.checked_add(n)?)?).ok()?;
    Some((n, v.as_object()?.clone()))
}

/// Rewrites one tensor's shape or data_offsets entry (huge, negative, off by one, wrong rank) and
/// re-serialises the header, fixing or not fixing the header length.
fn edit_header(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
    let (n, mut h) = header(data)?;
    let names: Vec<String> = h.keys().filter(|k| *k != "__metadata__").cloned().collect();
    if names.is_empty() {
        return None;
    }
    let name = rng.pick(&names).clone();
    let info = h.get_mut(&name)?.as_object_mut()?;
    let field = *rng.pick(&["shape", "data_offsets", "dtype"]);
    let what;
    if field == "dtype" {
        let dt = *rng.pick(&["F32", "F64", "BF16", "I64", "U8", "BOOL", "F8_E4M3", ""]);
        info.insert("dtype".into(), dt.into());
        what = format!("`{name}`.dtype = {dt}");
    } else {
        let arr = info.get_mut(field)?.as_array_mut()?;
        let text = *rng.pick(HUGE_TEXT);
        let v: serde_json::Value = serde_json::from_str(text).ok()?;
        match rng.below(3) {
            0 if !arr.is_empty() => {
                let i = rng.below(arr.len());
                arr[i] = v;
            }
            1 => arr.push(v),
            _ => {
                arr.pop();
            }
        }
        what = format!("`{name}`.{field} = {arr:?}");
    }
    let mut text = serde_json::to_vec(&h).ok()?;
    let fix = rng.below(4) != 0;
    if fix {
        while text.len() < n {
            text.push(b' ');
        }
    }
    let len = if fix { text.len() } else { n };
    let mut out = (len as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(&data[8 + n..]);
    *data = out;
    Some(format!(
        "{what} (header length {})",
        if fix { "fixed" } else { "kept" }
    ))
}

#[test]
fn mutated_safetensors_files_are_rejected_without_panics() {
    let scratch = ScratchDir::new("safetensors");
    let dir = scratch.path();
    let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/models_ckpt_expected.safetensors");
    let seeds = vec![ours(dir), std::fs::read(fixture).unwrap()];
    let focus = seeds
        .iter()
        .filter_map(|s| header(s))
        .map(|(n, _)| n + 8)
        .max()
        .unwrap();
    let path = dir.join("fuzz.safetensors");
    let mut c = Campaign::new("safetensors", seeds);
    c.cases = 4000;
    c.focus = focus;
    c.structured = vec![&edit_header];
    let r = c.run(0.5, |bytes| {
        std::fs::write(&path, bytes).unwrap();
        match safetensors::load(&path) {
            Ok(st) => {
                for (k, t) in &st.tensors {
                    t.to_vec_f64().unwrap_or_else(|e| panic!("{k}: {e}"));
                }
                true
            }
            Err(e) => {
                assert!(e.to_string().contains("fuzz.safetensors"), "{e}");
                false
            }
        }
    });
    eprintln!("safetensors: {r:?}");
}
