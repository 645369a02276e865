//! Speed of the MuJoCo world model on the shipped Panda scene, against bare
//! `mj_step` on the same model in the same run:
//!
//!     cargo bench -p vlaps-plugin-mujoco
//!
//! Prints the median of several timed repeats of each measurement.

use std::path::PathBuf;
use std::time::Instant;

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

fn world(body: &str) -> MujocoWorld {
    let config: Config = parse_plugin_config(body).unwrap();
    MujocoWorld::new(config, repo()).unwrap()
}

fn panda(size: u32) -> MujocoWorld {
    world(&format!(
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
    ))
}

/// The control step against its own substeps as bare `mj_step`s: the same
/// model, state and controls (recorded from the control steps), so the same
/// physics. The two alternate in each of 9 repeats so that both see the same
/// machine; the ratio is the median of the repeats' ratios.
fn control_against_bare(name: &str, w: &mut MujocoWorld) {
    w.reset(0, 0).unwrap();
    let state = w.save_state().unwrap();
    let substeps = w.substeps();
    let steps = 40;
    // Small motions, gripper open, so the arm stays in its workspace.
    let actions: Vec<f32> = (0..steps)
        .flat_map(|t| {
            let s = (t as f32 * 0.2).sin() * 0.3;
            [s, -s, 0.5 * s, 0.0, 0.0, 0.0, -1.0]
        })
        .collect();
    let trace = w.control_trace(&actions);
    let mut samples = Vec::new();
    for _ in 0..9 {
        w.restore_state(&state).unwrap();
        let start = Instant::now();
        w.bare_mj_steps(&trace);
        let bare = start.elapsed().as_secs_f64() / (substeps * steps) as f64;
        w.restore_state(&state).unwrap();
        let start = Instant::now();
        w.step(&actions).unwrap();
        let control = start.elapsed().as_secs_f64() / steps as f64;
        samples.push((control / (substeps as f64 * bare), bare, control));
    }
    let median = |i: usize| {
        let mut v: Vec<f64> = samples.iter().map(|s| [s.0, s.1, s.2][i]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!("{name}: bare mj_step {:.1} us, control step ({substeps} substeps, OSC, checks, no rendering) {:.0} us, ratio {:.2}x (median of 9 alternating repeats)",
        median(1) * 1e6, median(2) * 1e6, median(0));
}

fn main() {
    let mut w = panda(128);
    control_against_bare("Panda pick-and-place", &mut w);
    let libero = repo().join(".deps/libero/libero_object/0/task.toml");
    if libero.is_file() {
        control_against_bare("LIBERO libero_object/0", &mut world("libero = \"libero_object/0\""));
    } else {
        println!("LIBERO libero_object/0: not exported (tools/libero/setup libero_object/0)");
    }

    let state = w.save_state().unwrap();
    let save = time_per_call(7, 20000, || {
        std::hint::black_box(w.save_state().unwrap());
    });
    let restore = time_per_call(7, 20000, || {
        w.restore_state(&state).unwrap();
    });
    let row = |name: &str, secs: f64| println!("{name:<44} {:>9.1} us {:>14.0}", secs * 1e6, 1.0 / secs);
    println!("{:<44} {:>12} {:>14}", "measurement (Panda scene)", "time", "per second");
    row("save_state", save);
    row("restore_state", restore);
    println!("state size: {} bytes", state.len());

    for size in [128, 256] {
        let mut w = panda(size);
        for camera in ["agentview", "robot0_eye_in_hand"] {
            let names = [camera.to_string()];
            let frame = time_per_call(5, 10, || {
                w.observe(&names).unwrap();
            });
            println!("{:<44} {:>9.1} ms {:>14.1}", format!("render {camera} {size}x{size}"), frame * 1e3, 1.0 / frame);
        }
    }
}
