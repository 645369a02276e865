//! Speed of the MuJoCo world model on the shipped Panda scene, against bare
//! `mj_step` on the same model in the same run:
//!
//!     cargo bench -p vlaps-plugin-mujoco
//!
//! Prints the median of several timed repeats of each measurement.

use std::path::PathBuf;
use std::time::Instant;

use mujoco_rs::prelude::*;
use vlaps_plugin_api::{parse_plugin_config, WorldModel};
use vlaps_plugin_mujoco::{Config, MujocoWorld};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Median seconds per call of `f`, over `repeats` timed batches of `calls` calls.
fn time_per_call(repeats: usize, calls: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut samples: Vec<f64> = (0..repeats)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..calls {
                f();
            }
            start.elapsed().as_secs_f64() / calls as f64
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[repeats / 2]
}

fn world(size: u32) -> MujocoWorld {
    let text = format!(
        r#"
[[tasks]]
name = "pick-place"
scene = "configs/panda/scene.xml"
init_states = "configs/panda/init_states.npy"
instruction = "put the red cube on the green plate"
goal = [{{ predicate = "on", object = "cube", target = "plate" }}]
[observation]
cameras = {{ agentview = [{size}, {size}], robot0_eye_in_hand = [{size}, {size}] }}
"#
    );
    let config: Config = parse_plugin_config(&text).unwrap();
    MujocoWorld::new(config, repo()).unwrap()
}

fn main() {
    let mut w = world(128);
    let substeps = 25;

    let model = MjModel::from_xml(repo().join("configs/panda/scene.xml")).unwrap();
    let mut data = MjData::new(&model);
    data.reset_keyframe(0).unwrap();
    let raw_step = time_per_call(7, 2000, || data.step());

    // Small motions in a loop, gripper open, so the arm stays in its workspace.
    let mut t = 0u32;
    let control_step = time_per_call(7, 100, || {
        t += 1;
        let s = (t as f32 * 0.05).sin() * 0.3;
        let action = [s, -s, 0.5 * s, 0.0, 0.0, 0.0, -1.0];
        w.step(&action).unwrap();
    });
    let state = w.save_state().unwrap();
    let save = time_per_call(7, 20000, || {
        std::hint::black_box(w.save_state().unwrap());
    });
    let restore = time_per_call(7, 20000, || {
        w.restore_state(&state).unwrap();
    });

    println!("Panda pick-and-place scene (nq = {}, nv = {}), one thread", model.ffi().nq, model.ffi().nv);
    println!("{:<44} {:>12} {:>14}", "measurement", "time", "per second");
    let row = |name: &str, secs: f64| println!("{name:<44} {:>9.1} us {:>14.0}", secs * 1e6, 1.0 / secs);
    row("raw mj_step", raw_step);
    row(&format!("control step ({substeps} substeps, OSC, predicates)"), control_step);
    row("save_state", save);
    row("restore_state", restore);
    println!(
        "overhead of a control step over {substeps} bare mj_steps: {:.2}x",
        control_step / (substeps as f64 * raw_step)
    );
    println!("state size: {} bytes", state.len());

    for size in [128, 256] {
        let mut w = world(size);
        for camera in ["agentview", "robot0_eye_in_hand"] {
            let names = [camera.to_string()];
            let frame = time_per_call(5, 10, || {
                w.observe(&names).unwrap();
            });
            println!("{:<44} {:>9.1} ms {:>14.1}", format!("render {camera} {size}x{size}"), frame * 1e3, 1.0 / frame);
        }
    }
}
