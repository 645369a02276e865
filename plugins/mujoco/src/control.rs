//! Controllers: an action in, actuator controls out, every physics substep.
//!
//! `osc_pose` follows robosuite 1.4's OSC_POSE as LIBERO uses it (see
//! `robosuite/controllers/osc.py`): the goal is set on the first substep of a
//! control step from a scaled delta; every substep computes the operational-space
//! wrench with uncoupled position and orientation inertia, adds bias forces and a
//! nullspace posture term, and clips to the actuators' ranges.
//!
//! With `robosuite_reset_cache`, the first control step after a reset also
//! reproduces robosuite's stale controller cache: LIBERO sets its initial state
//! after the controller was built at the robot's rest pose, so the goals and the
//! first substep's kinematics come from that pose, not from the initial state.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use mujoco_rs::mujoco_c::{mjData, mjModel, mj_jacSite};
use mujoco_rs::prelude::*;

use vlaps_plugin_api::PortableState;

use crate::config::{ControllerConfig, GripperConfig};
use crate::linalg::SpdInverse;

type Data = MjData<std::sync::Arc<MjModel>>;

/// Where an arm's joints live in qpos, qvel and ctrl.
#[derive(Debug, Clone)]
pub struct Arm {
    pub qpos: Vec<usize>,
    pub dofs: Vec<usize>,
    pub actuators: Vec<usize>,
    pub ctrl_range: Vec<[f64; 2]>,
}

impl Arm {
    pub fn find(model: &MjModel, joints: &[String]) -> Result<Self, String> {
        let mut arm = Arm { qpos: Vec::new(), dofs: Vec::new(), actuators: Vec::new(), ctrl_range: Vec::new() };
        for name in joints {
            let joint = find(model, MjtObjBase::mjOBJ_JOINT, name, "joint")?;
            arm.qpos.push(model.jnt_qposadr()[joint] as usize);
            arm.dofs.push(model.jnt_dofadr()[joint] as usize);
            let actuator = (0..model.ffi().nu as usize)
                .find(|&a| {
                    model.actuator_trnid()[a][0] == joint as i32 && model.actuator_trntype()[a] == MjtTrn::mjTRN_JOINT
                })
                .ok_or_else(|| format!("no actuator drives arm joint '{name}'"))?;
            arm.actuators.push(actuator);
            arm.ctrl_range.push(model.actuator_ctrlrange()[actuator]);
        }
        Ok(arm)
    }

    fn len(&self) -> usize {
        self.qpos.len()
    }
}

pub fn find(model: &MjModel, kind: MjtObjBase, name: &str, what: &str) -> Result<usize, String> {
    model.name_to_id(kind, name).ok_or_else(|| format!("the scene has no {what} named '{name}'"))
}

/// robosuite's Panda gripper command ramp.
#[derive(Debug, Clone)]
pub struct Gripper {
    actuators: Vec<usize>,
    ranges: Vec<[f64; 2]>,
    close_signs: Vec<f64>,
    speed: f64,
    current: Vec<f64>,
}

impl Gripper {
    fn new(model: &MjModel, config: &GripperConfig) -> Result<Self, String> {
        if config.close_signs.len() != config.actuators.len() {
            return Err(format!(
                "gripper: {} close_signs for {} actuators",
                config.close_signs.len(),
                config.actuators.len()
            ));
        }
        let actuators = config
            .actuators
            .iter()
            .map(|a| find(model, MjtObjBase::mjOBJ_ACTUATOR, a, "actuator"))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Gripper {
            ranges: actuators.iter().map(|&a| model.actuator_ctrlrange()[a]).collect(),
            current: vec![0.0; actuators.len()],
            actuators,
            close_signs: config.close_signs.clone(),
            speed: config.speed,
        })
    }

    pub fn joints(&self, model: &MjModel) -> Vec<usize> {
        self.actuators.iter().map(|&a| model.jnt_qposadr()[model.actuator_trnid()[a][0] as usize] as usize).collect()
    }

    fn apply(&mut self, command: f64, ctrl: &mut [f64]) {
        let sign = if command > 0.0 {
            1.0
        } else if command < 0.0 {
            -1.0
        } else {
            0.0
        };
        for (i, &a) in self.actuators.iter().enumerate() {
            self.current[i] = (self.current[i] + self.close_signs[i] * self.speed * sign).clamp(-1.0, 1.0);
            let [low, high] = self.ranges[i];
            ctrl[a] = (high + low) / 2.0 + (high - low) / 2.0 * self.current[i];
        }
    }
}

