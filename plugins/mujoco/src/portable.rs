//! The world's state as named arrays, which a `[real_world]` (LIBERO's own env,
//! or another copy of this world) hands to the search world, and the
//! perturbations `search.verify` applies to its copies.
//!
//! Field names: `time`, `qpos`, `qvel`, `act`, `qacc_warmstart` (MuJoCo's);
//! `controller/goal_pos`, `controller/goal_ori` (row-major), `controller/stale`
//! (OSC), or `controller/joint_goal`; `controller/gripper` (the gripper ramp);
//! with robosuite's clock, `observation/clock` (time since the last sample,
//! whether the period has sampled), `observation/qpos` (the kinematics it
//! sampled) and `observation/<vector>` for each LIBERO vector it took
//! (`observation/robot0_eef_pos`, ...: robosuite's own values, which mix the
//! substep's kinematics with its integrated qpos).

use std::sync::Arc;

use mujoco_rs::mujoco_c::{mj_deleteData, mj_makeData, mj_setConst};
use mujoco_rs::prelude::*;
use vlaps_plugin_api::rng::Rng;
use vlaps_plugin_api::{Perturbation, PortableState};

use crate::{Active, MujocoWorld, STATE_SPEC};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    Friction,
    Mass,
    Damping,
}

/// Multiplies every geom's friction, every body's mass and inertia, and every
/// dof's damping by the factor `factor` gives for that element, then
/// recomputes the constants MuJoCo's compiler derives from them.
pub fn scale_physics(model: &mut MjModel, mut factor: impl FnMut(Quantity) -> f64) {
    for row in model.geom_friction_mut() {
        let f = factor(Quantity::Friction);
        row.iter_mut().for_each(|x| *x *= f);
    }
    // Body 0 is the world.
    for body in 1..model.ffi().nbody as usize {
        let m = factor(Quantity::Mass);
        model.body_mass_mut()[body] *= m;
        model.body_inertia_mut()[body].iter_mut().for_each(|x| *x *= m);
    }
    for d in model.dof_damping_mut() {
        *d *= factor(Quantity::Damping);
    }
    // SAFETY: a scratch mjData made for this model; mj_setConst writes only
    // derived model fields (subtree masses, inverse weights) and the scratch data.
    unsafe {
        let data = mj_makeData(model.ffi());
        mj_setConst(model.ffi_mut(), data);
        mj_deleteData(data);
    }
}

impl MujocoWorld {
    pub(crate) fn export(&self) -> PortableState {
        let a = &self.active;
        let mut state = PortableState::default();
        state.set("time", vec![a.data.time()]);
        state.set("qpos", a.data.qpos().to_vec());
        state.set("qvel", a.data.qvel().to_vec());
        state.set("act", a.data.act().to_vec());
        state.set("qacc_warmstart", a.data.qacc_warmstart().to_vec());
        a.controller.export(&mut state);
        if let Some(sample) = &a.sample {
            let mut clock = Vec::new();
            sample.clock.save(&mut clock);
            state.set("observation/clock", clock);
            state.set("observation/qpos", sample.qpos.clone());
            for v in &sample.vectors {
                state.set(&format!("observation/{}", v.name), v.values.iter().map(|&x| x as f64).collect());
            }
        }
        state
    }

    pub(crate) fn import(&mut self, state: &PortableState) -> vlaps_plugin_api::Result<()> {
        let a = &mut self.active;
        let model = a.scene.model.clone();
        let (nq, nv, na) = (model.ffi().nq as usize, model.ffi().nv as usize, model.ffi().na as usize);
        // What the fields below cover must be the whole of a saved state's physics.
        vlaps_plugin_api::ensure!(
            model.state_size(STATE_SPEC) == 1 + nq + 2 * nv + na,
            "this scene has plugin or history state, which a portable state does not carry"
        );
        let time = state.expect("time", 1)?[0];
        a.data.qpos_mut().copy_from_slice(state.expect("qpos", nq)?);
        a.data.qvel_mut().copy_from_slice(state.expect("qvel", nv)?);
        a.data.act_mut().copy_from_slice(state.expect("act", na)?);
        a.data.qacc_warmstart_mut().copy_from_slice(state.expect("qacc_warmstart", nv)?);
        // SAFETY: writing a plain number into mjData's time field.
        unsafe { a.data.ffi_mut().time = time };
        a.controller.import(state)?;
        if let Some(sample) = &mut a.sample {
            sample.clock.load(state.expect("observation/clock", 2)?);
            sample.qpos = state.expect("observation/qpos", nq)?.to_vec();
            for v in &mut sample.vectors {
                let values = state.expect(&format!("observation/{}", v.name), v.values.len())?;
                v.values.iter_mut().zip(values).for_each(|(x, &y)| *x = y as f32);
            }
        }
        a.derived_current = false;
        Ok(())
    }

    pub(crate) fn perturb_copy(&mut self, perturbation: &Perturbation, seed: u64) -> Result<(), String> {
        let mut rng = Rng::new(seed);
        if perturbation.touches_physics() {
            let mut model = (*self.active.scene.model).clone();
            scale_physics(&mut model, |quantity| {
                rng.factor(match quantity {
                    Quantity::Friction => perturbation.friction,
                    Quantity::Mass => perturbation.mass,
                    Quantity::Damping => perturbation.damping,
                })
            });
            let scene = Arc::new(self.active.scene.with_model(model));
            let state = self.save();
            self.active = Self::activate_scene(&self.shared, self.active.task, scene)?;
            self.restore(&state)?;
        }
        let a: &mut Active = &mut self.active;
        let model = a.scene.model.clone();
        for joint in 0..model.ffi().njnt as usize {
            let adr = model.jnt_qposadr()[joint] as usize;
            // Free joints: their position only; ball joints: none (quaternions).
            let scalars = match model.jnt_type()[joint] {
                MjtJoint::mjJNT_FREE => 3,
                MjtJoint::mjJNT_BALL => 0,
                _ => 1,
            };
            for q in &mut a.data.qpos_mut()[adr..adr + scalars] {
                *q += perturbation.qpos * rng.normal();
            }
        }
        for v in a.data.qvel_mut() {
            *v += perturbation.qvel * rng.normal();
        }
        a.derived_current = false;
        Ok(())
    }
}
