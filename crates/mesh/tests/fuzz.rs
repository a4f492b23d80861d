//! Hostile mesh `.ply` and `.npy` files: thousands of mutations (bit flips, truncations, inserted,
//! duplicated and deleted bytes, huge length fields and header numbers, edited header lines) of
//! valid files — binary PLY from our writer with and without colours, hand-written ASCII and
//! big-endian PLY with polygons, extra elements and properties, and the committed NumPy fixtures —
//! give `Err` with a message or `Ok` with a self-consistent result (mesh: faces index existing
//! vertices, positions finite, one colour per vertex; array: as many values as the shape says),
//! never a panic, and never an allocation sized by a header count rather than by the file
//! ([`LimitAlloc`] aborts the binary on one).

use glam::DVec3;
use lgaa_mesh::npy;
use lgaa_mesh::ply::{read_mesh_from, write_mesh_to};
use lgaa_mesh::TriMesh;
use lgaa_tensor::fuzz::{Campaign, LimitAlloc, Rng, HUGE_TEXT};
use std::io::Cursor;
use std::time::{Duration, Instant};

#[global_allocator]
static ALLOC: LimitAlloc = LimitAlloc;

fn fixture(name: &str) -> Vec<u8> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// A closed `n`-gon bipyramid (2 + n vertices, 2n faces), colours optional.
fn bipyramid(n: u32, colours: bool) -> TriMesh {
    let mut vertices = vec![DVec3::Z, DVec3::NEG_Z * 0.75];
    for k in 0..n {
        let a = std::f64::consts::TAU * k as f64 / n as f64;
        vertices.push(DVec3::new(a.cos(), a.sin(), 0.1 * k as f64));
    }
    let mut faces = vec![];
    for k in 0..n {
        let (a, b) = (2 + k, 2 + (k + 1) % n);
        faces.push([a, b, 0]);
        faces.push([b, a, 1]);
    }
    let colors = colours.then(|| {
        (0..vertices.len())
            .map(|i| [(i * 37 % 256) as f32 / 255.0, 0.5, 1.0])
            .collect()
    });
    TriMesh {
        vertices,
        faces,
        colors,
    }
}

fn ours(n: u32, colours: bool) -> Vec<u8> {
    let mut buf = vec![];
    write_mesh_to(&mut buf, &bipyramid(n, colours)).unwrap();
    buf
}

/// ASCII, as other tools write it: comments, `float32`/`uint8` names, ushort colours with an
/// alpha, an extra vertex property, an unknown element between vertex and face, polygons.
const ASCII: &str = "ply
format ascii 1.0
comment written by hand
obj_info fuzz seed
element vertex 6
property float32 x
property float32 y
property float32 z
property float nx
property ushort red
property ushort green
property ushort blue
property ushort alpha
element material 2
property uchar id
property list uchar float weights
element face 4
property list uint8 int32 vertex_indices
property uchar flags
end_header
0 0 0 1 0 0 0 65535
1 0 0 1 65535 0 0 65535
1 1 0 1 0 65535 0 65535
0 1 0 1 0 0 65535 65535
0.5 0.5 1 1 100 200 300 65535
0.5 0.5 -1.5e0 1 7 8 9 10
0 2 0.5 0.25
1 0

4 0 1 2 3 0
3 0 1 4 1
3 1 2 4 2
5 3 2 1 0 5 3
";