/// What one OSC solve reads of the robot: its pose, Jacobian, inertia and joints.
#[derive(Clone)]
struct ArmState {
    ee_pos: [f64; 3],
    /// Row-major rotation matrix.
    ee_ori: [f64; 9],
    jacobian: Mat<f64>,
    mass: Mat<f64>,
    q: Vec<f64>,
    qd: Vec<f64>,
}

/// Buffers for one operational-space solve; allocated once.
struct OscWorkspace {
    arm: ArmState,
    jacp: Vec<f64>,
    jacr: Vec<f64>,
    full_mass: Vec<f64>,
    mass_inv: Mat<f64>,
    j_minv: Mat<f64>,
    lambda_inv: Mat<f64>,
    lambda: Mat<f64>,
    lambda_pos: Mat<f64>,
    lambda_ori: Mat<f64>,
    jbar: Mat<f64>,
    nullspace: Mat<f64>,
    posture: Vec<f64>,
    inverse_arm: SpdInverse,
    inverse_6: SpdInverse,
    inverse_3: SpdInverse,
}

impl OscWorkspace {
    fn new(n: usize, nv: usize) -> Self {
        OscWorkspace {
            arm: ArmState {
                ee_pos: [0.0; 3],
                ee_ori: [0.0; 9],
                jacobian: Mat::zeros(6, n),
                mass: Mat::zeros(n, n),
                q: vec![0.0; n],
                qd: vec![0.0; n],
            },
            jacp: vec![0.0; 3 * nv],
            jacr: vec![0.0; 3 * nv],
            full_mass: vec![0.0; nv * nv],
            mass_inv: Mat::zeros(n, n),
            j_minv: Mat::zeros(6, n),
            lambda_inv: Mat::zeros(6, 6),
            lambda: Mat::zeros(6, 6),
            lambda_pos: Mat::zeros(3, 3),
            lambda_ori: Mat::zeros(3, 3),
            jbar: Mat::zeros(n, 6),
            nullspace: Mat::zeros(n, n),
            posture: vec![0.0; n],
            inverse_arm: SpdInverse::new(n),
            inverse_6: SpdInverse::new(6),
            inverse_3: SpdInverse::new(3),
        }
    }
}

pub struct Osc {
    site: usize,
    arm: Arm,
    kp: f64,
    kd: f64,
    output_max: [f64; 6],
    nullspace_kp: f64,
    nullspace_kd: f64,
    rest_qpos: Vec<f64>,
    goal_pos: [f64; 3],
    /// Row-major rotation matrix.
    goal_ori: [f64; 9],
    /// The arm at `rest_qpos` at rest, if robosuite's reset cache is reproduced.
    rest: Option<ArmState>,
    /// The next control step still sees the cache from the rest pose.
    stale: bool,
    ws: OscWorkspace,
}

pub struct JointPosition {
    arm: Arm,
    kp: f64,
    kd: f64,
    output_max: f64,
    goal: Vec<f64>,
    full_mass: Vec<f64>,
}

pub enum Law {
    Osc(Box<Osc>),
    JointPosition(JointPosition),
    Ctrl { nu: usize },
}

/// A control law plus an optional gripper, driven by the last action dimensions.
pub struct Controller {
    pub law: Law,
    pub gripper: Option<Gripper>,
    /// The controls being assembled, reused across substeps.
    ctrl: Vec<f64>,
}

