//! A placement subgoal as privileged observation (see goal.rs): the object a
//! predicate puts on or in something, and where.
//!
//! - `goal/object_pos`, `goal/object_quat` (xyzw): the object's root body;
//! - `goal/object_box`: centre and half-extents of its collision geoms, in its
//!   own frame (6 values; constant for a rigid object);
//! - `goal/target_pos`, `goal/target_quat`, `goal/target_box`: the same for the
//!   target body, or the region site (its box: the predicate's half-extents);
//! - `goal/target_inside`: 1 for `in` (the object goes inside the target's
//!   box), 0 for `on` (on top of it);
//! - `goal/object_clearance`: the room around the object, for 16 directions in
//!   the table plane (angle 2 pi i / 16 from world x): how far from the
//!   object's centre a ray first meets the bounding box of a collision geom
//!   of anything but the robot and the object (fixtures included) that
//!   crosses horizontal rays at five heights, from 5 mm above the object's
//!   bottom to 10 cm above its top (exact ray tests on the geoms); at most
//!   `CLEARANCE_CAP`;
//! - `goal/object_support`: the height of what the object stands on (a ray
//!   down from its bottom), what the hand must clear when carrying it away.

use mujoco_rs::mujoco_c::{mj_rayMesh, mju_rayGeom};
use mujoco_rs::prelude::*;

use crate::predicates::{is_below, PlacementTarget};
use crate::{mat_to_quat, wxyz_to_xyzw as xyzw};

type Data = mujoco_rs::prelude::MjData<std::sync::Arc<MjModel>>;

#[derive(Debug, Clone)]
pub struct Placement {
    object: usize,
    object_box: [f64; 6],
    target: Frame,
    target_box: [f64; 6],
    inside: bool,
    /// Collision geoms that can be in the hand's way: not the robot's, not the object's.
    surroundings: Vec<usize>,
}

pub const CLEARANCE_DIRECTIONS: usize = 16;
/// The names and sizes of `vectors`, zero-filled when the current subgoal moves a joint.
pub const VECTORS: [(&str, usize); 9] = [
    ("goal/object_pos", 3),
    ("goal/object_quat", 4),
    ("goal/object_box", 6),
    ("goal/target_pos", 3),
    ("goal/target_quat", 4),
    ("goal/target_box", 6),
    ("goal/target_inside", 1),
    ("goal/object_clearance", CLEARANCE_DIRECTIONS),
    ("goal/object_support", 1),
];
pub const CLEARANCE_CAP: f64 = 0.3;
/// How far below the object `goal/object_support` looks.
const SUPPORT_DEPTH: f64 = 0.5;

#[derive(Debug, Clone, Copy)]
enum Frame {
    Body(usize),
    Site(usize),
}

impl Placement {
    /// For a predicate that puts `object` on or in `target`.
    pub fn new(model: &std::sync::Arc<MjModel>, object: usize, target: PlacementTarget) -> Result<Self, String> {
        let mut data = MjData::new(model.clone());
        data.forward();
        let object_box = body_box(model, &data, object)?;
        let (target, target_box, inside) = match target {
            PlacementTarget::Body(b) => (Frame::Body(b), body_box(model, &data, b)?, false),
            PlacementTarget::Region { site, size, inside } => {
                (Frame::Site(site), [0.0, 0.0, 0.0, size[0], size[1], size[2]], inside)
            }
        };
        let surroundings = surroundings(model, object);
        Ok(Placement { object, object_box, target, target_box, inside, surroundings })
    }

    fn target_pos(&self, data: &Data) -> [f64; 3] {
        match self.target {
            Frame::Body(b) => data.xpos()[b],
            Frame::Site(s) => data.site_xpos()[s],
        }
    }

    /// What is left to do, in metres: from the hand (when there is one) to the
    /// object, plus from the object to the target's centre. The `progress`
    /// reward is its decrease.
    pub fn remaining(&self, data: &Data, hand: Option<[f64; 3]>) -> f64 {
        let object = data.xpos()[self.object];
        let distance = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        hand.map_or(0.0, |hand| distance(hand, object)) + distance(object, self.target_pos(data))
    }

