//! Mesh PLY files: our writer's output reads back exactly; files written by trimesh (ascii and
//! binary) and plyfile (big-endian, ushort colours, polygons, an extra element), stored with the
//! arrays they hold by `tests/reference/mesh_hull_reference.py`, read as those arrays; corrupt files give errors that
//! name the file and the element at fault.

use glam::DVec3;
use lgaa_mesh::ply::{read_mesh, read_mesh_from, write_mesh, write_mesh_to};
use lgaa_mesh::TriMesh;
use lgaa_tensor::safetensors;
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures")
}

fn octahedron(colours: bool) -> TriMesh {
    let v = [
        DVec3::X,
        DVec3::Y,
        DVec3::NEG_X,
        DVec3::NEG_Y,
        DVec3::Z * 1.25,
        DVec3::NEG_Z * std::f64::consts::PI,
    ];
    let mut faces = Vec::new();
    for k in 0..4u32 {
        faces.push([k, (k + 1) % 4, 4]);
        faces.push([(k + 1) % 4, k, 5]);
    }
    TriMesh {
        vertices: v
            .iter()
            .map(|p| *p + DVec3::new(0.1, -1e-17, 3.0))
            .collect(),
        faces,
        // Multiples of 1/255, so the uchar encoding is exact.
        colors: colours.then(|| {
            (0..6)
                .map(|i| [i as f32 * 40.0 / 255.0, 1.0, (255 - 7 * i) as f32 / 255.0])
                .collect()
        }),
    }
}

#[test]
fn written_mesh_reads_back_exactly_and_the_write_is_atomic() {
    let dir = std::env::temp_dir().join(format!("lgaa-mesh-ply-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for colours in [false, true] {
        let m = octahedron(colours);
        let path = dir.join(format!("mesh_{colours}.ply"));
        write_mesh(&path, &m).unwrap();
        let back = read_mesh(&path).unwrap();
        assert_eq!(back, m, "colours: {colours}");
    }
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("tmp"))
        .collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
    // A failed write leaves neither the target nor a temporary file.
    let mut bad = octahedron(false);
    bad.faces[3][1] = 6;
    let target = dir.join("bad.ply");
    let e = write_mesh(&target, &bad).unwrap_err().to_string();
    assert!(e.contains("face 3") && e.contains("6"), "{e}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 2);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn written_header_is_the_documented_layout() {
    let mut buf = Vec::new();
    write_mesh_to(&mut buf, &octahedron(true)).unwrap();
    let end = buf.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = String::from_utf8(buf[..end].to_vec()).unwrap();
    let lines: Vec<&str> = header
        .lines()
        .filter(|l| !l.starts_with("comment"))
        .collect();
    assert_eq!(
        lines,
        [
            "ply",
            "format binary_little_endian 1.0",
            "element vertex 6",
            "property double x",
            "property double y",
            "property double z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "element face 8",
            "property list uchar int vertex_indices",
            "end_header"
        ]
    );
    // 6 vertices of 3 doubles + 3 bytes, 8 faces of 1 + 3·4 bytes.
    assert_eq!(buf.len() - end, 6 * 27 + 8 * 13);
}

#[test]
fn ply_files_of_trimesh_and_plyfile_read_as_their_arrays() {
    let st = safetensors::load(fixtures().join("mesh_hull.safetensors"))
        .unwrap_or_else(|e| panic!("{e} (run tests/reference/mesh_hull_reference.py)"));
    for file in [
        "mesh_trimesh_ascii.ply",
        "mesh_trimesh_binary.ply",
        "mesh_plyfile_quads.ply",
    ] {
        let bytes: Vec<u8> = st
            .get(&format!("ply/{file}/bytes"))
            .unwrap()
            .to_vec::<i64>()
            .unwrap()
            .into_iter()
            .map(|b| b as u8)
            .collect();
        let m = read_mesh_from(&mut &bytes[..], file).unwrap_or_else(|e| panic!("{e}"));
        let get = |k: &str| {
            st.get(&format!("ply/{file}/{k}"))
                .unwrap()
                .to_vec::<f64>()
                .unwrap()
        };
        let v = get("vertices");
        assert_eq!(m.vertices.len() * 3, v.len(), "{file}: vertex count");
        for (i, p) in m.vertices.iter().enumerate() {
            // Positions are `float` in these files: the same f32 whoever parses them.
            assert_eq!(
                p.to_array(),
                [v[3 * i], v[3 * i + 1], v[3 * i + 2]],
                "{file}: vertex {i}"
            );
        }
        let faces: Vec<i64> = st
            .get(&format!("ply/{file}/faces"))
            .unwrap()
            .to_vec::<i64>()
            .unwrap();
        let ours: Vec<i64> = m.faces.iter().flatten().map(|&i| i as i64).collect();
        assert_eq!(ours, faces, "{file}: faces");
        let c = get("colors");
        let mc = m
            .colors
            .as_ref()
            .unwrap_or_else(|| panic!("{file}: no colours"));
        for (i, (a, b)) in mc.as_flattened().iter().zip(&c).enumerate() {
            assert!(
                (*a as f64 - b).abs() <= 1e-7,
                "{file}: colour {i}: {a} vs {b}"
            );
        }
        assert_eq!(mc.len() * 3, c.len());
    }
}

fn err_of(bytes: &[u8]) -> String {
    read_mesh_from(&mut &bytes[..], "x.ply")
        .unwrap_err()
        .to_string()
}

const ASCII_HEAD: &str = "ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\nproperty float y\nproperty float z\nelement face 13\nproperty list uchar int vertex_indices\nend_header\n";

#[test]
fn corrupt_files_give_errors_naming_the_file_and_the_element() {
    // Index out of range, in face 12 of an ascii file.
    let mut s = ASCII_HEAD.to_string();
    for i in 0..10 {
        s.push_str(&format!("{i} 0 {}\n", i * i));
    }
    for f in 0..13 {
        s.push_str(if f == 12 { "3 0 1 99\n" } else { "3 0 1 2\n" });
    }
    assert_eq!(
        err_of(s.as_bytes()),
        "x.ply: face 12: vertex index 99 out of range (10 vertices)"
    );
    // Too few values on a line.
    let short = s.replacen("3 0 1 2\n", "3 0 1\n", 1);
    let e = err_of(short.as_bytes());
    assert!(e.starts_with("x.ply: face 0:"), "{e}");
    // Truncated binary body.
    let mut buf = Vec::new();
    write_mesh_to(&mut buf, &octahedron(true)).unwrap();
    let e = err_of(&buf[..buf.len() - 5]);
    assert!(
        e.contains("x.ply: face 7") && e.contains("end of file"),
        "{e}"
    );
    let body = buf.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let e = err_of(&buf[..body + 50]);
    assert!(
        e.contains("x.ply: vertex") && e.contains("end of file"),
        "{e}"
    );
    // Header faults.
    let cases: [(&[u8], &str); 8] = [
        (b"plx\n", "not a PLY file"),
        (b"ply\nformat binary_middle_endian 1.0\n", "header line 2: unknown format"),
        (b"ply\nformat ascii 1.0\nproperty float x\n", "property before any element"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\n", "unknown type `half`"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\n", "end of file in the header"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n",
            "no `face` element",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_idx\nend_header\n0 0 0\n",
            "element `face` has no list property `vertex_indices`",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float z\nelement face 0\nend_header\n",
            "element `vertex` has no property `y`",
        ),
    ];
    for (bytes, needle) in cases {
        let e = err_of(bytes);
        assert!(
            e.starts_with("x.ply: ") && e.contains(needle),
            "expected {needle:?}, got {e}"
        );
    }
    // A bad value, a two-index face, a NaN position.
    let bad_value = s.replacen("3 0 1 2\n", "3 0 one 2\n", 1);
    let e = err_of(bad_value.as_bytes());
    assert!(
        e.contains("face 0") && e.contains("`one` is not a valid int"),
        "{e}"
    );
    let two = s.replacen("3 0 1 2\n", "2 0 1\n", 1);
    let e = err_of(two.as_bytes());
    assert!(e.contains("face 0: 2 vertex indices"), "{e}");
    let nan = s.replacen("4 0 16\n", "4 nan 16\n", 1);
    let e = err_of(nan.as_bytes());
    assert!(e.contains("vertex 4") && e.contains("not finite"), "{e}");
    // A missing file names its path.
    let e = read_mesh("/nonexistent/dir/m.ply").unwrap_err().to_string();
    assert!(e.contains("/nonexistent/dir/m.ply"), "{e}");
}

#[test]
fn polygons_are_fan_triangulated_and_unknown_elements_skipped() {
    let s = "ply\nformat ascii 1.0\ncomment c\nelement material 1\nproperty list uchar float k\nelement vertex 5\nproperty double x\nproperty double y\nproperty double z\nproperty float red\nproperty float green\nproperty float blue\nproperty uchar alpha\nelement face 1\nproperty uchar flags\nproperty list int ushort vertex_index\nend_header\n3 0.5 1 2\n0 0 0 0.25 0.5 1 9\n1 0 0 0 0 0 9\n1 1 0 0 0 0 9\n0.5 1.5 0 0 0 0 9\n0 1 0 0 0 0 9\n7 5 0 1 2 3 4\n";
    let m = read_mesh_from(&mut s.as_bytes(), "fan.ply").unwrap();
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 3, 4]]);
    assert_eq!(m.vertices[4], DVec3::new(0.0, 1.0, 0.0));
    assert_eq!(m.colors.unwrap()[0], [0.25, 0.5, 1.0]);
}

