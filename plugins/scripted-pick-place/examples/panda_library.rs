//! Writes a library of primitive 7-D OSC chunks for the shipped Panda scene:
//! straight moves along the 26 grid directions at two speeds, and standing
//! still, each with the gripper opening or closing; no rotation.
//!
//!     cargo run -p vlaps-plugin-scripted-pick-place --example panda_library -- configs/panda/library.npy

fn main() {
    let out = std::env::args().nth(1).unwrap_or_else(|| "configs/panda/library.npy".into());
    let steps = 4;
    let mut moves: Vec<[f64; 3]> = vec![[0.0; 3]];
    for x in -1..=1 {
        for y in -1..=1 {
            for z in -1..=1 {
                if (x, y, z) == (0, 0, 0) {
                    continue;
                }
                let n = ((x * x + y * y + z * z) as f64).sqrt();
                for speed in [0.3, 1.0] {
                    moves.push([speed * x as f64 / n, speed * y as f64 / n, speed * z as f64 / n]);
                }
            }
        }
    }
    let mut data = Vec::new();
    let mut count = 0;
    for m in &moves {
        for grip in [-1.0, 1.0] {
            for _ in 0..steps {
                data.extend_from_slice(&[m[0], m[1], m[2], 0.0, 0.0, 0.0, grip]);
            }
            count += 1;
        }
    }
    vlaps_npy::write(std::path::Path::new(&out), &[count, steps, 7], &data, vlaps_npy::Dtype::F32)
        .unwrap_or_else(|e| panic!("{e}"));
    println!("wrote {count} chunks of {steps} x 7 to {out}");
}
