//! Samples, the prefetching loader and broken data, on small synthetic datasets.

mod common;

use std::sync::{Arc, Mutex};

use common::{view_files, Scratch};
use lgaa_data::dataset::{epoch_order, Buffer, Dataset, DatasetConfig};
use lgaa_data::gobjaverse::Object;
use lgaa_data::loader::{Loader, LoaderConfig};
use lgaa_data::synth::{self, SynthConfig};

const RES: usize = 16;

fn config(root: &std::path::Path, index: bool) -> DatasetConfig {
    let mut cfg = DatasetConfig::new(root);
    if index {
        cfg.index = Some(root.join("index.json"));
    }
    cfg.captions = Some(root.join("captions.json"));
    cfg.view.resolution = 8;
    cfg.seed = 3;
    cfg
}

fn write(root: &std::path::Path, objects: usize, tar: bool) -> synth::SynthSummary {
    let cfg = SynthConfig {
        tar,
        ..SynthConfig::new(objects, RES, 21)
    };
    synth::write_dataset_with(root, &cfg, &mut |_, _| {}).unwrap()
}

#[test]
fn samples_are_deterministic_orthogonal_and_identical_from_folders_and_tars() {
    let (dirs, tars) = (Scratch::new("folders"), Scratch::new("tars"));
    let summary = write(dirs.path(), 3, false);
    write(tars.path(), 3, true);
    let ds = Dataset::open(config(dirs.path(), true)).unwrap();
    assert_eq!(ds.ids(), summary.ids.as_slice());
    assert_eq!(
        Dataset::open(config(dirs.path(), false)).unwrap().ids(),
        ds.ids(),
        "directory scan = index"
    );
    let ds_tar = Dataset::open(config(tars.path(), false)).unwrap();
    assert_eq!(ds_tar.ids(), ds.ids(), "tar scan = index");

    let a = ds.sample(0, 1).unwrap();
    let b = ds.sample(0, 1).unwrap();
    let t = ds_tar.sample(0, 1).unwrap();
    assert_eq!(a.view_indices(), b.view_indices());
    assert_eq!(a.view_indices(), t.view_indices());
    for ((va, vb), vt) in a.views.iter().zip(&b.views).zip(&t.views) {
        assert_eq!(va.rgb, vb.rgb);
        assert_eq!(va.rgb, vt.rgb, "tar and folder must decode identically");
        assert_eq!(va.depth, vt.depth);
    }
    let v = a.view_indices();
    assert!(
        v[0] < 6 && v[1] == v[0] + 6 && v[2] == v[0] + 12 && v[3] == v[0] + 18,
        "{v:?}"
    );
    assert!(
        a.caption.as_deref().is_some_and(|c| c.starts_with("a ")),
        "caption {:?}",
        a.caption
    );
    assert!(a.background.iter().all(|c| (0.0..1.0).contains(c)));
    // Another epoch draws other views or another background.
    let c = ds.sample(1, 1).unwrap();
    assert!(c.view_indices() != v || c.background != a.background);

    // Background compositing: where alpha = 0, RGB and albedo are the background colour.
    for view in &a.views {
        for (i, &al) in view.alpha.data.iter().enumerate() {
            if al == 0.0 {
                assert_eq!(&view.rgb.data[3 * i..3 * i + 3], &a.background);
                assert_eq!(&view.albedo.data[3 * i..3 * i + 3], &a.background);
            }
        }
    }
    assert_eq!(a.tensor(Buffer::Rgb).unwrap().shape(), &[8, 3, 8, 8]);
    assert_eq!(a.tensor(Buffer::Input).unwrap().shape(), &[4, 3, 8, 8]);
    assert_eq!(a.tensor(Buffer::Depth).unwrap().shape(), &[8, 1, 8, 8]);
    assert_eq!(
        a.tensor(Buffer::Input).unwrap().to_vec::<f32>().unwrap()[..192],
        a.tensor(Buffer::Rgb).unwrap().to_vec::<f32>().unwrap()[..192]
    );
}