/// Big-endian, `float` positions, `uint` indices in a `list int` count, face element first.
fn big_endian() -> Vec<u8> {
    let mut b = b"ply\nformat binary_big_endian 1.0\nelement face 3\n\
                  property list int uint vertex_indices\nelement vertex 4\n\
                  property float x\nproperty float y\nproperty float z\n\
                  property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        .to_vec();
    for f in [[0u32, 1, 2], [0, 2, 3], [1, 3, 2]] {
        b.extend(3i32.to_be_bytes());
        for i in f {
            b.extend(i.to_be_bytes());
        }
    }
    for (i, v) in [
        [0.0f32, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
    ]
    .iter()
    .enumerate()
    {
        for x in v {
            b.extend(x.to_be_bytes());
        }
        b.extend([i as u8 * 60, 255, 0]);
    }
    b
}

fn header_len(b: &[u8]) -> usize {
    b.windows(11)
        .position(|w| w == b"end_header\n")
        .map_or(0, |p| p + 11)
}

/// Replaces the count of the `vertex` or `face` element with a huge or negative number.
fn huge_count(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
    let el: &[u8] = if rng.below(2) == 0 {
        b"element vertex "
    } else {
        b"element face "
    };
    let at = data.windows(el.len()).position(|w| w == el)? + el.len();
    let len = data[at..].iter().position(|&b| b == b'\n')?;
    let text = *rng.pick(HUGE_TEXT);
    data.splice(at..at + len, text.bytes());
    Some(format!("{}{text}", String::from_utf8_lossy(el)))
}

/// Drops, duplicates or retypes one property line of the header, or adds an element without
/// properties and with a huge count.
fn edit_header(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
    let h = header_len(data);
    let text = String::from_utf8(data[..h].to_vec()).ok()?;
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let props: Vec<usize> = (0..lines.len())
        .filter(|&i| lines[i].starts_with("property"))
        .collect();
    if props.is_empty() {
        return None;
    }
    let i = *rng.pick(&props);
    let what = match rng.below(4) {
        0 => format!("drop `{}`", lines.remove(i)),
        1 => {
            let l = lines[i].clone();
            lines.insert(i, l.clone());
            format!("duplicate `{l}`")
        }
        2 => {
            let ty = *rng.pick(&[
                "double",
                "uchar",
                "char",
                "int",
                "uint",
                "float",
                "list uchar float",
                "list uint uchar",
                "list float int",
                "bogus",
            ]);
            let name = lines[i].rsplit(' ').next().unwrap_or("x").to_string();
            lines[i] = format!("property {ty} {name}");
            format!("retype `{name}` as {ty}")
        }
        _ => {
            let n = *rng.pick(HUGE_TEXT);
            let at = lines.len() - 1; // before end_header
            lines.insert(at, format!("element empty {n}"));
            format!("add `element empty {n}`")
        }
    };
    let mut out = lines.join("\n").into_bytes();
    out.push(b'\n');
    data.splice(..h, out);
    Some(what)
}

/// What every mesh the reader returns must satisfy (not [`TriMesh::validate`]: the reader keeps
/// faces that repeat a vertex, for the clean-up stage to drop).
fn check_mesh(m: &TriMesh, bytes: &[u8]) {
    let n = m.vertices.len();
    assert!(
        m.vertices.iter().all(|v| v.is_finite()),
        "a non-finite vertex"
    );
    assert!(
        m.faces.iter().flatten().all(|&i| (i as usize) < n),
        "a face index out of range ({n} vertices)"
    );
    if let Some(c) = &m.colors {
        assert_eq!(c.len(), n, "one colour per vertex");
    }
    // Every vertex and face row came from the file: at least one byte (binary) or two (ASCII)
    // per value, so the counts are bounded by the input, whatever the header said.
    assert!(n <= bytes.len(), "{n} vertices from {} bytes", bytes.len());
    assert!(
        m.faces.len() <= bytes.len() * 256,
        "{} faces from {} bytes",
        m.faces.len(),
        bytes.len()
    );
}

#[test]
fn mutated_mesh_ply_files_give_errors_or_consistent_meshes() {
    let seeds = vec![
        ours(4, false),
        ours(5, true),
        ours(1, true), // degenerate (repeated vertices), but valid PLY
        ASCII.as_bytes().to_vec(),
        big_endian(),
    ];
    // The seeds read, and to what they hold.
    for (k, s) in seeds.iter().enumerate() {
        let m = read_mesh_from(&mut Cursor::new(s), "seed.ply")
            .unwrap_or_else(|e| panic!("seed {k}: {e}"));
        check_mesh(&m, s);
    }
    let ascii = read_mesh_from(&mut Cursor::new(ASCII), "ascii.ply").unwrap();
    assert_eq!(
        (ascii.vertices.len(), ascii.faces.len()),
        (6, 2 + 1 + 1 + 3)
    );
    assert_eq!(ascii.colors.as_ref().unwrap()[1], [1.0, 0.0, 0.0]);
    let be = read_mesh_from(&mut Cursor::new(big_endian()), "be.ply").unwrap();
    assert_eq!(be.faces, vec![[0, 1, 2], [0, 2, 3], [1, 3, 2]]);
    assert_eq!(be.vertices[3], DVec3::Z);
    let b4 = read_mesh_from(&mut Cursor::new(ours(4, false)), "b4.ply").unwrap();
    assert_eq!(b4, bipyramid(4, false));

    let focus = seeds.iter().map(|s| header_len(s)).max().unwrap();
    let mut c = Campaign::new("mesh-ply", seeds);
    c.cases = 4000;
    c.focus = focus;
    c.structured = vec![&huge_count, &edit_header];
    let t = Instant::now();
    let mut slowest = (Duration::ZERO, 0);
    let r = c.run(0.5, |bytes| {
        let t = Instant::now();
        let r = read_mesh_from(&mut Cursor::new(bytes), "fuzz.ply");
        let dt = t.elapsed();
        if dt > slowest.0 {
            slowest = (dt, bytes.len());
        }
        match r {
            Ok(m) => {
                check_mesh(&m, bytes);
                true
            }
            Err(e) => {
                let e = e.to_string();
                assert!(
                    e.contains("fuzz.ply") && e.len() > "fuzz.ply".len() + 4,
                    "{e}"
                );
                false
            }
        }
    });
    eprintln!(
        "mesh-ply: {r:?} in {:?}, slowest case {:?} ({} bytes)",
        t.elapsed(),
        slowest.0,
        slowest.1
    );
    // Every case reads at most its own bytes: none may take long (a count-driven loop would).
    assert!(slowest.0 < Duration::from_millis(500), "{slowest:?}");
}

#[test]
fn a_small_file_claiming_billions_of_rows_is_an_error_at_once() {
    let t = Instant::now();
    for el in ["vertex 4294967295", "face 4294967295", "vertex 4294967296"] {
        let which = el.split(' ').next().unwrap();
        let mut b = ours(3, false);
        let h = String::from_utf8(b[..header_len(&b)].to_vec()).unwrap();
        let line = h
            .lines()
            .find(|l| l.starts_with(&format!("element {which} ")))
            .unwrap();
        let at = h.find(line).unwrap();
        b.splice(at..at + line.len(), format!("element {el}").bytes());
        b.truncate(header_len(&b) + 40);
        let e = read_mesh_from(&mut Cursor::new(&b), "huge.ply")
            .unwrap_err()
            .to_string();
        assert!(e.contains("huge.ply"), "{el}: {e}");
        if el.ends_with("296") {
            assert!(e.contains("too many"), "{el}: {e}");
        } else {
            assert!(e.contains("unexpected end of file"), "{el}: {e}");
        }
    }
    // An element without properties holds no bytes: any count of it is read at once.
    let mut b = ours(3, false);
    let at = b.windows(12).position(|w| w == b"element face").unwrap();
    b.splice(
        at..at,
        b"element nothing 18446744073709551615\n".iter().copied(),
    );
    let m = read_mesh_from(&mut Cursor::new(&b), "empty.ply").unwrap();
    assert_eq!(m, bipyramid(3, false));
    assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
}

/// Replaces one dimension of the `shape` tuple (or the whole tuple) in an `.npy` header.
fn edit_shape(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
    let at = data.windows(9).position(|w| w == b"'shape': ")? + 9;
    let len = data[at..].iter().position(|&b| b == b')')? + 1;
    let text = match rng.below(4) {
        0 => format!("({},)", rng.pick(HUGE_TEXT)),
        1 => format!("({}, 4611686018427387904)", rng.pick(&["0", "1", "4", "2"])),
        2 => format!("(4294967296, 4294967296, {})", rng.pick(&["0", "1"])),
        _ => rng
            .pick(&["()", "(,)", "(1, 2", "(-3,)", "(2, 3, 4)", "[2, 3]"])
            .to_string(),
    };
    data.splice(at..at + len, text.bytes());
    Some(format!("shape = {text}"))
}

/// Changes the dtype or the order of an `.npy` header.
fn edit_descr(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
    if rng.below(2) == 0 {
        let at = data.windows(10).position(|w| w == b"'descr': '")? + 10;
        let len = data[at..].iter().position(|&b| b == b'\'')?;
        let d = *rng.pick(&["<f4", ">f8", "<f8", "|u1", "<i8", "", "<f4'", "f"]);
        data.splice(at..at + len, d.bytes());
        Some(format!("descr = {d}"))
    } else {
        let at = data.windows(17).position(|w| w == b"'fortran_order': ")? + 17;
        let len = data[at..].iter().position(|&b| b == b',')?;
        let v = *rng.pick(&["True", "False", "1", ""]);
        data.splice(at..at + len, v.bytes());
        Some(format!("fortran_order = {v}"))
    }
}

/// Version 2.0 of the format (a u32 header length) of the same array as `v1`.
fn to_v2(v1: &[u8]) -> Vec<u8> {
    assert_eq!(v1[6], 1);
    let hlen = u16::from_le_bytes([v1[8], v1[9]]) as u32;
    let mut b = b"\x93NUMPY\x02\x00".to_vec();
    b.extend(hlen.to_le_bytes());
    b.extend_from_slice(&v1[10..]);
    b
}

#[test]
fn mutated_npy_files_give_errors_or_consistent_arrays() {
    let mut seeds = vec![
        fixture("mesh_npy_c_f4.npy"),
        fixture("mesh_npy_f_f8.npy"),
        fixture("mesh_npy_sphere.npy"),
    ];
    seeds.push(to_v2(&seeds[1]));
    for (k, s) in seeds.iter().enumerate() {
        let a = npy::parse(s).unwrap_or_else(|e| panic!("seed {k}: {e}"));
        assert_eq!(a.data.len(), a.shape.iter().product::<usize>(), "seed {k}");
    }
    assert_eq!(npy::parse(&seeds[3]), npy::parse(&seeds[1]));
    let focus = seeds
        .iter()
        .map(|s| s.iter().position(|&b| b == b'\n').map_or(0, |p| p + 1))
        .max()
        .unwrap();
    let mut c = Campaign::new("npy", seeds);
    c.cases = 4000;
    c.focus = focus;
    c.structured = vec![&edit_shape, &edit_descr];
    let t = Instant::now();
    let r = c.run(0.5, |bytes| match npy::parse(bytes) {
        Ok(a) => {
            let n = a.shape.iter().try_fold(1usize, |p, &d| p.checked_mul(d));
            assert_eq!(Some(a.data.len()), n, "shape {:?}", a.shape);
            assert!(a.data.len() <= bytes.len() / 4, "{} values", a.data.len());
            true
        }
        Err(e) => {
            assert!(!e.trim().is_empty(), "an empty error message");
            false
        }
    });
    eprintln!("npy: {r:?} in {:?}", t.elapsed());
}

#[test]
fn a_shape_whose_byte_count_wraps_is_an_error() {
    // 2^62 f4 values are 2^64 bytes: 0 once wrapped, which an empty data section would match.
    for (descr, fortran) in [("<f4", "False"), ("<f8", "True"), ("<f4", "True")] {
        let dims = if descr == "<f8" {
            "(2, 1152921504606846976)" // 2 · 2^60 values of 8 bytes: 2^64
        } else {
            "(4611686018427387904,)"
        };
        let h = format!("{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {dims}, }}");
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        let padded = format!(
            "{h:<width$}\n",
            width = (h.len() + 11).div_ceil(64) * 64 - 11
        );
        b.extend((padded.len() as u16).to_le_bytes());
        b.extend(padded.bytes());
        let e = npy::parse(&b).unwrap_err();
        assert!(e.contains("overflows"), "{descr} {dims}: {e}");
    }
}