impl Controller {
    pub fn new(model: &std::sync::Arc<MjModel>, config: &ControllerConfig) -> Result<Self, String> {
        let nv = model.ffi().nv as usize;
        let gripper = |g: &Option<GripperConfig>| g.as_ref().map(|g| Gripper::new(model, g)).transpose();
        Ok(match config {
            ControllerConfig::OscPose {
                site,
                arm_joints,
                kp,
                damping_ratio,
                output_max,
                nullspace_kp,
                rest_qpos,
                robosuite_reset_cache,
                gripper: g,
            } => {
                let arm = Arm::find(model, arm_joints)?;
                if rest_qpos.len() != arm.len() {
                    return Err(format!(
                        "controller.rest_qpos has {} values for {} arm joints",
                        rest_qpos.len(),
                        arm.len()
                    ));
                }
                let n = arm.len();
                let mut osc = Osc {
                    site: find(model, MjtObjBase::mjOBJ_SITE, site, "site")?,
                    kp: *kp,
                    kd: 2.0 * kp.sqrt() * damping_ratio,
                    output_max: *output_max,
                    nullspace_kp: *nullspace_kp,
                    nullspace_kd: 2.0 * nullspace_kp.sqrt(),
                    rest_qpos: rest_qpos.clone(),
                    goal_pos: [0.0; 3],
                    goal_ori: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    rest: None,
                    stale: false,
                    ws: OscWorkspace::new(n, nv),
                    arm,
                };
                if *robosuite_reset_cache {
                    // robosuite builds the controller on a fresh model with the arm at its rest pose.
                    let mut data = MjData::new(model.clone());
                    for (&a, &q) in osc.arm.qpos.iter().zip(rest_qpos) {
                        data.qpos_mut()[a] = q;
                    }
                    data.forward();
                    osc.gather(&data);
                    osc.rest = Some(osc.ws.arm.clone());
                }
                Controller { law: Law::Osc(Box::new(osc)), gripper: gripper(g)?, ctrl: Vec::new() }
            }
            ControllerConfig::JointPosition { arm_joints, kp, damping_ratio, output_max, gripper: g } => {
                let arm = Arm::find(model, arm_joints)?;
                Controller {
                    law: Law::JointPosition(JointPosition {
                        goal: vec![0.0; arm.len()],
                        arm,
                        kp: *kp,
                        kd: 2.0 * kp.sqrt() * damping_ratio,
                        output_max: *output_max,
                        full_mass: vec![0.0; nv * nv],
                    }),
                    gripper: gripper(g)?,
                    ctrl: Vec::new(),
                }
            }
            ControllerConfig::Ctrl {} => {
                Controller { law: Law::Ctrl { nu: model.ffi().nu as usize }, gripper: None, ctrl: Vec::new() }
            }
        })
    }

    pub fn action_dim(&self) -> usize {
        let arm = match &self.law {
            Law::Osc(_) => 6,
            Law::JointPosition(j) => j.arm.len(),
            Law::Ctrl { nu } => *nu,
        };
        arm + self.gripper.is_some() as usize
    }

    /// Where the arm's joints are in qpos, if the law drives an arm.
    pub fn arm_qpos(&self) -> Option<&[usize]> {
        match &self.law {
            Law::Osc(o) => Some(&o.arm.qpos),
            Law::JointPosition(j) => Some(&j.arm.qpos),
            Law::Ctrl { .. } => None,
        }
    }

    /// The controlled site, if the law has one (for end-effector observations).
    pub fn site(&self) -> Option<usize> {
        match &self.law {
            Law::Osc(o) => Some(o.site),
            _ => None,
        }
    }

    /// Goals at the current pose and the gripper command at rest, as after a reset.
    /// Needs forward kinematics to be current.
    pub fn reset(&mut self, data: &Data) {
        match &mut self.law {
            Law::Osc(osc) => match &osc.rest {
                Some(rest) => {
                    osc.goal_pos = rest.ee_pos;
                    osc.goal_ori = rest.ee_ori;
                    osc.stale = true;
                }
                None => {
                    osc.goal_pos = data.site_xpos()[osc.site];
                    osc.goal_ori = data.site_xmat()[osc.site];
                }
            },
            Law::JointPosition(j) => {
                for (g, &a) in j.goal.iter_mut().zip(&j.arm.qpos) {
                    *g = data.qpos()[a];
                }
            }
            Law::Ctrl { .. } => {}
        }
        if let Some(g) = &mut self.gripper {
            g.current.fill(0.0);
        }
    }

    /// Controller state that MuJoCo's state does not hold: goals and the gripper ramp.
    pub fn save(&self, out: &mut Vec<f64>) {
        match &self.law {
            Law::Osc(o) => {
                out.extend_from_slice(&o.goal_pos);
                out.extend_from_slice(&o.goal_ori);
                out.push(o.stale as u8 as f64);
            }
            Law::JointPosition(j) => out.extend_from_slice(&j.goal),
            Law::Ctrl { .. } => {}
        }
        if let Some(g) = &self.gripper {
            out.extend_from_slice(&g.current);
        }
    }

    /// Its state as named fields of a portable state (see `portable.rs`).
    pub fn export(&self, state: &mut PortableState) {
        match &self.law {
            Law::Osc(o) => {
                state.set("controller/goal_pos", o.goal_pos.to_vec());
                state.set("controller/goal_ori", o.goal_ori.to_vec());
                state.set("controller/stale", vec![o.stale as u8 as f64]);
            }
            Law::JointPosition(j) => state.set("controller/joint_goal", j.goal.clone()),
            Law::Ctrl { .. } => {}
        }
        if let Some(g) = &self.gripper {
            state.set("controller/gripper", g.current.clone());
        }
    }

