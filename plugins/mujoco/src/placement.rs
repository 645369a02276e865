//! The goal's placement as privileged observation (`observation.goal = true`):
//! a fixed set of vectors defined for every task whose goal puts an object on
//! or in something, so that one expert or one multi-task policy reads any task.
//!
//! - `goal/object_pos`, `goal/object_quat` (xyzw): the object's root body;
//! - `goal/object_box`: centre and half-extents of its collision geoms, in its
//!   own frame (6 values; constant for a rigid object);
//! - `goal/target_pos`, `goal/target_quat`, `goal/target_box`: the same for the
//!   target body, or the region site (its box: the predicate's half-extents);
//! - `goal/target_inside`: 1 for `in` (the object goes inside the target's
//!   box), 0 for `on` (on top of it).

use mujoco_rs::prelude::*;

use crate::predicates::{Goal, PlacementTarget};
use crate::{mat_to_quat, wxyz_to_xyzw as xyzw};

type Data = mujoco_rs::prelude::MjData<std::sync::Arc<MjModel>>;

#[derive(Debug, Clone)]
pub struct Placement {
    object: usize,
    object_box: [f64; 6],
    target: Frame,
    target_box: [f64; 6],
    inside: bool,
}

#[derive(Debug, Clone, Copy)]
enum Frame {
    Body(usize),
    Site(usize),
}

impl Placement {
    /// From the first predicate that places an object; an error for goals
    /// without one (a drawer to open, a stove to turn on).
    pub fn new(model: &std::sync::Arc<MjModel>, goal: &Goal) -> Result<Self, String> {
        let (object, target) = goal
            .placement()
            .ok_or("observation.goal needs a goal that puts an object on or in something (an `on` or `in` predicate)")?;
        let mut data = MjData::new(model.clone());
        data.forward();
        let object_box = body_box(model, &data, object)?;
        let (target, target_box, inside) = match target {
            PlacementTarget::Body(b) => (Frame::Body(b), body_box(model, &data, b)?, false),
            PlacementTarget::Region { site, size, inside } => (Frame::Site(site), [0.0, 0.0, 0.0, size[0], size[1], size[2]], inside),
        };
        Ok(Placement { object, object_box, target, target_box, inside })
    }

    pub fn vectors(&self, data: &Data) -> Vec<(&'static str, Vec<f64>)> {
        let (target_pos, target_quat) = match self.target {
            Frame::Body(b) => (data.xpos()[b], xyzw(data.xquat()[b])),
            Frame::Site(s) => (data.site_xpos()[s], xyzw(mat_to_quat(&data.site_xmat()[s]))),
        };
        vec![
            ("goal/object_pos", data.xpos()[self.object].to_vec()),
            ("goal/object_quat", xyzw(data.xquat()[self.object]).to_vec()),
            ("goal/object_box", self.object_box.to_vec()),
            ("goal/target_pos", target_pos.to_vec()),
            ("goal/target_quat", target_quat.to_vec()),
            ("goal/target_box", self.target_box.to_vec()),
            ("goal/target_inside", vec![if self.inside { 1.0 } else { 0.0 }]),
        ]
    }
}

/// The bounding box of the collision geoms of `body` and the bodies below it,
/// in `body`'s frame: box corners, sphere/capsule/cylinder/ellipsoid bounding
/// boxes, mesh vertices.
fn body_box(model: &MjModel, data: &Data, body: usize) -> Result<[f64; 6], String> {
    let parents = model.body_parentid();
    let below = |mut b: usize| loop {
        if b == body {
            return true;
        }
        if b == 0 {
            return false;
        }
        b = parents[b] as usize;
    };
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
        if !collides || !below(model.geom_bodyid()[g] as usize) {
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