#[test]
fn grid_distortion_changes_only_the_network_inputs() {
    let dir = Scratch::new("distort");
    write(dir.path(), 2, false);
    let mut cfg = config(dir.path(), true);
    cfg.grid_distortion = Some(0.5);
    cfg.grid_distortion_prob = 1.0;
    cfg.view.resolution = RES;
    let warped = Dataset::open(cfg.clone()).unwrap();
    cfg.grid_distortion = None;
    let plain_full = Dataset::open(cfg).unwrap();
    let (p, w) = (
        plain_full.sample(0, 0).unwrap(),
        warped.sample(0, 0).unwrap(),
    );
    assert!(w.distorted && !p.distorted);
    for (vp, vw) in p.views.iter().zip(&w.views) {
        assert_eq!(vp.rgb, vw.rgb, "supervision must stay undistorted");
    }
    assert!(
        p.inputs.iter().zip(&w.inputs).any(|(a, b)| a != b),
        "inputs must be warped"
    );
}

#[test]
fn loader_order_is_deterministic_whatever_the_worker_count() {
    let dir = Scratch::new("loader");
    write(dir.path(), 5, false);
    let ds = Arc::new(Dataset::open(config(dir.path(), true)).unwrap());
    let run = |workers, capacity| -> Vec<(String, Vec<usize>)> {
        let cfg = LoaderConfig {
            workers,
            capacity,
            ..LoaderConfig::default()
        };
        Loader::new(ds.clone(), 2, cfg)
            .map(|s| s.map(|s| (s.id.clone(), s.view_indices())).unwrap())
            .collect()
    };
    let one = run(1, 1);
    assert_eq!(one, run(3, 2));
    let expected: Vec<String> = epoch_order(5, 3, 2)
        .into_iter()
        .map(|i| ds.ids()[i].clone())
        .collect();
    assert_eq!(
        one.iter().map(|(id, _)| id.clone()).collect::<Vec<_>>(),
        expected
    );
    // Dropping a loader mid-epoch stops its workers (the test would hang otherwise).
    let mut l = Loader::new(
        ds.clone(),
        0,
        LoaderConfig {
            workers: 2,
            capacity: 1,
            ..LoaderConfig::default()
        },
    );
    assert!(l.next().unwrap().is_ok());
    drop(l);
}

/// Overwrites every `_nd.exr` of an object with an RGB-only EXR (no depth channel).
fn strip_depth(files: &[std::path::PathBuf]) {
    for p in files {
        let img = image::open(p).unwrap().to_rgb32f();
        image::DynamicImage::ImageRgb32F(img)
            .save_with_format(p, image::ImageFormat::OpenExr)
            .unwrap();
    }
}

#[test]
fn broken_objects_are_skipped_with_warnings_naming_the_file_and_counted() {
    let dir = Scratch::new("broken");
    let summary = write(dir.path(), 5, false);
    let root = dir.path();
    let ids = &summary.ids;
    // 0: missing view files.
    for p in view_files(root, &ids[0], ".png") {
        std::fs::remove_file(p).unwrap();
    }
    // 1: truncated albedo PNGs.
    for p in view_files(root, &ids[1], "_albedo.png") {
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    }
    // 2: EXRs without the depth channel.
    strip_depth(&view_files(root, &ids[2], "_nd.exr"));
    // 3: NaN cameras (as Python's json.dump writes them).
    for p in view_files(root, &ids[3], ".json") {
        let text = std::fs::read_to_string(&p).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let o = &v["origin"];
        std::fs::write(&p, text.replace(&format!("{}", o[0]), "NaN")).unwrap();
    }
    let ds = Arc::new(Dataset::open(config(root, true)).unwrap());
    let expect = [
        (0, ".png", "cannot read"),
        (1, "_albedo.png", "cannot decode"),
        (2, "_nd.exr", "no A channel"),
        (3, ".json", "JSON"),
    ];
    for (k, suffix, what) in expect {
        let e = ds.sample(0, k).unwrap_err().to_string();
        assert!(
            e.contains(&ids[k]) && e.contains(suffix) && e.contains(what),
            "object {k}: error should name the {suffix} file and say {what:?}: {e}"
        );
    }

    let warnings = Arc::new(Mutex::new(Vec::<String>::new()));
    let sink = warnings.clone();
    let cfg = LoaderConfig {
        workers: 2,
        capacity: 1,
        max_skip_fraction: 0.9,
        warn: Arc::new(move |m| sink.lock().unwrap().push(m.to_string())),
        skipped_before: 0,
    };
    let mut loader = Loader::new(ds.clone(), 0, cfg.clone());
    let got: Vec<_> = loader.by_ref().collect();
    assert_eq!(got.len(), 1, "only the intact object is yielded");
    assert_eq!(got[0].as_ref().unwrap().id, ids[4]);
    let report = loader.report();
    assert_eq!((report.seen, report.skipped), (5, 4));
    let w = warnings.lock().unwrap().clone();
    assert_eq!(w.len(), 5, "4 skips and the epoch summary: {w:?}");
    assert!(w[4].contains("skipped 4 of 5"), "{}", w[4]);
    for (k, suffix, _) in expect {
        assert!(
            w.iter().any(|m| m.contains(&ids[k]) && m.contains(suffix)),
            "no warning names {} {suffix}: {w:?}",
            ids[k]
        );
    }

    // Above the allowed fraction the loader stops with an error instead of training on.
    let strict = LoaderConfig {
        max_skip_fraction: 0.5,
        ..cfg
    };
    let results: Vec<_> = Loader::new(ds, 0, strict).collect();
    let err = results
        .iter()
        .find_map(|r| r.as_ref().err())
        .expect("an error once 3 of 5 are skipped")
        .to_string();
    assert!(err.contains("skipped") && err.contains("0.5"), "{err}");
    assert!(results.last().unwrap().is_err(), "the error ends the epoch");
}

