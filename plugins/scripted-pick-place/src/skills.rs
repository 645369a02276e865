//! The expert's skills beyond pick and place, each a function of one
//! observation: pull a drawer open by its handle, push a drawer or a door
//! shut, turn a knob, push a flat object along the table. As in the pick
//! and place, the phase is read from the scene, never remembered.

use std::f64::consts::PI;

use crate::geometry::{
    add, dot, hand_frame, nearest_equivalent, norm, rotation_between, sub, xy_distance, yaw_of, Mat3, Solid, Vec3, View,
};

/// A step's command: where the grip site should go, how the hand should turn
/// (world axis-angle), and the gripper (+1 close, -1 open, 0 hold).
pub struct Command {
    pub goal: Vec3,
    pub rotation: Vec3,
    pub grip: f64,
}

/// The hand as the expert sees it.
pub struct HandView {
    pub eef: Vec3,
    pub frame: Mat3,
    pub opening: f64,
}

impl HandView {
    /// The direction the fingers point (the grip site's z axis).
    pub fn pointing(&self) -> Vec3 {
        [self.frame[0][2], self.frame[1][2], self.frame[2][2]]
    }

    /// Whether the hand points down, within `tolerance` radians.
    pub fn points_down(&self, tolerance: f64) -> bool {
        -self.pointing()[2] > tolerance.cos()
    }
}

/// What an articulated subgoal asks (`goal/handle_*`, `goal/joint_*`).
pub struct JointView {
    pub handle: Solid,
    pub anchor: Vec3,
    pub axis: Vec3,
    pub hinge: bool,
    pub q: f64,
    pub goal: f64,
    /// +1 when q must rise.
    pub sense: f64,
    /// `open` or `turn_on`: the part moves out of its rest.
    pub opens: bool,
}

/// Distances the skills keep (metres).
const APPROACH: f64 = 0.08;
/// A flat object (a plate) is pushed by the inside of its rim, this far in
/// from its edge, and needs this much room beyond its edge for the hand's
/// back (half its thickness across the closing axis, less the inset).
const PUSH_INSET: f64 = 0.025;
const PUSH_ROOM: f64 = 0.03;
/// How far a drawer is pushed past its goal, so that it stays there.
const SLIDE_MARGIN: f64 = 0.015;
/// How far ahead of the hand a pulled handle is aimed.
const PULL: f64 = 0.05;

fn unit(v: Vec3) -> Vec3 {
    let n = norm(v).max(1e-12);
    v.map(|x| x / n)
}

fn scale(v: Vec3, s: f64) -> Vec3 {
    v.map(|x| x * s)
}

fn horizontal(v: Vec3) -> Vec3 {
    unit([v[0], v[1], 0.0])
}

/// How far the box reaches from its centre along the unit `d`.
fn extent_along(solid: &Solid, d: Vec3) -> f64 {
    (0..3).map(|k| dot([solid.frame[0][k], solid.frame[1][k], solid.frame[2][k]], d).abs() * solid.half[k]).sum()
}

/// The hand pointing along the horizontal `pointing`, closing along `closing`
/// (perpendicular to it), of the two signs of `closing` the one nearer the
/// hand's present frame.
fn pointing_frame(hand: &HandView, pointing: Vec3, closing: Vec3) -> Mat3 {
    let frame = |x: Vec3| {
        let z = pointing;
        let y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]];
        [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
    };
    let turn = |m: &Mat3| norm(rotation_between(&hand.frame, m));
    let (a, b) = (frame(closing), frame(scale(closing, -1.0)));
    if turn(&a) <= turn(&b) {
        a
    } else {
        b
    }
}

/// Leave a handle the hand holds sideways: open, back away along the fingers
/// and up, and turn to point down again.
pub fn back_away(hand: &HandView) -> Command {
    let back = scale(hand.pointing(), -0.05);
    Command {
        goal: add(hand.eef, [back[0], back[1], 0.02]),
        rotation: rotation_between(&hand.frame, &hand_frame(yaw_of(&hand.frame))),
        grip: -1.0,
    }
}

/// Go to `to`: from farther than `near` away (in the table plane), up to
/// `altitude` first and across at that height, then straight to it.
fn over_the_top(hand: &HandView, to: Vec3, altitude: f64, near: f64, rotation: Vec3, grip: f64) -> Command {
    let goal = if xy_distance(hand.eef, to) > near {
        if hand.eef[2] < altitude - 0.03 {
            [hand.eef[0], hand.eef[1], altitude]
        } else {
            [to[0], to[1], altitude]
        }
    } else {
        to
    };
    Command { goal, rotation, grip }
}

