// torch.scatter_add along `dim`: out = self with src[..., j, ...] added at idx[..., j, ...].
//
// Deterministic by construction: one invocation per output element gathers its contributions
// (the index positions j along `dim` whose value is its coordinate, in increasing j, the order in
// which the CPU adds them) instead of scattering with atomics. The cost is O(numel(self) ·
// idx.shape[dim]) reads of the index, fine for the index lengths the models use (tokens, views);
// a sort-based CSR would be the way for very long indices. f32 sums are bit-identical to the
// CPU's (its f64 sum of two f32 rounded to f32 is the f32 sum); u32 adds saturate as the CPU's.
//
// The index and src are contiguous with the same shape; only output positions within that shape
// (along dims ≠ dim) receive anything. Bad indices are recorded as in index.wgsl.

struct Scatter {
    n: u32,
    rank: u32,
    dim: u32,
    // 0: f32 sums, 1: saturating u32 sums.
    kind: u32,
    self_offset: u32,
    idx_offset: u32,
    src_offset: u32,
    // idx.shape[dim]
    len: u32,
    shape: array<vec4<u32>, 2>,
    idx_shape: array<vec4<u32>, 2>,
    idx_strides: array<vec4<u32>, 2>,
}

@group(0) @binding(0) var<uniform> P: Scatter;
@group(0) @binding(1) var<storage, read> self_buf: array<u32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read> src: array<u32>;
@group(0) @binding(4) var<storage, read_write> bad: array<atomic<u32>, 2>;
@group(0) @binding(5) var<storage, read_write> dst: array<u32>;

// Invocation `k` checks the index positions k, k + n, …: every index is validated exactly by the
// invocations that cover it, whether or not its output receives anything.
fn check_indices(e: u32, bound: u32) {
    var total = 1u;
    var sh = P.idx_shape;
    for (var d = 0u; d < P.rank; d = d + 1u) {
        total = total * sh[d / 4u][d % 4u];
    }
    for (var k = e; k < total; k = k + P.n) {
        let j = idx[P.idx_offset + k];
        if j >= bound {
            atomicStore(&bad[0], 1u);
            atomicMax(&bad[1], j);
        }
    }
}

@compute @workgroup_size(256)
fn scatter_add(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = linear_id(gid, nwg);
    if e >= P.n {
        return;
    }
    var sh = P.shape;
    var ish = P.idx_shape;
    var ist = P.idx_strides;
    check_indices(e, sh[P.dim / 4u][P.dim % 4u]);
    // Coordinates of e; the index offset of (coords with coord[dim] = 0); whether e is covered.
    var rem = e;
    var base = 0u;
    var want = 0u;
    var inside = true;
    var d = P.rank;
    loop {
        if d == 0u {
            break;
        }
        d = d - 1u;
        let extent = sh[d / 4u][d % 4u];
        let c = rem % extent;
        rem = rem / extent;
        if d == P.dim {
            want = c;
        } else {
            inside = inside && c < ish[d / 4u][d % 4u];
            base = base + c * ist[d / 4u][d % 4u];
        }
    }
    var acc = self_buf[P.self_offset + e];
    if inside {
        let step = ist[P.dim / 4u][P.dim % 4u];
        for (var j = 0u; j < P.len; j = j + 1u) {
            let k = base + j * step;
            if idx[P.idx_offset + k] == want {
                let v = src[P.src_offset + k];
                if P.kind == 1u {
                    let s = acc + v;
                    acc = select(s, 0xffffffffu, s < acc);
                } else {
                    acc = bitcast<u32>(bitcast<f32>(acc) + bitcast<f32>(v));
                }
            }
        }
    }
    dst[e] = acc;
}
