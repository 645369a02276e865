//! What the expert reads from an observation, and the grasp it plans there.
//! Everything is recomputed from each observation (the expert keeps no state),
//! and depends on the object's pose only, so the plan is the same at every
//! tree node that sees the same scene.

use std::f64::consts::PI;

pub type Vec3 = [f64; 3];

/// A rotation matrix, row-major: world-from-local.
pub type Mat3 = [[f64; 3]; 3];

/// The scene as the expert sees it (world frame).
pub struct View {
    pub eef: Vec3,
    pub eef_frame: Mat3,
    pub opening: f64,
    pub object: Solid,
    pub target: Solid,
    /// Positions of the other movable objects (LIBERO's `<object>_pos` keys).
    pub obstacles: Vec<Vec3>,
    /// Free distance from the object's centre to anything else (fixtures
    /// included), for equally spaced directions from world x.
    pub clearance: Vec<f64>,
    /// Height of what the object stands on.
    pub support: f64,
}

impl View {
    /// The clearance along the listed direction nearest `angle`.
    pub fn clearance_towards(&self, angle: f64) -> f64 {
        let n = self.clearance.len();
        let i = (angle.rem_euclid(2.0 * PI) / (2.0 * PI) * n as f64).round() as usize % n;
        self.clearance[i]
    }
}

/// A body and the box around its collision geoms.
pub struct Solid {
    pub pos: Vec3,
    pub frame: Mat3,
    /// Box centre and half-extents in the body's frame.
    pub center: Vec3,
    pub half: Vec3,
}

impl Solid {
    pub fn from_observation(pos: &[f32], quat_xyzw: &[f32], boxed: &[f32]) -> Solid {
        let f = |v: &[f32]| [v[0] as f64, v[1] as f64, v[2] as f64];
        let q = [quat_xyzw[3] as f64, quat_xyzw[0] as f64, quat_xyzw[1] as f64, quat_xyzw[2] as f64];
        Solid { pos: f(pos), frame: quat_to_mat(q), center: f(&boxed[..3]), half: f(&boxed[3..6]) }
    }

    /// The box's eight corners in the world.
    pub fn corners(&self) -> Vec<Vec3> {
        (0..8)
            .map(|c| {
                let s = |bit: usize| if c >> bit & 1 == 1 { 1.0 } else { -1.0 };
                let local = [0, 1, 2].map(|k| self.center[k] + s(k) * self.half[k]);
                add(self.pos, apply(&self.frame, local))
            })
            .collect()
    }

    pub fn world_center(&self) -> Vec3 {
        add(self.pos, apply(&self.frame, self.center))
    }

    /// Lowest and highest world z of the box.
    pub fn z_range(&self) -> (f64, f64) {
        let zs = self.corners().into_iter().map(|c| c[2]);
        zs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), z| (lo.min(z), hi.max(z)))
    }

    /// Distance from `p` to the box (0 inside).
    pub fn distance(&self, p: Vec3) -> f64 {
        let d = sub(p, add(self.pos, apply(&self.frame, self.center)));
        let local = apply_transposed(&self.frame, d);
        (0..3).map(|k| (local[k].abs() - self.half[k]).max(0.0).powi(2)).sum::<f64>().sqrt()
    }
}

/// How the hand takes the object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grasp {
    /// Grip-site position at the grasp.
    pub point: Vec3,
    /// Direction the fingers close along, in the table plane (mod pi).
    pub yaw: f64,
    /// Finger opening expected when closed on the object.
    pub width: f64,
}

/// Tunable facts about the hand (metres).
pub struct Hand {
    /// Widest object the open fingers take across.
    pub max_width: f64,
    /// Half the hand's length along the closing axis: what may hit neighbours.
    pub half_length: f64,
    /// Neighbour positions closer than this to the hand's footprint count as hits.
    pub clearance: f64,
    /// How far below the rim top the fingers close on a bowl's wall.
    pub rim_depth: f64,
    /// How far inside the outer radius the fingers centre on the wall.
    pub rim_inset: f64,
    /// Finger opening when closed on a bowl's wall.
    pub rim_width: f64,
    /// Room needed beyond a bowl's rim for the outer finger and the hand.
    pub rim_room: f64,
}

const YAW_STEP: f64 = PI / 24.0; // 7.5 degrees