    pub fn import(&mut self, state: &PortableState) -> vlaps_plugin_api::Result<()> {
        match &mut self.law {
            Law::Osc(o) => {
                o.goal_pos.copy_from_slice(state.expect("controller/goal_pos", 3)?);
                o.goal_ori.copy_from_slice(state.expect("controller/goal_ori", 9)?);
                o.stale = state.expect("controller/stale", 1)?[0] != 0.0;
            }
            Law::JointPosition(j) => {
                let n = j.goal.len();
                j.goal.copy_from_slice(state.expect("controller/joint_goal", n)?);
            }
            Law::Ctrl { .. } => {}
        }
        if let Some(g) = &mut self.gripper {
            let n = g.current.len();
            g.current.copy_from_slice(state.expect("controller/gripper", n)?);
        }
        Ok(())
    }

    pub fn state_len(&self) -> usize {
        let law = match &self.law {
            Law::Osc(_) => 13,
            Law::JointPosition(j) => j.goal.len(),
            Law::Ctrl { .. } => 0,
        };
        law + self.gripper.as_ref().map_or(0, |g| g.current.len())
    }

    pub fn load(&mut self, state: &[f64]) {
        let mut rest = state;
        match &mut self.law {
            Law::Osc(o) => {
                o.goal_pos.copy_from_slice(&rest[..3]);
                o.goal_ori.copy_from_slice(&rest[3..12]);
                o.stale = rest[12] != 0.0;
                rest = &rest[13..];
            }
            Law::JointPosition(j) => {
                let n = j.goal.len();
                j.goal.copy_from_slice(&rest[..n]);
                rest = &rest[n..];
            }
            Law::Ctrl { .. } => {}
        }
        if let Some(g) = &mut self.gripper {
            let n = g.current.len();
            g.current.copy_from_slice(&rest[..n]);
        }
    }

    /// Sets the goal from an action (on the first substep of a control step).
    pub fn set_goal(&mut self, data: &Data, action: &[f64]) {
        match &mut self.law {
            Law::Osc(osc) => osc.set_goal(data, action),
            Law::JointPosition(j) => {
                for (i, &a) in j.arm.qpos.iter().enumerate() {
                    j.goal[i] = data.qpos()[a] + action[i].clamp(-1.0, 1.0) * j.output_max;
                }
            }
            Law::Ctrl { .. } => {}
        }
    }

    /// Computes and writes the controls for one substep. Needs `mj_forward` to be current.
    pub fn apply(&mut self, data: &mut Data, action: &[f64]) {
        self.ctrl.clear();
        self.ctrl.extend_from_slice(data.ctrl());
        match &mut self.law {
            Law::Osc(osc) => osc.apply(data, &mut self.ctrl),
            Law::JointPosition(j) => j.apply(data, &mut self.ctrl),
            Law::Ctrl { nu } => self.ctrl[..*nu].copy_from_slice(&action[..*nu]),
        }
        if let Some(g) = &mut self.gripper {
            g.apply(action[action.len() - 1], &mut self.ctrl);
        }
        data.ctrl_mut().copy_from_slice(&self.ctrl);
    }
}

/// robosuite's `axisangle2quat` then `quat2mat`, which works in float32.
fn rotation_from_axis_angle(v: [f64; 3]) -> [f64; 9] {
    let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if angle == 0.0 {
        return [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    }
    let s = (angle / 2.0).sin();
    // (w, x, y, z) in float32, as quat2mat casts it.
    let mut q =
        [(angle / 2.0).cos() as f32, (v[0] / angle * s) as f32, (v[1] / angle * s) as f32, (v[2] / angle * s) as f32];
    let n: f32 = q.iter().map(|x| x * x).sum();
    if (n as f64) < f64::EPSILON * 4.0 {
        return [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    }
    let scale = (2.0 / n as f64).sqrt() as f32;
    for x in &mut q {
        *x *= scale;
    }
    let o = |i: usize, j: usize| q[i] * q[j];
    // numpy 1.x: `1.0 - float32` is float64, float32 sums stay float32.
    [
        1.0 - o(2, 2) as f64 - o(3, 3) as f64,
        (o(1, 2) - o(3, 0)) as f64,
        (o(1, 3) + o(2, 0)) as f64,
        (o(1, 2) + o(3, 0)) as f64,
        1.0 - o(1, 1) as f64 - o(3, 3) as f64,
        (o(2, 3) - o(1, 0)) as f64,
        (o(1, 3) - o(2, 0)) as f64,
        (o(2, 3) + o(1, 0)) as f64,
        1.0 - o(1, 1) as f64 - o(2, 2) as f64,
    ]
}

fn mat3_mul(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut out = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            out[i * 3 + j] = (0..3).map(|k| a[i * 3 + k] * b[k * 3 + j]).sum();
        }
    }
    out
}