#[test]
fn our_writer_produces_the_bytes_trimesh_was_checked_to_read() {
    let st = safetensors::load(fixtures().join("mesh_hull.safetensors"))
        .unwrap_or_else(|e| panic!("{e} (run tests/reference/mesh_hull_reference.py)"));
    let get = |k: &str| st.get(&format!("ply/lgaa/{k}")).unwrap();
    let v = get("vertices").to_vec::<f64>().unwrap();
    let f = get("faces").to_vec::<i64>().unwrap();
    let c = get("colors").to_vec::<f64>().unwrap();
    let mesh = TriMesh {
        vertices: v
            .chunks_exact(3)
            .map(|p| DVec3::new(p[0], p[1], p[2]))
            .collect(),
        faces: f
            .chunks_exact(3)
            .map(|t| [t[0] as u32, t[1] as u32, t[2] as u32])
            .collect(),
        colors: Some(
            c.chunks_exact(3)
                .map(|k| [k[0] as f32, k[1] as f32, k[2] as f32])
                .collect(),
        ),
    };
    let want: Vec<u8> = get("bytes")
        .to_vec::<i64>()
        .unwrap()
        .into_iter()
        .map(|b| b as u8)
        .collect();
    let mut ours = Vec::new();
    write_mesh_to(&mut ours, &mesh).unwrap();
    if ours != want {
        let at = ours
            .iter()
            .zip(&want)
            .position(|(a, b)| a != b)
            .unwrap_or(ours.len().min(want.len()));
        panic!(
            "our bytes differ from the reference from byte {at} ({} vs {} bytes)",
            ours.len(),
            want.len()
        );
    }
}