/// The skill for an articulated subgoal.
pub fn work_joint(hand: &HandView, joint: &JointView, held_margin: f64) -> Command {
    match (joint.hinge, knob(joint)) {
        (false, _) if joint.opens => pull_drawer(hand, joint, held_margin),
        (false, _) => push_drawer(hand, joint),
        (true, Some(long)) => turn_knob(hand, joint, long),
        (true, None) => push_door(hand, joint),
    }
}

/// The direction the handle must move (world, horizontal for the suites' fixtures).
fn motion(joint: &JointView) -> Vec3 {
    match joint.hinge {
        false => scale(joint.axis, joint.sense),
        true => {
            let r = sub(joint.handle.world_center(), joint.anchor);
            let a = joint.axis;
            let tangent = [a[1] * r[2] - a[2] * r[1], a[2] * r[0] - a[0] * r[2], a[0] * r[1] - a[1] * r[0]];
            unit(scale(tangent, joint.sense))
        }
    }
}

/// Pull a drawer: the hand level, pointing at the drawer, closing vertically
/// on the handle bar; once closed on it, pull along the slide.
fn pull_drawer(hand: &HandView, joint: &JointView, held_margin: f64) -> Command {
    let out = horizontal(motion(joint));
    let frame = pointing_frame(hand, scale(out, -1.0), [0.0, 0.0, 1.0]);
    let handle = joint.handle.world_center();
    let thickness = 2.0 * extent_along(&joint.handle, [0.0, 0.0, 1.0]);
    let grasp = handle;
    let approach = add(handle, scale(out, extent_along(&joint.handle, out) + APPROACH));
    let at_grasp = norm(sub(hand.eef, grasp)) < 0.015;
    if at_grasp && hand.opening < thickness + held_margin {
        // At full speed: the drawer runs on past its goal, so that it stays
        // open when the hand lets go.
        let goal = add(hand.eef, scale(out, PULL));
        return Command { goal, rotation: rotation_between(&hand.frame, &frame), grip: 1.0 };
    }
    let turned = norm(rotation_between(&hand.frame, &frame)) < 0.15;
    // On the line in front of the handle: go in, open, and close at the bar.
    let ahead = dot(sub(hand.eef, handle), out);
    let off_line = norm(sub(sub(hand.eef, handle), scale(out, ahead)));
    if turned && off_line < 0.012 && ahead < extent_along(&joint.handle, out) + APPROACH + 0.01 {
        let grip = if at_grasp { 1.0 } else { -1.0 };
        return Command { goal: grasp, rotation: rotation_between(&hand.frame, &frame), grip };
    }
    over_the_top(hand, approach, handle[2] + 0.15, 0.03, rotation_between(&hand.frame, &frame), -1.0)
}

/// Push a drawer shut: the hand level, pointing at it, fingers closed,
/// against the handle's face.
fn push_drawer(hand: &HandView, joint: &JointView) -> Command {
    let inward = horizontal(motion(joint));
    let out = scale(inward, -1.0);
    let across = [-out[1], out[0], 0.0];
    let frame = pointing_frame(hand, inward, across);
    let handle = joint.handle.world_center();
    let face = add(handle, scale(out, extent_along(&joint.handle, out) + 0.012));
    let approach = add(face, scale(out, APPROACH));
    let ahead = dot(sub(hand.eef, face), out);
    let off_line = norm(sub(sub(hand.eef, face), scale(out, ahead)));
    let turned = norm(rotation_between(&hand.frame, &frame)) < 0.15;
    if turned && off_line < 0.015 && ahead < APPROACH + 0.01 && hand.opening < 0.01 {
        let push = (joint.q - joint.goal).abs() + SLIDE_MARGIN;
        return Command {
            goal: add(face, scale(inward, push.min(0.05))),
            rotation: rotation_between(&hand.frame, &frame),
            grip: 1.0,
        };
    }
    if turned && off_line < 0.015 && ahead < APPROACH + 0.01 {
        return Command { goal: hand.eef, rotation: rotation_between(&hand.frame, &frame), grip: 1.0 };
    }
    over_the_top(hand, approach, handle[2] + 0.15, 0.03, rotation_between(&hand.frame, &frame), 1.0)
}

/// For a knob (a hinge whose handle is small and about a vertical axis): the
/// handle's long horizontal direction, across which the fingers take it.
fn knob(joint: &JointView) -> Option<Vec3> {
    if joint.axis[2].abs() < 0.9 || norm(joint.handle.half) > 0.1 {
        return None;
    }
    let h = &joint.handle;
    let column = |k: usize| [h.frame[0][k], h.frame[1][k], h.frame[2][k]];
    (0..3)
        .filter(|&k| column(k)[2].abs() < 0.7)
        .max_by(|&a, &b| h.half[a].total_cmp(&h.half[b]))
        .map(|k| horizontal(column(k)))
}