impl Osc {
    /// The arm state this substep's solve reads: the live one, or the rest-pose
    /// cache on the first substep after a reset (robosuite_reset_cache).
    fn current(&mut self, data: &Data) {
        match (&self.rest, self.stale) {
            (Some(rest), true) => self.ws.arm.clone_from(rest),
            _ => self.gather(data),
        }
    }

    fn gather(&mut self, data: &Data) {
        let model: &MjModel = data.model();
        let nv = model.ffi().nv as usize;
        let ws = &mut self.ws;
        // SAFETY: model and data are valid and the buffers hold 3 x nv values each.
        unsafe {
            mj_jacSite(
                model.ffi() as *const mjModel,
                data.ffi() as *const mjData,
                ws.jacp.as_mut_ptr(),
                ws.jacr.as_mut_ptr(),
                self.site as i32,
            );
        }
        data.full_m(&mut ws.full_mass).expect("full_m buffer is nv x nv");
        let arm = &mut ws.arm;
        for (r, &di) in self.arm.dofs.iter().enumerate() {
            for (c, &dj) in self.arm.dofs.iter().enumerate() {
                arm.mass[(r, c)] = ws.full_mass[di * nv + dj];
            }
            for k in 0..3 {
                arm.jacobian[(k, r)] = ws.jacp[k * nv + di];
                arm.jacobian[(k + 3, r)] = ws.jacr[k * nv + di];
            }
            arm.q[r] = data.qpos()[self.arm.qpos[r]];
            arm.qd[r] = data.qvel()[di];
        }
        arm.ee_pos = data.site_xpos()[self.site];
        arm.ee_ori = data.site_xmat()[self.site];
    }

    fn set_goal(&mut self, data: &Data, action: &[f64]) {
        let mut scaled = [0.0; 6];
        for i in 0..6 {
            scaled[i] = action[i].clamp(-1.0, 1.0) * self.output_max[i];
        }
        // Only the pose is needed here; `apply` gathers the Jacobian and inertia.
        let (ee_pos, ee_ori) = match (&self.rest, self.stale) {
            (Some(rest), true) => (rest.ee_pos, rest.ee_ori),
            _ => (data.site_xpos()[self.site], data.site_xmat()[self.site]),
        };
        // The orientation goal moves only with a non-zero rotation (osc.py's math.isclose test).
        if scaled[3..6].iter().any(|&x| x != 0.0) {
            self.goal_ori = mat3_mul(&rotation_from_axis_angle([scaled[3], scaled[4], scaled[5]]), &ee_ori);
        }
        for i in 0..3 {
            self.goal_pos[i] = ee_pos[i] + scaled[i];
        }
    }