    pub fn vectors(&self, data: &Data) -> Vec<(&'static str, Vec<f64>)> {
        let target_pos = self.target_pos(data);
        let target_quat = match self.target {
            Frame::Body(b) => xyzw(data.xquat()[b]),
            Frame::Site(s) => xyzw(mat_to_quat(&data.site_xmat()[s])),
        };
        [
            ("goal/object_pos", data.xpos()[self.object].to_vec()),
            ("goal/object_quat", xyzw(data.xquat()[self.object]).to_vec()),
            ("goal/object_box", self.object_box.to_vec()),
            ("goal/target_pos", target_pos.to_vec()),
            ("goal/target_quat", target_quat.to_vec()),
            ("goal/target_box", self.target_box.to_vec()),
            ("goal/target_inside", vec![if self.inside { 1.0 } else { 0.0 }]),
        ]
        .into_iter()
        .chain({
            let (clearance, support) = self.surroundings_seen(data);
            [("goal/object_clearance", clearance), ("goal/object_support", vec![support])]
        })
        .collect()
    }

    /// The room around the object (see the module's comment) and the height
    /// of what it stands on.
    fn surroundings_seen(&self, data: &Data) -> (Vec<f64>, f64) {
        let (pos, frame) = (data.xpos()[self.object], data.xmat()[self.object]);
        let (center, half) = world_box(pos, &frame, &self.object_box);
        let (bottom, top) = (center[2] - half[2], center[2] + half[2]);
        let clearance = (0..CLEARANCE_DIRECTIONS)
            .map(|i| {
                let angle = std::f64::consts::TAU * i as f64 / CLEARANCE_DIRECTIONS as f64;
                let ray = [angle.cos(), angle.sin(), 0.0];
                // Low, halfway and at the top of the object, then above it where the hand goes.
                [bottom + 0.005, (bottom + top) / 2.0, top, top + 0.05, top + 0.10]
                    .iter()
                    .map(|&z| self.ray(data, [center[0], center[1], z], ray, CLEARANCE_CAP))
                    .fold(CLEARANCE_CAP, f64::min)
            })
            .collect();
        let start = bottom + 0.005;
        let support = start - self.ray(data, [center[0], center[1], start], [0.0, 0.0, -1.0], SUPPORT_DEPTH);
        (clearance, support)
    }

    /// Distance along the unit `ray` from `from` to the first surrounding geom, at most `cap`.
    fn ray(&self, data: &Data, from: [f64; 3], ray: [f64; 3], cap: f64) -> f64 {
        let model = data.model();
        let mut nearest = cap;
        for &g in &self.surroundings {
            let (c, h) = world_box(data.geom_xpos()[g], &data.geom_xmat()[g], &model.geom_aabb()[g]);
            if !ray_meets_box(from, ray, &c, &h, nearest) {
                continue;
            }
            let mut normal = [0.0; 3];
            let hit = match model.geom_type()[g] {
                // SAFETY: the ids and arrays are the model's and data's own, of the sizes MuJoCo reads.
                MjtGeomBase::mjGEOM_MESH => unsafe {
                    mj_rayMesh(model.ffi(), data.ffi(), g as i32, &from, &ray, &mut normal)
                },
                kind => unsafe {
                    mju_rayGeom(
                        &data.geom_xpos()[g],
                        &data.geom_xmat()[g],
                        &model.geom_size()[g],
                        &from,
                        &ray,
                        kind as i32,
                        &mut normal,
                    )
                },
            };
            if hit >= 0.0 && hit < nearest {
                nearest = hit;
            }
        }
        nearest
    }
}

/// The world-axis-aligned box around a box given in a frame (centre, half-extents).
pub(crate) fn world_box(pos: [f64; 3], frame: &[f64; 9], local: &[f64; 6]) -> ([f64; 3], [f64; 3]) {
    let center = [0, 1, 2].map(|i| pos[i] + (0..3).map(|j| frame[3 * i + j] * local[j]).sum::<f64>());
    let half = [0, 1, 2].map(|i| (0..3).map(|j| frame[3 * i + j].abs() * local[3 + j]).sum::<f64>());
    (center, half)
}

/// Whether a ray from `from` along `ray` meets the box (centre, half-extents)
/// within `reach`: the slab test, to skip the exact test for most geoms.
fn ray_meets_box(from: [f64; 3], ray: [f64; 3], center: &[f64; 3], half: &[f64; 3], reach: f64) -> bool {
    let (mut near, mut far) = (0.0_f64, reach);
    for k in 0..3 {
        let (low, high) = (center[k] - half[k] - from[k], center[k] + half[k] - from[k]);
        if ray[k].abs() < 1e-12 {
            if low > 0.0 || high < 0.0 {
                return false;
            }
            continue;
        }
        let (a, b) = (low / ray[k], high / ray[k]);
        near = near.max(a.min(b));
        far = far.min(a.max(b));
    }
    near <= far
}

