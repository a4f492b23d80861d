//! Hostile `.ply` files: thousands of mutations of valid splat files (ours with PBR fields, and the
//! committed plain-3DGS fixture written by the `plyfile` package) give `Err` or a valid asset, never
//! a panic, and never an allocation sized by the header's vertex count rather than the file.

use lgaa_render::ply::SplatAsset;
use lgaa_tensor::fuzz::{Campaign, LimitAlloc, Rng, HUGE_TEXT};

#[global_allocator]
static ALLOC: LimitAlloc = LimitAlloc;

fn fixture(name: &str) -> Vec<u8> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn ours(n: usize) -> Vec<u8> {
    let f = |i: usize, k: usize| ((i * 7 + k * 3) % 11) as f32 / 11.0;
    let a = SplatAsset {
        positions: (0..n).map(|i| [f(i, 0), f(i, 1), f(i, 2)]).collect(),
        quaternions: (0..n).map(|i| [1.0, f(i, 3), 0.0, f(i, 4)]).collect(),
        scales: (0..n).map(|i| [0.01 + f(i, 5) * 0.1, 0.02]).collect(),
        opacity: (0..n).map(|i| 0.05 + 0.9 * f(i, 7)).collect(),
        colour: (0..n).map(|i| [f(i, 8), 0.5, f(i, 9)]).collect(),
        albedo: (0..n).map(|i| [f(i, 10), 0.25, 0.75]).collect(),
        metallic: (0..n).map(|i| f(i, 11)).collect(),
        roughness: (0..n).map(|i| f(i, 12)).collect(),
    };
    let mut buf = vec![];
    a.write_ply_to(&mut buf).unwrap();
    buf
}

fn header_len(b: &[u8]) -> usize {
    b.windows(11)
        .position(|w| w == b"end_header\n")
        .map_or(0, |p| p + 11)
}

/// Replaces the vertex count of the header with a huge or negative number.
fn huge_vertex_count(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
    let at = data.windows(15).position(|w| w == b"element vertex ")? + 15;
    let len = data[at..].iter().position(|&b| b == b'\n')?;
    let text = *rng.pick(HUGE_TEXT);
    data.splice(at..at + len, text.bytes());
    Some(format!("element vertex {text}"))
}

/// Drops, duplicates or retypes one property line of the header.
fn edit_property(rng: &mut Rng, data: &mut Vec<u8>) -> Option<String> {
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
    let what = match rng.below(3) {
        0 => format!("drop `{}`", lines.remove(i)),
        1 => {
            let l = lines[i].clone();
            lines.insert(i, l.clone());
            format!("duplicate `{l}`")
        }
        _ => {
            let ty = *rng.pick(&["double", "uchar", "int", "list uchar float", "bogus"]);
            let name = lines[i].rsplit(' ').next().unwrap_or("x").to_string();
            lines[i] = format!("property {ty} {name}");
            format!("retype `{name}` as {ty}")
        }
    };
    let mut out = lines.join("\n").into_bytes();
    out.push(b'\n');
    data.splice(..h, out);
    Some(what)
}

#[test]
fn mutated_ply_files_are_rejected_without_panics_or_huge_allocations() {
    let seeds = vec![
        ours(1),
        ours(7),
        fixture("splats_plyfile.ply"),
        fixture("splats_lgaa.ply"),
    ];
    let focus = seeds.iter().map(|s| header_len(s)).max().unwrap();
    let mut c = Campaign::new("ply", seeds);
    c.cases = 4000;
    c.focus = focus;
    c.structured = vec![&huge_vertex_count, &edit_property];
    let r = c.run(0.5, |bytes| {
        SplatAsset::read_ply_from(&mut &bytes[..], "fuzz.ply")
            .map_err(|e| assert!(e.to_string().contains("fuzz.ply"), "{e}"))
            .is_ok()
    });
    eprintln!("ply: {r:?}");
}

/// The case the issue names: a 1 kB file whose header claims 10^12 vertices.
#[test]
fn a_header_claiming_a_trillion_vertices_is_an_error_not_an_allocation() {
    let mut b = ours(3);
    let at = b
        .windows(16)
        .position(|w| w == b"element vertex 3")
        .unwrap()
        + 15;
    b.splice(at..at + 1, b"1000000000000".iter().copied());
    let e = SplatAsset::read_ply_from(&mut &b[..], "huge.ply")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("huge.ply") && e.contains("1000000000000 vertices"),
        "{e}"
    );
}

/// Run only as a child of the test below: a "reader" that allocates from a header size.
#[test]
#[ignore = "aborts the process by design; run by allocation_guard_aborts_with_the_case_named"]
fn oversized_allocation_child() {
    let c = Campaign::new("guard", vec![b"ply\n".to_vec()]);
    c.run(0.0, |b| {
        let v = vec![1u8; (1usize << 40) + b.len()];
        v[7] == 0
    });
}

/// The counting allocator really stops an allocation sized by a header (which would otherwise be
/// an out-of-memory abort that `catch_unwind` cannot catch) and names the format and case.
#[test]
fn allocation_guard_aborts_with_the_case_named() {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--ignored",
            "--exact",
            "oversized_allocation_child",
            "--test-threads=1",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the child survived: {err}");
    assert!(
        err.contains("fuzz guard case 0: one allocation of") && err.contains("exceeds the bound"),
        "{err}"
    );
}