    fn apply(&mut self, data: &Data, ctrl: &mut [f64]) {
        self.current(data);
        self.stale = false;
        let n = self.arm.len();
        let bias = data.qfrc_bias();
        let ws = &mut self.ws;
        let arm = &ws.arm;

        // Operational-space inertia (robosuite's opspace_matrices: inv(M), then pinv of
        // the task-space inverses, which for these positive definite matrices are inverses).
        ws.inverse_arm.compute(arm.mass.as_ref(), ws.mass_inv.as_mut());
        matmul(ws.j_minv.as_mut(), Accum::Replace, arm.jacobian.as_ref(), ws.mass_inv.as_ref(), 1.0, Par::Seq);
        matmul(ws.lambda_inv.as_mut(), Accum::Replace, ws.j_minv.as_ref(), arm.jacobian.transpose(), 1.0, Par::Seq);
        ws.inverse_6.compute(ws.lambda_inv.as_ref(), ws.lambda.as_mut());
        ws.inverse_3.compute(ws.lambda_inv.as_ref().submatrix(0, 0, 3, 3), ws.lambda_pos.as_mut());
        ws.inverse_3.compute(ws.lambda_inv.as_ref().submatrix(3, 3, 3, 3), ws.lambda_ori.as_mut());
        // Jbar = M^-1 J^T Lambda; N = I - Jbar J.
        matmul(ws.jbar.as_mut(), Accum::Replace, ws.j_minv.transpose(), ws.lambda.as_ref(), 1.0, Par::Seq);
        matmul(ws.nullspace.as_mut(), Accum::Replace, ws.jbar.as_ref(), arm.jacobian.as_ref(), -1.0, Par::Seq);
        for i in 0..n {
            ws.nullspace[(i, i)] += 1.0;
        }

        let (ee_pos, ee_ori) = (arm.ee_pos, arm.ee_ori);
        let mut velocity = [0.0; 6];
        for (k, v) in velocity.iter_mut().enumerate() {
            *v = (0..n).map(|c| arm.jacobian[(k, c)] * arm.qd[c]).sum();
        }
        // e_o = 0.5 * sum_i (current column i) x (goal column i).
        let mut ori_error = [0.0; 3];
        for i in 0..3 {
            let c = [ee_ori[i], ee_ori[3 + i], ee_ori[6 + i]];
            let d = [self.goal_ori[i], self.goal_ori[3 + i], self.goal_ori[6 + i]];
            ori_error[0] += 0.5 * (c[1] * d[2] - c[2] * d[1]);
            ori_error[1] += 0.5 * (c[2] * d[0] - c[0] * d[2]);
            ori_error[2] += 0.5 * (c[0] * d[1] - c[1] * d[0]);
        }
        let mut force = [0.0; 3];
        let mut torque = [0.0; 3];
        for k in 0..3 {
            force[k] = self.kp * (self.goal_pos[k] - ee_pos[k]) - self.kd * velocity[k];
            torque[k] = self.kp * ori_error[k] - self.kd * velocity[k + 3];
        }
        let mut wrench = [0.0; 6];
        for r in 0..3 {
            wrench[r] = (0..3).map(|c| ws.lambda_pos[(r, c)] * force[c]).sum();
            wrench[r + 3] = (0..3).map(|c| ws.lambda_ori[(r, c)] * torque[c]).sum();
        }
        // Posture in the nullspace: N^T M (kp (q0 - q) - kd qdot).
        let posture = &mut ws.posture;
        for (r, value) in posture[..n].iter_mut().enumerate() {
            *value = (0..n)
                .map(|c| {
                    arm.mass[(r, c)]
                        * (self.nullspace_kp * (self.rest_qpos[c] - arm.q[c]) - self.nullspace_kd * arm.qd[c])
                })
                .sum();
        }
        for r in 0..n {
            let task: f64 = (0..6).map(|k| arm.jacobian[(k, r)] * wrench[k]).sum();
            let null: f64 = (0..n).map(|c| ws.nullspace[(c, r)] * posture[c]).sum();
            // Bias forces are always the live ones (robosuite reads qfrc_bias as a property).
            let torque = task + bias[self.arm.dofs[r]] + null;
            let [low, high] = self.arm.ctrl_range[r];
            ctrl[self.arm.actuators[r]] = torque.clamp(low, high);
        }
    }
}

impl JointPosition {
    fn apply(&mut self, data: &Data, ctrl: &mut [f64]) {
        let n = self.arm.len();
        let nv = data.model().ffi().nv as usize;
        data.full_m(&mut self.full_mass).expect("full_m buffer is nv x nv");
        let (qpos, qvel, bias) = (data.qpos(), data.qvel(), data.qfrc_bias());
        for r in 0..n {
            let torque: f64 = (0..n)
                .map(|c| {
                    let desired = self.kp * (self.goal[c] - qpos[self.arm.qpos[c]]) - self.kd * qvel[self.arm.dofs[c]];
                    self.full_mass[self.arm.dofs[r] * nv + self.arm.dofs[c]] * desired
                })
                .sum::<f64>()
                + bias[self.arm.dofs[r]];
            let [low, high] = self.arm.ctrl_range[r];
            ctrl[self.arm.actuators[r]] = torque.clamp(low, high);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_angle_rotation_matches_robosuite() {
        // 90 degrees about z maps x to y.
        let r = rotation_from_axis_angle([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let expected = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        for (a, b) in r.iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{r:?}");
        }
        assert_eq!(rotation_from_axis_angle([0.0; 3]), [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    }
}
