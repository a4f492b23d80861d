// The rasterizer's gradient scatter with float atomics (adapters with SHADER_FLOAT32_ATOMIC);
// composed before gs2d.wgsl, and before shading.wgsl (the cube sampler's texel gradients). The
// order of the additions is not fixed: sums may differ in the last bits from run to run.
@group(0) @binding(43) var<storage, read_write> grads: array<atomic<f32>>;

fn grad_add(i: u32, v: f32) {
    if v != 0.0 {
        atomicAdd(&grads[i], v);
    }
}