/// Turn a knob: push the end of its ridge that is farther from the axis
/// sideways, round the axis, with the fingers closed.
fn turn_knob(hand: &HandView, joint: &JointView, long: Vec3) -> Command {
    let handle = joint.handle.world_center();
    let (bottom, top) = joint.handle.z_range();
    let half_long = extent_along(&joint.handle, long);
    let ends = [add(handle, scale(long, half_long)), add(handle, scale(long, -half_long))];
    let lever_of = |p: Vec3| sub([p[0], p[1], 0.0], [joint.anchor[0], joint.anchor[1], 0.0]);
    let end = if norm(lever_of(ends[0])) >= norm(lever_of(ends[1])) { ends[0] } else { ends[1] };
    let lever = lever_of(end);
    let radius = norm(lever);
    let out = unit(lever);
    let a = joint.axis;
    let turn = [a[1] * out[2] - a[2] * out[1], a[2] * out[0] - a[0] * out[2], a[0] * out[1] - a[1] * out[0]];
    let push = horizontal(scale(turn, joint.sense));
    // The pads reach from the grip site up: level with the ridge's upper part.
    let z = bottom + 0.6 * (top - bottom);
    let on_ridge = add([joint.anchor[0], joint.anchor[1], z], scale(out, radius - 0.008));
    let start = add(on_ridge, scale(push, -0.02));
    let yaw = nearest_equivalent(out[1].atan2(out[0]), yaw_of(&hand.frame));
    let rotation = rotation_between(&hand.frame, &hand_frame(yaw));
    let behind = dot(sub(on_ridge, hand.eef), push);
    let beside = xy_distance(add(hand.eef, scale(push, behind)), on_ridge);
    if beside < 0.02 && (-0.005..0.035).contains(&behind) && (hand.eef[2] - z).abs() < 0.015 {
        return Command { goal: add(on_ridge, scale(push, 0.03)), rotation, grip: 1.0 };
    }
    over_the_top(hand, start, top + 0.05, 0.02, rotation, 1.0)
}

/// Push a door shut: the hand pointing down, fingers closed, against the
/// door's free edge from the side it swings away from.
fn push_door(hand: &HandView, joint: &JointView) -> Command {
    let handle = joint.handle.world_center();
    let push = horizontal(motion(joint));
    let (_, top) = joint.handle.z_range();
    let contact = add(handle, scale(push, -(extent_along(&joint.handle, push) + 0.015)));
    let yaw = nearest_equivalent(push[1].atan2(push[0]) + PI / 2.0, yaw_of(&hand.frame));
    let rotation = rotation_between(&hand.frame, &hand_frame(yaw));
    let behind = dot(sub(contact, hand.eef), push);
    let off_line = xy_distance(add(hand.eef, scale(push, behind)), contact);
    if off_line < 0.02 && behind > -0.03 && (hand.eef[2] - contact[2]).abs() < 0.03 {
        return Command { goal: add(contact, scale(push, 0.05)), rotation, grip: 1.0 };
    }
    over_the_top(hand, contact, top + 0.05, 0.02, rotation, 1.0)
}

