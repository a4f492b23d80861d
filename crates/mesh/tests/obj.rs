//! Wavefront OBJ of the UV-mapped geometry (`lgaa_mesh::obj`): round trip, OBJ's bottom-up `vt`
//! against hand-written files, what other tools write (shared positions with split uvs, quads,
//! negative references, comments, groups), line-numbered errors, and mutated files that give an
//! error or a self-consistent mesh, never a panic.

use lgaa_mesh::obj::{load_obj, read_obj, save_obj, write_obj, UvMesh};

fn quad() -> UvMesh {
    UvMesh {
        positions: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.5],
            [0.0, 1.0, 0.25],
        ],
        normals: vec![[0.0, 0.0, 1.0]; 4],
        uvs: vec![[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.125, 0.25]],
        faces: vec![[0, 1, 2], [0, 2, 3]],
    }
}

#[test]
fn round_trip_and_file() {
    let m = quad();
    let text = write_obj(&m).unwrap();
    // OBJ's v = 0 is the bottom row: uv (0.125, 0.25) is written as vt 0.125 0.75.
    assert!(text.contains("\nvt 0.125 0.75\n"), "{text}");
    assert!(text.contains("\nf 1/1/1 3/3/3 4/4/4\n"), "{text}");
    assert_eq!(read_obj(&text, "q.obj").unwrap(), m);
    let p = std::env::temp_dir().join(format!("lgaa-obj-{}.obj", std::process::id()));
    save_obj(&p, &m).unwrap();
    assert_eq!(load_obj(&p).unwrap(), m);
    std::fs::remove_file(&p).ok();
}

#[test]
fn reads_what_other_tools_write() {
    // Blender-style: positions shared by two faces with different uvs, one quad, negative
    // references, comments, object/group/material/smoothing statements, a `v` with colour.
    let text = "# exported\nmtllib x.mtl\no Cube\nv 0 0 0 1 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n\
                vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5 0\nvn 0 0 2\nusemtl m\ns off\n\
                g side\nf 1/1/1 2/2/1 3/3/1 4/4/1\nf -4/-1/-1 -2/3/1 -1/4/1 # tri\n";
    let m = read_obj(text, "blender.obj").unwrap();
    // Corners: (1,1), (2,2), (3,3), (4,4) of the quad, then (1,5) is new, (3,3) and (4,4) reused.
    assert_eq!(m.positions.len(), 5);
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [4, 2, 3]]);
    assert_eq!(m.positions[4], [0.0, 0.0, 0.0]);
    assert_eq!(m.uvs[4], [0.5, 0.5]);
    assert_eq!(m.uvs[3], [0.0, 0.0]); // vt 0 1: the top row
    assert_eq!(m.uvs[0], [0.0, 1.0]);
    assert!(m.normals.iter().all(|n| *n == [0.0, 0.0, 1.0]));
}

#[test]
fn errors_name_the_file_and_line() {
    let cases = [
        ("v 0 0 0\nv 1 0\n", "line 2", "needs 3 numbers"),
        ("v 0 0 x\n", "line 1", "`x` is not a finite number"),
        (
            "v 0 0 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 1/1/1\n",
            "line 4",
            "at least 3 corners",
        ),
        (
            "v 0 0 0\nvt 0 0\nvn 0 0 1\nf 1 1 1\n",
            "line 4",
            "uvs and normals are required",
        ),
        (
            "v 0 0 0\nvt 0 0\nvn 0 0 1\nf 1//1 1//1 1//1\n",
            "line 4",
            "uvs and normals",
        ),
        (
            "v 0 0 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 1/1/1\n",
            "line 4",
            "index 2 is out of range",
        ),
        (
            "v 0 0 0\nvt 0 0\nvn 0 0 1\nf 0/1/1 1/1/1 1/1/1\n",
            "line 4",
            "index 0",
        ),
        (
            "v 0 0 0\nvt 0 0\nvn 0 0 0\n",
            "line 3",
            "zero-length normal",
        ),
        ("v 0 0 0\nl 1 2\n", "line 2", "unsupported statement `l`"),
        ("v 0 0 0\n", "", "no faces"),
    ];
    for (text, line, what) in cases {
        let e = read_obj(text, "bad.obj").unwrap_err().to_string();
        assert!(
            e.starts_with("bad.obj: ") && e.contains(line) && e.contains(what),
            "{text:?}: {e}"
        );
    }
    let mut m = quad();
    m.faces[1][2] = 9;
    assert!(write_obj(&m).unwrap_err().to_string().contains("face 1"));
    let mut m = quad();
    m.uvs.pop();
    assert!(write_obj(&m).unwrap_err().to_string().contains("3 uvs"));
}

#[test]
fn mutated_files_never_panic() {
    let base = write_obj(&quad()).unwrap().into_bytes();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let alphabet = b"0123456789-/ .\nfvtn#e+";
    let (mut ok, mut err) = (0, 0);
    for _ in 0..20000 {
        let mut b = base.clone();
        for _ in 0..1 + next() % 3 {
            let i = (next() as usize) % b.len();
            match next() % 3 {
                0 => b[i] = alphabet[(next() as usize) % alphabet.len()],
                1 => {
                    b.remove(i);
                }
                _ => b.insert(i, alphabet[(next() as usize) % alphabet.len()]),
            }
        }
        let text = String::from_utf8_lossy(&b);
        match read_obj(&text, "fuzz.obj") {
            Ok(m) => {
                let n = m.positions.len();
                assert!(m.normals.len() == n && m.uvs.len() == n);
                assert!(m.faces.iter().flatten().all(|&i| (i as usize) < n));
                assert!(m.positions.iter().flatten().all(|x| x.is_finite()));
                ok += 1;
            }
            Err(e) => {
                assert!(e.to_string().starts_with("fuzz.obj: "), "{e}");
                err += 1;
            }
        }
    }
    assert!(ok > 100 && err > 100, "{ok} accepted, {err} rejected");
}