/// The grasp the expert plans on `view.object`: across its narrowest side
/// when it fits the hand, else on its rim (bowls). Yaws whose hand would hit a
/// neighbour are avoided (and, on a rim, directions without room up to the
/// fixtures); among the rest, the one nearest `reference_yaw` (the hand's yaw
/// at rest), so that the wrist turns as little as possible.
pub fn plan_grasp(view: &View, hand: &Hand, reference_yaw: f64) -> Grasp {
    let object = &view.object;
    let corners = object.corners();
    let (bottom, top) = object.z_range();
    let center = object.world_center();
    let turn = |yaw: f64| {
        let d = (yaw - reference_yaw).rem_euclid(PI);
        d.min(PI - d)
    };
    let width = |yaw: f64| {
        let axis = [yaw.cos(), yaw.sin(), 0.0];
        let proj = corners.iter().map(|c| dot(*c, axis));
        let (lo, hi) = proj.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
        hi - lo
    };
    let yaws: Vec<f64> = (0..24).map(|i| i as f64 * YAW_STEP).collect();
    let narrowest = yaws.iter().map(|&y| width(y)).fold(f64::INFINITY, f64::min);
    if narrowest <= hand.max_width {
        let height = (top - (top - bottom).min(0.06) / 2.0).max(bottom + 0.012);
        let point = [center[0], center[1], height];
        // Near-narrowest yaws, scored by neighbour hits, then by the turn.
        let best = yaws
            .iter()
            .filter(|&&y| width(y) <= narrowest + 0.01)
            .map(|&y| (hits(view, hand, point, y, 1.0), turn(y), y))
            .min_by(|a, b| a.partial_cmp(b).expect("finite"))
            .expect("a yaw within 1 cm of the narrowest");
        return Grasp { point, yaw: best.2, width: width(best.2) };
    }
    // A rim: fingers straddle the wall, closing radially. The rim is found in
    // the bowl's own frame, so that a tilted bowl is taken where its rim is.
    let radius = object.half[0].min(object.half[1]) - hand.rim_inset;
    let best = (0..48)
        .map(|i| {
            let phi = i as f64 * YAW_STEP;
            let local = [
                object.center[0] + radius * phi.cos(),
                object.center[1] + radius * phi.sin(),
                object.center[2] + object.half[2] - hand.rim_depth,
            ];
            let point = add(object.pos, apply(&object.frame, local));
            let out = sub(point, center);
            let yaw = out[1].atan2(out[0]);
            // The hand reaches out beyond the rim, not over the bowl.
            let reach = 0.5 * hand.half_length;
            let outside = [point[0] + reach * yaw.cos(), point[1] + reach * yaw.sin(), point[2]];
            // Short of room: the roomiest such direction is the least bad.
            let room = view.clearance_towards(yaw) - object.half[0].max(object.half[1]);
            let short = if room < hand.rim_room { -room } else { f64::NEG_INFINITY };
            // The turn in 15-degree steps, then the side nearest the hand: a
            // bowl is symmetric, and choosing by a jittering turn alone would
            // flip sides as the hand comes down.
            let turn_steps = (turn(yaw) / (2.0 * YAW_STEP)).round();
            let blocked = hits(view, hand, outside, yaw, 0.5) + usize::from(room < hand.rim_room);
            (blocked, short, turn_steps, xy_distance(view.eef, point), yaw, point)
        })
        .min_by(|a, b| (a.0, a.1, a.2, a.3).partial_cmp(&(b.0, b.1, b.2, b.3)).expect("finite"))
        .expect("48 angles");
    // A tilted wall meets the level fingers at a slant: wider between them.
    let tilt_cos = object.frame[2][2].abs().max(0.5);
    Grasp { point: best.5, yaw: best.4, width: hand.rim_width / tilt_cos }
}

/// How many neighbours lie within the clearance of the hand's footprint: a
/// segment through `point` along `yaw`, `scale` times the hand's half length.
fn hits(view: &View, hand: &Hand, point: Vec3, yaw: f64, scale: f64) -> usize {
    let axis = [yaw.cos(), yaw.sin()];
    let half = scale * hand.half_length;
    view.obstacles
        .iter()
        .filter(|o| {
            let d = [o[0] - point[0], o[1] - point[1]];
            let along = (d[0] * axis[0] + d[1] * axis[1]).clamp(-half, half);
            let off = [d[0] - along * axis[0], d[1] - along * axis[1]];
            (off[0] * off[0] + off[1] * off[1]).sqrt() < hand.clearance
        })
        .count()
}