/// Collision geoms outside the robot and the object: the robot is every tree
/// (a child of the world body and what hangs below it) that an actuator drives.
fn surroundings(model: &MjModel, object: usize) -> Vec<usize> {
    let parents = model.body_parentid();
    let root = |mut b: usize| {
        while b != 0 && parents[b] != 0 {
            b = parents[b] as usize;
        }
        b
    };
    let robot: Vec<usize> = (0..model.ffi().nu as usize)
        .filter(|&a| matches!(model.actuator_trntype()[a], MjtTrn::mjTRN_JOINT | MjtTrn::mjTRN_JOINTINPARENT))
        .map(|a| root(model.jnt_bodyid()[model.actuator_trnid()[a][0] as usize] as usize))
        .collect();
    (0..model.ffi().ngeom as usize)
        .filter(|&g| {
            let body = model.geom_bodyid()[g] as usize;
            let collides = model.geom_contype()[g] != 0 || model.geom_conaffinity()[g] != 0;
            let scenery = matches!(model.geom_type()[g], MjtGeomBase::mjGEOM_PLANE | MjtGeomBase::mjGEOM_HFIELD);
            collides && !scenery && !robot.contains(&root(body)) && !is_below(model, body, object)
        })
        .collect()
}

/// The bounding box of the collision geoms of `body` and the bodies below it,
/// in `body`'s frame: box corners, sphere/capsule/cylinder/ellipsoid bounding
/// boxes, mesh vertices.
fn body_box(model: &MjModel, data: &Data, body: usize) -> Result<[f64; 6], String> {
    let (origin, frame) = (data.xpos()[body], data.xmat()[body]);
    let mut low = [f64::INFINITY; 3];
    let mut high = [f64::NEG_INFINITY; 3];
    let mut add = |world: [f64; 3]| {
        let d = [world[0] - origin[0], world[1] - origin[1], world[2] - origin[2]];
        for k in 0..3 {
            // xmat is row-major world-from-body: body coordinates are R^T d.
            let local = frame[k] * d[0] + frame[3 + k] * d[1] + frame[6 + k] * d[2];
            low[k] = low[k].min(local);
            high[k] = high[k].max(local);
        }
    };
    for g in 0..model.ffi().ngeom as usize {
        let collides = model.geom_contype()[g] != 0 || model.geom_conaffinity()[g] != 0;
        if !collides || !is_below(model, model.geom_bodyid()[g] as usize, body) {
            continue;
        }
        let (pos, mat) = (data.geom_xpos()[g], data.geom_xmat()[g]);
        let to_world = |p: [f64; 3]| {
            [
                pos[0] + mat[0] * p[0] + mat[1] * p[1] + mat[2] * p[2],
                pos[1] + mat[3] * p[0] + mat[4] * p[1] + mat[5] * p[2],
                pos[2] + mat[6] * p[0] + mat[7] * p[1] + mat[8] * p[2],
            ]
        };
        let size = model.geom_size()[g];
        let half = match model.geom_type()[g] {
            MjtGeomBase::mjGEOM_MESH => {
                let mesh = model.geom_dataid()[g] as usize;
                let first = model.mesh_vertadr()[mesh] as usize;
                let count = model.mesh_vertnum()[mesh] as usize;
                for v in &model.mesh_vert()[first..first + count] {
                    add(to_world([v[0] as f64, v[1] as f64, v[2] as f64]));
                }
                continue;
            }
            MjtGeomBase::mjGEOM_BOX | MjtGeomBase::mjGEOM_ELLIPSOID => size,
            MjtGeomBase::mjGEOM_SPHERE => [size[0]; 3],
            MjtGeomBase::mjGEOM_CAPSULE => [size[0], size[0], size[1] + size[0]],
            MjtGeomBase::mjGEOM_CYLINDER => [size[0], size[0], size[1]],
            // Planes and height fields are scenery, not objects to grasp.
            _ => continue,
        };
        for corner in 0..8 {
            let sign = |bit: usize| if corner >> bit & 1 == 1 { 1.0 } else { -1.0 };
            add(to_world([sign(0) * half[0], sign(1) * half[1], sign(2) * half[2]]));
        }
    }
    if low[0] > high[0] {
        let name = model.id_to_name(MjtObjBase::mjOBJ_BODY, body).unwrap_or("?");
        return Err(format!("observation.goal: body '{name}' has no collision geoms to measure"));
    }
    Ok([
        (low[0] + high[0]) / 2.0,
        (low[1] + high[1]) / 2.0,
        (low[2] + high[2]) / 2.0,
        (high[0] - low[0]) / 2.0,
        (high[1] - low[1]) / 2.0,
        (high[2] - low[2]) / 2.0,
    ])
}
