//! The `.npy` reader against arrays NumPy wrote (tests/reference/mesh_npy_reference.py): C and
//! Fortran order, float32 little-endian and float64 big-endian, values equal to the safetensors
//! copies NumPy's values were stored in; bad files give errors naming the file.

use lgaa_mesh::npy;
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures")
}

fn expected(name: &str) -> (Vec<usize>, Vec<f64>) {
    let t = lgaa_tensor::safetensors::load(fixtures().join("mesh_npy.safetensors")).unwrap();
    let v = t.get(name).unwrap();
    (v.shape().to_vec(), v.to_vec_f64().unwrap())
}

#[test]
fn numpy_arrays_read_back_in_c_order() {
    for (file, key) in [
        ("mesh_npy_c_f4.npy", "c_f4"),
        ("mesh_npy_f_f8.npy", "f_f8"),
        ("mesh_npy_sphere.npy", "sphere"),
    ] {
        let a = npy::read(fixtures().join(file)).unwrap();
        let (shape, want) = expected(key);
        assert_eq!(a.shape, shape, "{file}");
        assert_eq!(a.data.len(), want.len(), "{file}");
        for (i, (g, w)) in a.data.iter().zip(&want).enumerate() {
            // f32 values exactly; the f64 file rounds to f32.
            assert_eq!(*g, *w as f32, "{file}: element {i}");
        }
    }
}

#[test]
fn bad_npy_files_are_errors_naming_the_file() {
    let dir = std::env::temp_dir().join(format!("lgaa-npy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = std::fs::read(fixtures().join("mesh_npy_c_f4.npy")).unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("notnpy.npy", b"hello world, not numpy".to_vec(), "magic"),
        (
            "truncated.npy",
            good[..good.len() - 3].to_vec(),
            "bytes of data",
        ),
        ("header.npy", good[..40].to_vec(), "header"),
        (
            "int.npy",
            {
                let mut b = good.clone();
                let at = b.windows(3).position(|w| w == b"<f4").unwrap();
                b[at + 1] = b'i';
                b
            },
            "expected float32 or float64",
        ),
    ];
    for (name, bytes, what) in cases {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        let e = npy::read(&p).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(what), "{name}: {e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
