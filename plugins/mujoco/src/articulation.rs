//! An articulated subgoal as privileged observation: a drawer to open or
//! close, a knob to turn, a door to shut. What an expert needs to work the
//! joint is where to take hold of it (the handle) and which way to move it.

use mujoco_rs::prelude::*;

use crate::placement::world_box;
use crate::predicates::{is_below, Joint, Kind};
use crate::{mat_to_quat, wxyz_to_xyzw as xyzw};

type Data = MjData<std::sync::Arc<MjModel>>;

/// A moving part whose every collision geom stays this close to its hinge is
/// a knob (taken by its top); farther, a door (taken by its far edge).
const KNOB_REACH: f64 = 0.1;

#[derive(Debug, Clone)]
pub struct Articulation {
    /// The predicate's joints, each with the geom to take hold of.
    joints: Vec<(Joint, usize)>,
    goal: f64,
    /// Whether the predicate needs q to rise past `goal`.
    rising: bool,
    hinge: bool,
    /// Every joint must pass (`close`, `turn_off`), or one (`open`, `turn_on`).
    all: bool,
}

impl Articulation {
    pub fn new(
        model: &std::sync::Arc<MjModel>,
        kind: Kind,
        joints: &[Joint],
        goal: f64,
        rising: bool,
    ) -> Result<Self, String> {
        let mut data = MjData::new(model.clone());
        data.forward();
        let first = joints.first().ok_or("an articulated predicate needs at least one joint")?;
        let hinge = match model.jnt_type()[first.id] {
            MjtJoint::mjJNT_HINGE => true,
            MjtJoint::mjJNT_SLIDE => false,
            _ => return Err("observation.goal: an articulated predicate's joints must be hinges or slides".into()),
        };
        // Which way the part opens (or turns on): q rises for it when the
        // predicate needs q to rise, unless the predicate closes or turns off.
        let opening = match kind {
            Kind::Close | Kind::TurnOff => !rising,
            _ => rising,
        };
        let joints = joints
            .iter()
            .map(|&joint| handle(model, &data, joint.id, hinge, opening).map(|geom| (joint, geom)))
            .collect::<Result<_, String>>()?;
        let all = matches!(kind, Kind::Close | Kind::TurnOff);
        Ok(Articulation { joints, goal, rising, hinge, all })
    }

    fn passed(&self, q: f64) -> bool {
        if self.rising {
            q >= self.goal
        } else {
            q < self.goal
        }
    }

    /// The joint to work now: the first that has not passed, when all must.
    fn current(&self, data: &Data) -> (Joint, usize) {
        let pending = |(j, _): &&(Joint, usize)| !self.passed(data.qpos()[j.qpos]);
        match self.all {
            true => *self.joints.iter().find(pending).unwrap_or(&self.joints[0]),
            false => self.joints[0],
        }
    }

    /// What is left: from the hand to the handle, plus the joint's way to its
    /// goal (radians at a 5 cm lever for a hinge).
    pub fn remaining(&self, data: &Data, hand: Option<[f64; 3]>) -> f64 {
        let (joint, geom) = self.current(data);
        let lever = if self.hinge { 0.05 } else { 1.0 };
        let gap = match self.passed(data.qpos()[joint.qpos]) {
            true => 0.0,
            false => (data.qpos()[joint.qpos] - self.goal).abs() * lever,
        };
        let handle = handle_center(data, geom);
        let reach = hand.map_or(0.0, |h| (0..3).map(|k| (h[k] - handle[k]).powi(2)).sum::<f64>().sqrt());
        reach + gap
    }

    pub fn vectors(&self, data: &Data) -> Vec<(&'static str, Vec<f64>)> {
        let model = data.model();
        let (joint, geom) = self.current(data);
        let half = &model.geom_aabb()[geom][3..6];
        vec![
            ("goal/handle_pos", handle_center(data, geom).to_vec()),
            ("goal/handle_quat", xyzw(mat_to_quat(&data.geom_xmat()[geom])).to_vec()),
            ("goal/handle_box", vec![0.0, 0.0, 0.0, half[0], half[1], half[2]]),
            ("goal/joint_anchor", data.xanchor()[joint.id].to_vec()),
            ("goal/joint_axis", data.xaxis()[joint.id].to_vec()),
            ("goal/joint_hinge", vec![if self.hinge { 1.0 } else { 0.0 }]),
            ("goal/joint_pos", vec![data.qpos()[joint.qpos]]),
            ("goal/joint_goal", vec![self.goal]),
            ("goal/joint_sense", vec![if self.rising { 1.0 } else { -1.0 }]),
        ]
    }
}

/// The sizes of `vectors`, zero-filled when the current subgoal is a placement.
pub const VECTORS: [(&str, usize); 9] = [
    ("goal/handle_pos", 3),
    ("goal/handle_quat", 4),
    ("goal/handle_box", 6),
    ("goal/joint_anchor", 3),
    ("goal/joint_axis", 3),
    ("goal/joint_hinge", 1),
    ("goal/joint_pos", 1),
    ("goal/joint_goal", 1),
    ("goal/joint_sense", 1),
];

/// A geom's bounding box in the world, axis-aligned: centre and half-extents.
fn geom_box(data: &Data, geom: usize) -> ([f64; 3], [f64; 3]) {
    world_box(data.geom_xpos()[geom], &data.geom_xmat()[geom], &data.model().geom_aabb()[geom])
}

fn handle_center(data: &Data, geom: usize) -> [f64; 3] {
    geom_box(data, geom).0
}

/// The collision geom of the part `joint` moves to take hold of: for a slide,
/// the one farthest out in the opening direction (a drawer's handle); for a
/// hinge, the top of a knob or the far edge of a door.
fn handle(model: &MjModel, data: &Data, joint: usize, hinge: bool, opening: bool) -> Result<usize, String> {
    let part = model.jnt_bodyid()[joint] as usize;
    let geoms: Vec<usize> = (0..model.ffi().ngeom as usize)
        .filter(|&g| model.geom_contype()[g] != 0 || model.geom_conaffinity()[g] != 0)
        .filter(|&g| is_below(model, model.geom_bodyid()[g] as usize, part))
        .collect();
    let (axis, anchor) = (data.xaxis()[joint], data.xanchor()[joint]);
    let from_axis = |g: usize| {
        let center = handle_center(data, g);
        let d: Vec<f64> = (0..3).map(|k| center[k] - anchor[k]).collect();
        let along: f64 = (0..3).map(|k| d[k] * axis[k]).sum();
        (0..3).map(|k| (d[k] - along * axis[k]).powi(2)).sum::<f64>().sqrt()
    };
    let score = |g: usize| -> f64 {
        let (c, half) = geom_box(data, g);
        match hinge {
            false => (0..3).map(|k| c[k] * axis[k]).sum::<f64>() * if opening { 1.0 } else { -1.0 },
            true if geoms.iter().all(|&g| from_axis(g) < KNOB_REACH) => c[2] + half[2],
            true => from_axis(g),
        }
    };
    geoms.iter().copied().max_by(|&a, &b| score(a).total_cmp(&score(b))).ok_or_else(|| {
        let name = model.id_to_name(MjtObjBase::mjOBJ_JOINT, joint).unwrap_or("?");
        format!("observation.goal: joint '{name}' moves no collision geom to take hold of")
    })
}
