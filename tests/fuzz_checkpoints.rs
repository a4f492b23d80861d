//! Hostile PyTorch checkpoints and configs: thousands of mutations of the committed torch.save
//! fixtures (a plain dict, a Lightning-style state dict, a Lightning `.ckpt` with pickled
//! callbacks and optimizer objects) and of the shipped TOML configs give `Err` or a valid result,
//! never a panic, and never an allocation sized by a header rather than the file.
//!
//! A zip checks each entry's CRC, so edits of the raw archive mostly test the zip layer; the
//! pickle inside is also mutated on its own (and re-zipped with a valid CRC), which is where the
//! sizes, offsets, strides and globals live.

mod common;

use common::fixtures_dir;
use lgaa_models::checkpoint::{list_torch_objects, load_torch};
use lgaa_tensor::fuzz::{Campaign, LimitAlloc, Rng, ScratchDir, HUGE};
use lgaa_tensor::pickle;
use std::io::{Cursor, Read, Write};

#[global_allocator]
static ALLOC: LimitAlloc = LimitAlloc;

const SEEDS: [&str; 3] = [
    "models_ckpt_plain.pt",
    "models_ckpt_state_dict.pt",
    "models_ckpt_lightning.ckpt",
];

fn seed_files() -> Vec<Vec<u8>> {
    SEEDS
        .iter()
        .map(|n| std::fs::read(fixtures_dir().join(n)).unwrap())
        .collect()
}

/// Every entry of a zip, in order.
fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut z = zip::ZipArchive::new(Cursor::new(bytes)).unwrap();
    (0..z.len())
        .map(|i| {
            let mut f = z.by_index(i).unwrap();
            let mut b = vec![];
            f.read_to_end(&mut b).unwrap();
            (f.name().to_string(), b)
        })
        .collect()
}

fn rezip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, b) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(b).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// Overwrites the argument of an integer opcode (BININT, BININT1, BININT2, LONG1 of 8 bytes):
/// the storage sizes, offsets, shapes and strides of the tensors.
// `&mut Vec`: the signature of `fuzz::Structured`, which other edits need to resize.
#[allow(clippy::ptr_arg)]
fn huge_int(rng: &mut Rng, p: &mut Vec<u8>) -> Option<String> {
    let ops: Vec<usize> = (0..p.len().saturating_sub(9))
        .filter(|&i| matches!(p[i], b'J' | b'K' | b'M') || (p[i] == 0x8a && p[i + 1] == 8))
        .collect();
    if ops.is_empty() {
        return None;
    }
    let at = *rng.pick(&ops);
    let v = *rng.pick(HUGE);
    let (start, width) = match p[at] {
        b'J' => (at + 1, 4),
        b'K' => (at + 1, 1),
        b'M' => (at + 1, 2),
        _ => (at + 2, 8),
    };
    let v = if rng.below(2) == 0 {
        v
    } else {
        v.wrapping_neg()
    };
    p[start..start + width].copy_from_slice(&v.to_le_bytes()[..width]);
    Some(format!(
        "integer opcode at byte {at} = {v:#x} (truncated to {width} bytes)"
    ))
}

/// Renames a global to one the reader does not know (`os.system`, a user class, a tensor
/// subclass rebuild).
fn foreign_global(rng: &mut Rng, p: &mut Vec<u8>) -> Option<String> {
    let sites: Vec<usize> = (0..p.len().saturating_sub(6))
        .filter(|&i| &p[i..i + 6] == b"ctorch" || &p[i..i + 6] == b"ccolle")
        .collect();
    if sites.is_empty() {
        return None;
    }
    let at = *rng.pick(&sites) + 1;
    let module = at + p[at..].iter().position(|&b| b == b'\n')?;
    let end = module + 1 + p[module + 1..].iter().position(|&b| b == b'\n')?;
    let names: [&[u8]; 3] = [
        b"posix\nsystem",
        b"__main__\nEvil",
        b"torch._tensor\n_rebuild_from_type_v2",
    ];
    let to = *rng.pick(&names);
    p.splice(at..end, to.iter().copied());
    Some(format!(
        "global at byte {at} renamed to {:?}",
        String::from_utf8_lossy(to)
    ))
}

