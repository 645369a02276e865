//! Writes the initial states of the shipped Panda scene: the robot at its home
//! pose, the cube and the plate at random, separated places on the table.
//!
//!     cargo run -p vlaps-plugin-mujoco --example panda_init_states -- configs/panda/init_states.npy

use mujoco_rs::prelude::*;
use vlaps_search::rng::Rng;

fn main() {
    let out = std::env::args().nth(1).unwrap_or_else(|| "configs/panda/init_states.npy".into());
    let model = MjModel::from_xml("configs/panda/scene.xml").expect("run from the repository root");
    let mut data = MjData::new(&model);
    let home = model.name_to_id(MjtObjBase::mjOBJ_KEY, "home").expect("keyframe home");
    let joint = |name| model.jnt_qposadr()[model.name_to_id(MjtObjBase::mjOBJ_JOINT, name).unwrap()] as usize;
    let (cube, plate) = (joint("cube_joint"), joint("plate_joint"));
    let (nq, nv) = (model.ffi().nq as usize, model.ffi().nv as usize);
    let mut rng = Rng::new(2024);
    let mut rows = Vec::new();
    let count = 50;
    while rows.len() < count * (1 + nq + nv) {
        let c = [-0.08 + 0.2 * rng.next_f64(), -0.22 + 0.2 * rng.next_f64()];
        let p = [-0.05 + 0.2 * rng.next_f64(), 0.08 + 0.17 * rng.next_f64()];
        if ((c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2)).sqrt() < 0.15 {
            continue;
        }
        data.reset_keyframe(home).unwrap();
        // Within 15 degrees of the gripper's yaw, so a top-down grasp closes on two faces.
        let yaw = std::f64::consts::FRAC_PI_6 * (rng.next_f64() - 0.5);
        data.qpos_mut()[cube..cube + 7].copy_from_slice(&[
            c[0],
            c[1],
            0.82,
            (yaw / 2.0).cos(),
            0.0,
            0.0,
            (yaw / 2.0).sin(),
        ]);
        data.qpos_mut()[plate..plate + 7].copy_from_slice(&[p[0], p[1], 0.805, 1.0, 0.0, 0.0, 0.0]);
        rows.push(0.0);
        rows.extend_from_slice(data.qpos());
        rows.extend(std::iter::repeat_n(0.0, nv));
    }
    vlaps_npy::write(std::path::Path::new(&out), &[count, 1 + nq + nv], &rows, vlaps_npy::Dtype::F64)
        .unwrap_or_else(|e| panic!("{e}"));
    println!("wrote {count} initial states of {} values to {out}", 1 + nq + nv);
}
