// Gathers along one dim: index_select and torch.gather (scatter_add is scatter.wgsl). Elements are
// untyped 32-bit words, or 16-bit halves packed two per word (element 2k in the low half of word
// k), so every dtype moves bit for bit.
//
// A kernel cannot return an error: an out-of-range index reads as 0 and is recorded in `bad`
// (word 0: any, word 1: the largest bad index), which the host checks at its next
// synchronisation point and turns into an error naming the op.

@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(4) var<storage, read_write> bad: array<atomic<u32>, 2>;

fn report_bad(j: u32) {
    atomicStore(&bad[0], 1u);
    atomicMax(&bad[1], j);
}

fn load_half(e: u32) -> u32 {
    return (src[e >> 1u] >> ((e & 1u) * 16u)) & 0xffffu;
}

// An `Elementwise` over the output shape with operand 0 = the source viewed with a 0 stride along
// `dim`, operand 1 = the index (for index_select a 1-D index broadcast over the other dims). Reused
// fields: `op` = the source's stride along `dim`, `src_kind` = 0/1 for 32-bit and 2/3 for 16-bit
// elements, `dst_kind` = the source's extent along `dim` (the index bound).

@group(0) @binding(0) var<uniform> G: Elementwise;
@group(0) @binding(3) var<storage, read_write> dst: array<u32>;

// Source element of output element `e`, or 0xffffffff for a bad index.
fn gather_source(e: u32) -> u32 {
    let j = idx[operand_index(G, 1u, e)];
    if j >= G.dst_kind {
        report_bad(j);
        return 0xffffffffu;
    }
    return operand_index(G, 0u, e) + j * G.op;
}

@compute @workgroup_size(256)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let w = linear_id(gid, nwg);
    if G.src_kind >= 2u {
        let e0 = 2u * w;
        if e0 >= G.n {
            return;
        }
        var word = 0u;
        for (var k = 0u; k < 2u; k = k + 1u) {
            if e0 + k < G.n {
                let s = gather_source(e0 + k);
                if s != 0xffffffffu {
                    word = word | (load_half(s) << (16u * k));
                }
            }
        }
        dst[w] = word;
        return;
    }
    if w >= G.n {
        return;
    }
    let s = gather_source(w);
    dst[w] = select(src[s], 0u, s == 0xffffffffu);
}