/// The hand pointing down, closing along `yaw`: the grip site's x axis is the
/// closing axis, its z axis points down (robosuite's Panda).
pub fn hand_frame(yaw: f64) -> Mat3 {
    let (c, s) = (yaw.cos(), yaw.sin());
    // Columns: x = (c, s, 0), y = z cross x = (s, -c, 0), z = (0, 0, -1).
    [[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]
}

/// The hand's yaw: the angle of its closing axis in the table plane.
pub fn yaw_of(frame: &Mat3) -> f64 {
    frame[1][0].atan2(frame[0][0])
}

/// The turn of the held object (about world z, in radians) that lets its
/// footprint fit a narrow region (`target`, an `in` goal) it does not fit
/// now: of the quarter turns that line its box up with the region's, the
/// nearest one that fits, else the nearest one. Zero where it
/// already fits within `tolerance`, so that a roomy region (a basket) keeps
/// the carry as it was.
pub fn fitting_turn(object: &Solid, target: &Solid, tolerance: f64) -> f64 {
    let relative = yaw_of(&object.frame) - yaw_of(&target.frame);
    let overflow = |angle: f64| {
        let (c, s) = (angle.cos().abs(), angle.sin().abs());
        let along_x = object.half[0] * c + object.half[1] * s - target.half[0];
        let along_y = object.half[0] * s + object.half[1] * c - target.half[1];
        along_x.max(along_y).max(0.0)
    };
    if overflow(relative) <= tolerance {
        return 0.0;
    }
    let wrap = |a: f64| (a + PI).rem_euclid(2.0 * PI) - PI;
    (0..4)
        .map(|quarter| wrap(quarter as f64 * PI / 2.0 - relative))
        .min_by(|a, b| {
            let key = |turn: f64| (overflow(relative + turn) > 1e-9, turn.abs());
            key(*a).partial_cmp(&key(*b)).unwrap_or(std::cmp::Ordering::Equal)
        })
        .unwrap_or(0.0)
}

/// Of `yaw` and `yaw + pi` (the same grasp), the one nearest `current`.
pub fn nearest_equivalent(yaw: f64, current: f64) -> f64 {
    let d = (yaw - current + PI / 2.0).rem_euclid(PI) - PI / 2.0;
    current + d
}

/// World-frame axis-angle of the rotation taking `from` to `to` (`to from^T`).
pub fn rotation_between(from: &Mat3, to: &Mat3) -> Vec3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| to[i][k] * from[j][k]).sum();
        }
    }
    let cos = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    let angle = cos.acos();
    let v = [r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]];
    let n = norm(v);
    if n < 1e-9 {
        if angle < 1e-6 {
            return [0.0; 3];
        }
        // Half a turn: the axis is the column of r + I with the largest norm.
        let cols: Vec<Vec3> = (0..3).map(|j| [0, 1, 2].map(|i| r[i][j] + if i == j { 1.0 } else { 0.0 })).collect();
        let axis = cols.into_iter().max_by(|a, b| norm(*a).total_cmp(&norm(*b))).expect("three columns");
        let n = norm(axis);
        return axis.map(|x| x / n * angle);
    }
    v.map(|x| x / n * angle)
}

pub fn quat_to_mat(wxyz: [f64; 4]) -> Mat3 {
    let n = wxyz.iter().map(|x| x * x).sum::<f64>().sqrt();
    let [w, x, y, z] = wxyz.map(|v| v / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

pub fn apply(m: &Mat3, v: Vec3) -> Vec3 {
    [0, 1, 2].map(|i| dot(m[i], v))
}

fn apply_transposed(m: &Mat3, v: Vec3) -> Vec3 {
    [0, 1, 2].map(|j| (0..3).map(|i| m[i][j] * v[i]).sum())
}

pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// Distance in the table plane.
pub fn xy_distance(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_between_frames_is_their_world_axis_angle() {
        let from = hand_frame(0.3);
        let to = hand_frame(1.0);
        let r = rotation_between(&from, &to);
        // Turning the hand about the vertical: 0.7 rad about -z (its z points down, yaw is about +z).
        assert!((r[2] - 0.7).abs() < 1e-9 && r[0].abs() < 1e-9 && r[1].abs() < 1e-9, "{r:?}");
        assert_eq!(rotation_between(&to, &to), [0.0; 3]);
        let half_turn = rotation_between(&hand_frame(0.0), &hand_frame(PI));
        assert!((norm(half_turn) - PI).abs() < 1e-9, "{half_turn:?}");
    }

    #[test]
    fn a_yaw_and_its_half_turn_are_one_grasp() {
        assert!((nearest_equivalent(PI + 0.1, 0.0) - 0.1).abs() < 1e-12);
        assert!((nearest_equivalent(-1.5, 1.5) - (PI - 1.5)).abs() < 1e-12);
        assert!((yaw_of(&hand_frame(0.4)) - 0.4).abs() < 1e-12);
    }

    #[test]
    fn quaternions_become_the_rotations_they_name() {
        // 90 degrees about z maps x to y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let m = quat_to_mat([h, 0.0, 0.0, h]);
        let x = apply(&m, [1.0, 0.0, 0.0]);
        assert!((x[1] - 1.0).abs() < 1e-12 && x[0].abs() < 1e-12, "{x:?}");
    }
}
