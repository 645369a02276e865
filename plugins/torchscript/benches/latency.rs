//! Inference latency of the shipped checkpoint at batch 1, 8 and 32:
//!
//!     cargo bench -p vlaps-plugin-torchscript

use std::path::PathBuf;
use std::time::Instant;

use vlaps_plugin_api::{parse_plugin_config, Image, NamedVector, Observation, Vla};
use vlaps_plugin_torchscript::{Config, TorchVla};

fn main() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    for threads in [1, 2] {
        let config: Config =
            parse_plugin_config(&format!("model = \"configs/panda/policy/step_500/policy.pt\"\nthreads = {threads}"))
                .unwrap();
        let mut vla = TorchVla::load(&config, &repo).unwrap();
        let spec = vla.spec().unwrap();
        let observation = |i: usize| Observation {
            images: spec
                .images
                .iter()
                .map(|name| Image {
                    name: name.clone(),
                    height: 64,
                    width: 64,
                    pixels: vec![(i * 7 % 255) as u8; 64 * 64 * 3],
                })
                .collect(),
            vectors: [
                ("eef_pos", 3),
                ("eef_axis_angle", 3),
                ("gripper_qpos", 2),
                ("object_pos/cube", 3),
                ("object_pos/plate", 3),
            ]
            .iter()
            .map(|(name, dim)| NamedVector { name: (*name).into(), values: vec![i as f32 * 0.01; *dim] })
            .collect(),
        };
        for batch in [1usize, 8, 32] {
            let observations: Vec<Observation> = (0..batch).map(observation).collect();
            let mut run = || {
                vla.predict(&observations, "put the red cube on the green plate", 0).unwrap();
            };
            run();
            let mut samples: Vec<f64> = (0..15)
                .map(|_| {
                    let start = Instant::now();
                    for _ in 0..5 {
                        run();
                    }
                    start.elapsed().as_secs_f64() / 5.0
                })
                .collect();
            samples.sort_by(f64::total_cmp);
            let median = samples[samples.len() / 2];
            println!(
                "threads {threads}  batch {batch:>2}: {:>7.2} ms per forward, {:>6.3} ms per chunk",
                median * 1e3,
                median * 1e3 / batch as f64
            );
        }
    }
}