/// Push a flat object too wide to take (a plate) towards `aim`: fingers
/// closed, low against the inside of its far rim, along the line to the aim, or, where the hand has
/// no room behind the object for that (`View::clearance_towards`), along the
/// roomy direction nearest it (away from a cabinet first).
pub fn push_object(hand: &HandView, view: &View, aim: Vec3) -> Command {
    let object = &view.object;
    let center = object.world_center();
    let (bottom, top) = object.z_range();
    let distance = xy_distance(aim, center);
    let direct = horizontal(sub(aim, center));
    // Behind the object and to either side of behind: the hand is long across the push.
    let room = |d: Vec3| {
        let back = d[1].atan2(d[0]) + PI;
        [-PI / 8.0, 0.0, PI / 8.0]
            .iter()
            .all(|turn| view.clearance_towards(back + turn) >= extent_along(object, d) + PUSH_ROOM)
    };
    let d = match room(direct) {
        true => direct,
        false => (0..16)
            .map(|i| {
                let angle = i as f64 * PI / 8.0;
                [angle.cos(), angle.sin(), 0.0]
            })
            .filter(|&d| room(d) && dot(d, direct) > 0.3)
            .max_by(|a, b| dot(*a, direct).total_cmp(&dot(*b, direct)))
            .unwrap_or(direct),
    };
    // Inside the rim: the hand stays over the dish, clear of what is around it.
    let behind = add(center, scale(d, -(extent_along(object, d) - PUSH_INSET)));
    let z = (bottom + 0.008).max(view.support + 0.012);
    let start = [behind[0], behind[1], z];
    let yaw = nearest_equivalent(d[1].atan2(d[0]) + PI / 2.0, yaw_of(&hand.frame));
    let rotation = rotation_between(&hand.frame, &hand_frame(yaw));
    let along = dot(sub(hand.eef, start), d);
    let lateral = xy_distance(add(start, scale(d, along)), hand.eef);
    let low = hand.eef[2] < z + 0.02;
    if low && lateral < 0.015 && along > -0.03 {
        let goal = add(start, scale(d, distance.min(0.04) + 0.02));
        return Command { goal, rotation, grip: 1.0 };
    }
    if low && xy_distance(hand.eef, start) > 0.02 {
        return Command { goal: [hand.eef[0], hand.eef[1], top + 0.06], rotation, grip: 1.0 };
    }
    over_the_top(hand, start, top + 0.06, 0.02, rotation, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A box-shaped handle at `pos`, axis-aligned, with half-extents `half`.
    fn handle(pos: Vec3, half: Vec3) -> Solid {
        Solid { pos, frame: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], center: [0.0; 3], half }
    }

    /// A drawer opening towards +y: its slide's q falls as it opens.
    fn drawer(q: f64) -> JointView {
        JointView {
            handle: handle([0.0, 0.1, 1.0], [0.04, 0.008, 0.008]),
            anchor: [0.0, 0.0, 1.0],
            axis: [0.0, -1.0, 0.0],
            hinge: false,
            q,
            goal: -0.14,
            sense: -1.0,
            opens: true,
        }
    }

    #[test]
    fn a_drawer_is_taken_level_and_pulled_along_its_slide() {
        let joint = drawer(-0.05);
        let out = horizontal(motion(&joint));
        assert!((out[1] - 1.0).abs() < 1e-12, "opening is +y: {out:?}");
        // Closed on the handle, level and pointing at the drawer: pull towards +y.
        let frame = pointing_frame(
            &HandView { eef: [0.0; 3], frame: hand_frame(0.0), opening: 0.08 },
            [0.0, -1.0, 0.0],
            [0.0, 0.0, 1.0],
        );
        let holding = HandView { eef: joint.handle.world_center(), frame, opening: 0.015 };
        let c = work_joint(&holding, &joint, 0.008);
        assert!(c.grip > 0.0 && c.goal[1] - holding.eef[1] > 0.04 && c.goal[0].abs() < 1e-9, "pull: {:?}", c.goal);
        // Far away and pointing down: open, and over the top to in front of the handle.
        let away = HandView { eef: [-0.3, 0.3, 1.05], frame: hand_frame(0.0), opening: 0.08 };
        let c = work_joint(&away, &drawer(0.0), 0.008);
        assert!(c.grip < 0.0 && c.goal[2] > 1.1, "over the top, open: {:?}", c.goal);
    }

    #[test]
    fn a_knob_is_pushed_round_its_axis_at_the_far_end_of_its_ridge() {
        // A ridge along x, off the axis towards +x: its far end is at x = 0.045.
        let knob = JointView {
            handle: handle([0.01, 0.0, 0.93], [0.035, 0.012, 0.025]),
            anchor: [0.0, 0.0, 0.905],
            axis: [0.0, 0.0, 1.0],
            hinge: true,
            q: 0.0,
            goal: 0.5,
            sense: 1.0,
            opens: true,
        };
        let long = super::knob(&knob).expect("a small part on a vertical hinge is a knob");
        assert!(long[0].abs() > 0.99, "{long:?}");
        // Beside the ridge's end on the side it turns from: push towards +y (q rises about +z).
        let (bottom, top) = knob.handle.z_range();
        let at = [0.045 - 0.008, -0.015, bottom + 0.6 * (top - bottom)];
        let c = work_joint(&HandView { eef: at, frame: hand_frame(0.0), opening: 0.0 }, &knob, 0.008);
        assert!(c.grip > 0.0 && c.goal[1] > at[1] + 0.02 && (c.goal[0] - at[0]).abs() < 0.01, "{:?}", c.goal);
        // Turned off, the same place pushes the other way.
        let off = JointView { sense: -1.0, goal: 0.0, q: 0.6, opens: false, ..knob };
        let at = [0.045 - 0.008, 0.015, at[2]];
        let c = work_joint(&HandView { eef: at, frame: hand_frame(0.0), opening: 0.0 }, &off, 0.008);
        assert!(c.goal[1] < at[1] - 0.02, "{:?}", c.goal);
    }
}
