// 2-D max and average pooling of [planes, H, W] (torch semantics, no ceil_mode or dilation) and
// their backward passes. The window of output (y, x) spans padded rows y·sh − ph .. +kh, clipped
// to the image; the average's divisor counts the padding inside the window (but not positions
// past it) when `count_include_pad`, else only in-image positions — as the CPU kernel.
//
// Backward passes gather: each input position visits the windows that contain it in output
// row-major order, which is the order the CPU adds them in, so the sums are the CPU's. Max pooling
// first records each window's argmax (first maximum in window order, NaN wins), then a position
// collects the gradients of the windows whose argmax it is.

struct Pool {
    planes: u32,
    h: u32,
    w: u32,
    oh: u32,
    ow: u32,
    kh: u32,
    kw: u32,
    sh: u32,
    sw: u32,
    ph: u32,
    pw: u32,
    // Bit 0: count_include_pad.
    flags: u32,
    total: u32,
    x_offset: u32,
    g_offset: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> P: Pool;
@group(0) @binding(1) var<storage, read> x_buf: array<f32>;
@group(0) @binding(2) var<storage, read> g_buf: array<f32>;
@group(0) @binding(3) var<storage, read> index_in: array<u32>;
@group(0) @binding(4) var<storage, read_write> out_buf: array<f32>;
@group(0) @binding(5) var<storage, read_write> index_out: array<u32>;

// Clipped window [h0, h1) × [w0, w1) and the divisor with padding counted.
struct Window {
    h0: u32,
    h1: u32,
    w0: u32,
    w1: u32,
    padded: u32,
}

fn window(y: u32, x: u32) -> Window {
    let hs = i32(y * P.sh) - i32(P.ph);
    let ws = i32(x * P.sw) - i32(P.pw);
    let he = min(hs + i32(P.kh), i32(P.h + P.ph));
    let we = min(ws + i32(P.kw), i32(P.w + P.pw));
    let padded = u32((he - hs) * (we - ws));
    return Window(u32(clamp(hs, 0, i32(P.h))), u32(clamp(he, 0, i32(P.h))), u32(clamp(ws, 0, i32(P.w))), u32(clamp(we, 0, i32(P.w))), padded);
}

fn divisor(win: Window) -> f32 {
    if (P.flags & 1u) != 0u {
        return f32(win.padded);
    }
    return f32((win.h1 - win.h0) * (win.w1 - win.w0));
}

// One invocation per output: the window maximum and its position in the plane.
@compute @workgroup_size(256)
fn max_pool2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.total {
        return;
    }
    let x = i % P.ow;
    let y = (i / P.ow) % P.oh;
    let plane = P.x_offset + (i / (P.ow * P.oh)) * P.h * P.w;
    let win = window(y, x);
    var m = -inf_f32();
    var at = win.h0 * P.w + win.w0;
    for (var ih = win.h0; ih < win.h1; ih = ih + 1u) {
        for (var iw = win.w0; iw < win.w1; iw = iw + 1u) {
            let v = x_buf[plane + ih * P.w + iw];
            if v > m || is_nan(v) {
                m = v;
                at = ih * P.w + iw;
            }
        }
    }
    out_buf[i] = m;
    index_out[i] = at;
}

@compute @workgroup_size(256)
fn avg_pool2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i >= P.total {
        return;
    }
    let x = i % P.ow;
    let y = (i / P.ow) % P.oh;
    let plane = P.x_offset + (i / (P.ow * P.oh)) * P.h * P.w;
    let win = window(y, x);
    var s = 0.0;
    for (var ih = win.h0; ih < win.h1; ih = ih + 1u) {
        for (var iw = win.w0; iw < win.w1; iw = iw + 1u) {
            s = s + x_buf[plane + ih * P.w + iw];
        }
    }
    out_buf[i] = s / divisor(win);
}

// Outputs along one axis whose window contains input position `pos`: [first, last + 1).
fn covering(pos: u32, pad: u32, k: u32, stride: u32, count: u32) -> vec2<u32> {
    let q = pos + pad;
    var first = 0u;
    if q >= k {
        first = (q - k) / stride + 1u;
    }
    let last = min(q / stride + 1u, count);
    return vec2<u32>(first, max(first, last));
}

// One invocation per input position (i < total = planes·H·W). `max`: gradients of the windows
// whose recorded argmax is this position; else the average's share of every covering window.
fn pool_backward(i: u32, is_max: bool) {
    let iw = i % P.w;
    let ih = (i / P.w) % P.h;
    let p = i / (P.w * P.h);
    let ys = covering(ih, P.ph, P.kh, P.sh, P.oh);
    let xs = covering(iw, P.pw, P.kw, P.sw, P.ow);
    let me = ih * P.w + iw;
    var acc = 0.0;
    for (var y = ys.x; y < ys.y; y = y + 1u) {
        for (var x = xs.x; x < xs.y; x = x + 1u) {
            let o = (p * P.oh + y) * P.ow + x;
            if is_max {
                if index_in[o] == me {
                    acc = acc + g_buf[P.g_offset + o];
                }
            } else {
                acc = acc + g_buf[P.g_offset + o] / divisor(window(y, x));
            }
        }
    }
    out_buf[i] = acc;
}

@compute @workgroup_size(256)
fn max_pool2d_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i < P.total {
        pool_backward(i, true);
    }
}

@compute @workgroup_size(256)
fn avg_pool2d_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg);
    if i < P.total {
        pool_backward(i, false);
    }
}
