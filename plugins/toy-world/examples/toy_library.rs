//! Writes the chunk library of the toy experiment: 4-step chunks of 2-D moves,
//! straight at two speeds and curving either way, in 16 headings.
//!
//!     cargo run -p vlaps-plugin-toy-world --example toy_library -- configs/toy/library.npy

fn main() {
    let out = std::env::args().nth(1).unwrap_or_else(|| "configs/toy/library.npy".into());
    let (steps, headings) = (4, 16);
    let mut data = Vec::new();
    let mut count = 0;
    for h in 0..headings {
        let heading = std::f64::consts::TAU * h as f64 / headings as f64;
        for (speed, turn) in [(0.5, 0.0), (1.0, 0.0), (1.0, 0.35), (1.0, -0.35)] {
            for t in 0..steps {
                let angle = heading + turn * t as f64;
                data.extend([speed * angle.cos(), speed * angle.sin()]);
            }
            count += 1;
        }
    }
    vlaps_npy::write(std::path::Path::new(&out), &[count, steps, 2], &data, vlaps_npy::Dtype::F32)
        .unwrap_or_else(|e| panic!("{e}"));
    println!("wrote {count} chunks of {steps} x 2 to {out}");
}