fn pickles() -> Vec<Vec<u8>> {
    seed_files()
        .iter()
        .flat_map(|b| unzip(b))
        .filter(|(n, _)| n.ends_with("data.pkl"))
        .map(|(_, b)| b)
        .collect()
}

#[test]
fn mutated_torch_pickles_are_rejected_without_panics() {
    let mut c = Campaign::new("torch pickle", pickles());
    c.cases = 6000;
    c.structured = vec![&huge_int, &foreign_global];
    let r = c.run(0.3, |b| {
        let strict = pickle::load(b, lgaa_models::checkpoint::TORCH_GLOBALS, "fuzz.pkl");
        let inert = pickle::load_inert(b, lgaa_models::checkpoint::TORCH_GLOBALS, "fuzz.pkl");
        if let Err(e) = &inert {
            assert!(e.to_string().contains("fuzz.pkl"), "{e}");
        }
        // Every global the strict reader accepts is accepted by the inert one too.
        assert!(strict.is_err() || inert.is_ok());
        inert.is_ok()
    });
    eprintln!("torch pickle: {r:?}");
}

/// Loads a checkpoint both ways; Ok only if both accept it (listing reads no storage, so it may
/// accept what loading refuses, never the reverse).
fn read_checkpoint(path: &std::path::Path, bytes: &[u8]) -> bool {
    std::fs::write(path, bytes).unwrap();
    let shown = path.display().to_string();
    let listed = list_torch_objects(path);
    let loaded = load_torch(path);
    for e in [listed.as_ref().err(), loaded.as_ref().err()]
        .into_iter()
        .flatten()
    {
        assert!(e.to_string().contains(&shown), "{e}");
    }
    assert!(
        loaded.is_err() || listed.is_ok(),
        "loaded but could not list"
    );
    if let (Ok(l), Ok(t)) = (&listed, &loaded) {
        assert_eq!(l.tensors.len(), t.len());
        for (k, v) in t {
            v.to_vec_f64().unwrap_or_else(|e| panic!("{k}: {e}"));
        }
    }
    loaded.is_ok()
}

#[test]
fn mutated_torch_zip_checkpoints_are_rejected_without_panics() {
    let dir = ScratchDir::new("zip");
    let path = dir.path().join("fuzz.ckpt");
    let seeds = seed_files();
    let archives: Vec<Vec<(String, Vec<u8>)>> = seeds.iter().map(|s| unzip(s)).collect();
    // Mutate the pickle inside, then re-zip it with a valid CRC.
    let inner = |rng: &mut Rng, data: &mut Vec<u8>| -> Option<String> {
        let mut entries = archives[rng.below(archives.len())].clone();
        let (name, pkl) = entries.iter_mut().find(|(n, _)| n.ends_with("data.pkl"))?;
        let what = match rng.below(3) {
            0 => huge_int(rng, pkl)?,
            1 => foreign_global(rng, pkl)?,
            _ => lgaa_tensor::fuzz::mutate(rng, pkl, 0).to_string(),
        };
        let what = format!("{name}: {what}");
        *data = rezip(&entries);
        Some(what)
    };
    let mut c = Campaign::new("torch zip", seeds);
    c.cases = 3000;
    c.structured = vec![&inner];
    let r = c.run(0.5, |b| read_checkpoint(&path, b));
    eprintln!("torch zip: {r:?}");
}

#[test]
fn mutated_configs_are_rejected_without_panics() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let seeds: Vec<Vec<u8>> = ["tiny.toml", "paper.toml"]
        .iter()
        .map(|n| std::fs::read(root.join(n)).unwrap())
        .collect();
    let mut c = Campaign::new("config toml", seeds);
    c.cases = 3000;
    let r = c.run(0.5, |b| {
        let Ok(text) = std::str::from_utf8(b) else {
            return false;
        };
        let r = lgaa_train::config::from_toml::<lgaa_train::config_lgaa::TrainConfig>(
            text,
            "fuzz.toml",
            &[],
        );
        if let Err(e) = &r {
            assert!(e.to_string().contains("fuzz.toml"), "{e}");
        }
        r.is_ok()
    });
    eprintln!("config toml: {r:?}");
}
