// The rasterizer's gradient scatter without float atomics: a compare-and-swap loop on the f32's
// bits in an atomic<u32> (lock-free: a failed exchange means another invocation's succeeded).
// Composed before gs2d.wgsl, and before shading.wgsl (the cube sampler's texel gradients).
@group(0) @binding(43) var<storage, read_write> grads: array<atomic<u32>>;

fn grad_add(i: u32, v: f32) {
    if v == 0.0 {
        return;
    }
    var old = atomicLoad(&grads[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grads[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}