#[test]
fn nan_normals_and_too_small_depths_are_masked_out() {
    let dir = Scratch::new("nan");
    let summary = write(dir.path(), 1, false);
    let id = &summary.ids[0];
    let p = &view_files(dir.path(), id, "_nd.exr")[2];
    let mut img = image::open(p).unwrap().to_rgba32f();
    // Find two object pixels; poison one normal and one depth.
    let obj: Vec<(u32, u32)> = img
        .enumerate_pixels()
        .filter(|(_, _, px)| px.0[3] > 0.0)
        .map(|(x, y, _)| (x, y))
        .take(2)
        .collect();
    assert_eq!(obj.len(), 2);
    img.get_pixel_mut(obj[0].0, obj[0].1).0[0] = f32::NAN;
    img.get_pixel_mut(obj[1].0, obj[1].1).0[3] = 0.3; // < ‖origin‖ − 0.867 for distances ≥ 1.4
    image::DynamicImage::ImageRgba32F(img)
        .save_with_format(p, image::ImageFormat::OpenExr)
        .unwrap();
    let view = Object::open(dir.path(), id, &[2])
        .unwrap()
        .read_view(
            2,
            &lgaa_data::ViewConfig {
                resolution: RES,
                mr_srgb: false,
            },
        )
        .unwrap();
    let (x0, y0) = (obj[0].0 as usize, obj[0].1 as usize);
    let (x1, y1) = (obj[1].0 as usize, obj[1].1 as usize);
    assert!(view.normal.data.iter().all(|v| v.is_finite()));
    assert_eq!(view.normal.pixel(x0, y0), &[0.0, 0.0, 0.0]);
    assert_eq!(view.normal_mask.get(x0, y0, 0), 0.0);
    assert_eq!(view.depth.get(x1, y1, 0), 0.0);
    assert_eq!(view.depth_mask.get(x1, y1, 0), 0.0);
}

#[test]
fn keep_list_and_captions_by_instance_id() {
    let dir = Scratch::new("filter");
    let summary = write(dir.path(), 3, false);
    let keep = dir.path().join("keep.txt");
    std::fs::write(
        &keep,
        format!("{}\n\n{}\nnot/there\n", summary.ids[2], summary.ids[0]),
    )
    .unwrap();
    let caps = dir.path().join("caps.json");
    let inst = summary.ids[2].rsplit('/').next().unwrap();
    std::fs::write(
        &caps,
        serde_json::json!({ inst: "by instance" }).to_string(),
    )
    .unwrap();
    let mut cfg = config(dir.path(), true);
    cfg.filter = Some(keep);
    cfg.captions = Some(caps.clone());
    let ds = Dataset::open(cfg.clone()).unwrap();
    assert_eq!(
        ds.ids(),
        &[summary.ids[0].clone(), summary.ids[2].clone()],
        "index order, filtered"
    );
    assert_eq!(ds.caption(&summary.ids[2]), Some("by instance"));
    assert_eq!(ds.caption(&summary.ids[0]), None);
    std::fs::write(&caps, "[1, 2]").unwrap();
    let e = Dataset::open(cfg)
        .err()
        .expect("captions must be an object")
        .to_string();
    assert!(e.contains("caps.json") && e.contains("JSON object"), "{e}");
}
