fn main() { lgaa_render::scenes::sphere(65536, 0.5).write_ply("/tmp/sphere.ply").unwrap(); }
