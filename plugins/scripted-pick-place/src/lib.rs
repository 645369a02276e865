//! `scripted-pick-place`: a scripted expert for top-down pick and place with an
//! OSC_POSE arm (7-D actions: delta position, delta rotation, gripper). It reads
//! the goal from the world's privileged observation (`observation.goal = true`
//! in the mujoco world: `goal/object_*`, `goal/target_*`), so one expert serves
//! every task that puts an object on or in something:
//! - objects that fit the hand are taken across their narrowest side, bowls
//!   by the rim (fingers straddling the wall);
//! - the yaw avoids neighbours (LIBERO's `<object>_pos` keys) with the hand;
//! - it carries above the target, steering by the held object, and lets go
//!   just above the target's top (`on`) or the region's floor (`in`).
//!
//! It is stateless: the phase (approach, descend, grasp, carry, place) is read
//! from the observation, so it can be queried at any tree node, and a failed
//! grasp is retried. With `noise` and `drop_probability` it becomes an
//! imperfect policy that fails alone, like a weak VLA; without them it is the
//! demonstrator.

mod geometry;
mod skills;

use std::f64::consts::FRAC_PI_2;

use geometry::{
    fitting_turn, hand_frame, nearest_equivalent, plan_grasp, rotation_between, xy_distance, yaw_of, Hand, Solid, View,
};
use serde::Deserialize;
use skills::{back_away, push_object, work_joint, Command, HandView, JointView};
use vlaps_plugin_api::rng::Rng;
use vlaps_plugin_api::{
    anyhow, ensure, export_plugin, parse_plugin_config, Observation, PluginContext, Result, Vla, VlaSpec,
};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default = "default_chunk_len")]
    pub chunk_len: u32,
    /// Standard deviation of noise added to each position action.
    #[serde(default)]
    pub noise: f64,
    /// Chance per chunk that a carried object is let go.
    #[serde(default)]
    pub drop_probability: f64,
    /// Proportional gain: action = gain * error (metres), clipped to [-1, 1]; with
    /// OSC's 5 cm per unit action, 6 closes about 70% of the error per 4-step chunk.
    #[serde(default = "default_gain")]
    pub gain: f64,
    /// The same for rotation: action = rotation_gain * error (radians); OSC turns
    /// 0.5 rad per unit action.
    #[serde(default = "default_rotation_gain")]
    pub rotation_gain: f64,
    /// Travel altitude: the carried object's bottom (or the empty hand) this
    /// high above the target's top and the object's.
    #[serde(default = "default_carry_clearance")]
    pub carry_clearance: f64,
    /// Height of the object's bottom above the target's top (`on`) or the
    /// region's floor (`in`) at which it is let go.
    #[serde(default = "default_release_gap")]
    pub release_gap: f64,
    /// A closed hand holds the object when its opening is at most this much
    /// above the planned grasp's width (and above `empty_opening`).
    #[serde(default = "default_held_margin")]
    pub held_margin: f64,
    /// Opening of a hand closed on nothing.
    #[serde(default = "default_empty_opening")]
    pub empty_opening: f64,
    /// Finger opening above which the hand counts as open.
    #[serde(default = "default_open_opening")]
    pub open_opening: f64,
    /// Widest object taken across; wider ones are taken by the rim.
    #[serde(default = "default_max_width")]
    pub max_width: f64,
    /// Half the hand's length along its closing axis, and how close a
    /// neighbour may come to it.
    #[serde(default = "default_hand_half_length")]
    pub hand_half_length: f64,
    #[serde(default = "default_clearance")]
    pub clearance: f64,
    /// Rim grasps: fingers close this far below the rim top, centred this far
    /// inside the outer radius, and end this far apart on the wall.
    #[serde(default = "default_rim_depth")]
    pub rim_depth: f64,
    #[serde(default = "default_rim_inset")]
    pub rim_inset: f64,
    #[serde(default = "default_rim_width")]
    pub rim_width: f64,
    /// Room a rim grasp needs beyond the rim, up to the nearest fixture or
    /// object (`goal/object_clearance`), for the outer finger and the hand.
    #[serde(default = "default_rim_room")]
    pub rim_room: f64,
}

fn default_chunk_len() -> u32 {
    4
}
fn default_gain() -> f64 {
    6.0
}
fn default_rotation_gain() -> f64 {
    0.4
}
fn default_carry_clearance() -> f64 {
    0.1
}
fn default_release_gap() -> f64 {
    0.01
}
fn default_held_margin() -> f64 {
    0.008
}
fn default_empty_opening() -> f64 {
    0.001
}
fn default_open_opening() -> f64 {
    0.07
}
fn default_max_width() -> f64 {
    0.07
}
fn default_hand_half_length() -> f64 {
    0.104
}
fn default_clearance() -> f64 {
    0.06
}
fn default_rim_depth() -> f64 {
    0.017
}
fn default_rim_inset() -> f64 {
    0.004
}
fn default_rim_width() -> f64 {
    0.012
}
fn default_rim_room() -> f64 {
    0.09
}

const ACTION_DIM: usize = 7;
/// The hand's yaw at rest in LIBERO and the Panda scene: closing along world y.
const REST_YAW: f64 = FRAC_PI_2;

pub struct ScriptedPickPlace {
    config: Config,
    hand: Hand,
}

/// How far a held object's footprint may overflow an `in` region before the
/// hand turns it to fit.
const FIT_TOLERANCE: f64 = 0.01;

/// How far from pointing down the hand may be before it backs away from
/// whatever it held sideways (a drawer's handle).
const TILT_TOLERANCE: f64 = 0.5;

/// The current subgoal (`goal/subgoal`): a placement, or a joint to move.
enum Subgoal {
    Place { view: View, inside: bool },
    Joint { hand: HandView, joint: JointView },
}

/// `goal/subgoal`'s one-hot order.
const OPEN: usize = 2;
const TURN_ON: usize = 4;

impl ScriptedPickPlace {
    pub fn new(config: Config) -> Result<Self> {
        ensure!(config.chunk_len > 0, "chunk_len must be at least 1");
        ensure!(
            (0.0..=1.0).contains(&config.drop_probability),
            "drop_probability must be in [0, 1], found {}",
            config.drop_probability
        );
        let hand = Hand {
            max_width: config.max_width,
            half_length: config.hand_half_length,
            clearance: config.clearance,
            rim_depth: config.rim_depth,
            rim_inset: config.rim_inset,
            rim_width: config.rim_width,
            rim_room: config.rim_room,
        };
        Ok(ScriptedPickPlace { config, hand })
    }

    fn view(&self, observation: &Observation) -> Result<Subgoal, String> {
        let vector = |name: &str, len: usize| {
            observation.vector(name).filter(|v| v.len() == len).ok_or_else(|| {
                format!("scripted-pick-place needs the {len}-D observation vector '{name}' (the mujoco world gives the goal's with observation.goal = true)")
            })
        };
        let point = |v: &[f32]| [v[0] as f64, v[1] as f64, v[2] as f64];
        let gripper = vector("gripper_qpos", 2)?;
        let kind = vector("goal/subgoal", 6)?.iter().position(|&x| x > 0.5).ok_or("goal/subgoal is not one-hot")?;
        if kind >= OPEN {
            let eef_quat = vector("eef_quat", 4)?;
            let frame = geometry::quat_to_mat([eef_quat[3], eef_quat[0], eef_quat[1], eef_quat[2]].map(|x| x as f64));
            let hand = HandView { eef: point(vector("eef_pos", 3)?), frame, opening: (gripper[0] - gripper[1]) as f64 };
            let joint = JointView {
                handle: Solid::from_observation(
                    vector("goal/handle_pos", 3)?,
                    vector("goal/handle_quat", 4)?,
                    vector("goal/handle_box", 6)?,
                ),
                anchor: point(vector("goal/joint_anchor", 3)?),
                axis: point(vector("goal/joint_axis", 3)?),
                hinge: vector("goal/joint_hinge", 1)?[0] > 0.5,
                q: vector("goal/joint_pos", 1)?[0] as f64,
                goal: vector("goal/joint_goal", 1)?[0] as f64,
                sense: vector("goal/joint_sense", 1)?[0] as f64,
                opens: kind == OPEN || kind == TURN_ON,
            };
            return Ok(Subgoal::Joint { hand, joint });
        }
        let object = Solid::from_observation(
            vector("goal/object_pos", 3)?,
            vector("goal/object_quat", 4)?,
            vector("goal/object_box", 6)?,
        );
        let target = Solid::from_observation(
            vector("goal/target_pos", 3)?,
            vector("goal/target_quat", 4)?,
            vector("goal/target_box", 6)?,
        );
        let inside = vector("goal/target_inside", 1)?[0] > 0.5;
        let eef_quat = vector("eef_quat", 4)?;
        let eef_frame = geometry::quat_to_mat([eef_quat[3], eef_quat[0], eef_quat[1], eef_quat[2]].map(|x| x as f64));
        let obstacles = observation
            .vectors
            .iter()
            .filter(|v| {
                v.name.ends_with("_pos")
                    && !v.name.contains('/')
                    && !v.name.starts_with("robot0_")
                    && v.name != "eef_pos"
                    && v.values.len() == 3
            })
            .map(|v| point(&v.values))
            .filter(|p| xy_distance(*p, object.pos) > 1e-4)
            .collect();
        let clearance = observation
            .vector("goal/object_clearance")
            .filter(|v| !v.is_empty())
            .ok_or("scripted-pick-place needs the observation vector 'goal/object_clearance' (the mujoco world gives it with observation.goal = true)")?
            .iter()
            .map(|&x| x as f64)
            .collect();
        let support = vector("goal/object_support", 1)?[0] as f64;
        let view = View {
            eef: point(vector("eef_pos", 3)?),
            eef_frame,
            opening: (gripper[0] - gripper[1]) as f64,
            object,
            target,
            obstacles,
            clearance,
            support,
        };
        Ok(Subgoal::Place { view, inside })
    }

    fn decide(&self, subgoal: &Subgoal) -> Command {
        let c = &self.config;
        match subgoal {
            Subgoal::Joint { hand, joint } => {
                // Knobs and doors are worked pointing down; drawers level.
                if joint.hinge && !hand.points_down(TILT_TOLERANCE) {
                    return back_away(hand);
                }
                work_joint(hand, joint, c.held_margin)
            }
            Subgoal::Place { view, inside } => {
                let hand = HandView { eef: view.eef, frame: view.eef_frame, opening: view.opening };
                if !hand.points_down(TILT_TOLERANCE) {
                    return back_away(&hand);
                }
                if self.pushes(view, *inside) {
                    return push_object(&hand, view, view.target.world_center());
                }
                self.pick_and_place(view, *inside)
            }
        }
    }

    /// Whether the object is to be pushed: too wide to take across and too
    /// low to take by a rim, and put on (not in) its target.
    fn pushes(&self, v: &View, inside: bool) -> bool {
        let (bottom, top) = v.object.z_range();
        let narrowest = 2.0 * v.object.half[0].min(v.object.half[1]);
        !inside && narrowest > self.config.max_width && top - bottom < self.config.rim_depth + 0.012
    }

    fn pick_and_place(&self, v: &View, inside: bool) -> Command {
        let c = &self.config;
        let eef = v.eef;
        let current_yaw = yaw_of(&v.eef_frame);
        let level = |yaw: f64| rotation_between(&v.eef_frame, &hand_frame(yaw));
        let grasp = plan_grasp(v, &self.hand, REST_YAW);
        let (bottom, top) = v.object.z_range();
        let held =
            v.opening > c.empty_opening && v.opening < grasp.width + c.held_margin && v.object.distance(eef) < 0.02;
        let (target_bottom, target_top) = v.target.z_range();
        // Travel at one altitude above the object and the target, rising and
        // descending vertically, so that the hand clears the fixtures between.
        let altitude = top.max(target_top) + c.carry_clearance;
        let travel = |to: [f64; 2], z: f64| if eef[2] < z - 0.03 { [eef[0], eef[1], z] } else { [to[0], to[1], z] };
        if held {
            let floor = if inside { target_bottom } else { target_top };
            let hold = eef[2] - bottom;
            let object = v.object.world_center();
            let aim = v.target.world_center();
            // Steer by the held object, not the hand.
            let over = [aim[0] + eef[0] - object[0], aim[1] + eef[1] - object[1]];
            // Into a narrow region (a caddy's compartment), turned to fit it.
            let turn = if inside { fitting_turn(&v.object, &v.target, FIT_TOLERANCE) } else { 0.0 };
            let rotation = level(current_yaw + turn);
            if xy_distance(object, aim) > 0.015 || turn.abs() > 0.1 {
                // Above the target and above what the object is lifted from.
                let carry_z = target_top.max(floor).max(v.support) + c.carry_clearance + hold;
                return Command { goal: travel(over, carry_z), rotation, grip: 1.0 };
            }
            let release = bottom - floor < c.release_gap + 0.005;
            // Aim 2 cm below the release height: a P-controlled arm with a load
            // stops short of its goal.
            let goal = [over[0], over[1], floor + c.release_gap + hold - 0.02];
            return Command { goal, rotation, grip: if release { -1.0 } else { 1.0 } };
        }
        let yaw = nearest_equivalent(grasp.yaw, current_yaw);
        let rotation = level(yaw);
        let g = grasp.point;
        let above_z = (g[2] + 0.08).max(top + 0.05);
        let (off, high) = (xy_distance(eef, g), eef[2] - g[2]);
        // Fingers already closing at the grasp: keep closing (the object may
        // shift a little as they meet it).
        if v.opening < c.open_opening - 0.005 && off < 0.03 && high.abs() < 0.02 {
            return Command { goal: g, rotation, grip: 1.0 };
        }
        if off > 0.03 {
            return Command { goal: travel([g[0], g[1]], altitude.max(above_z)), rotation, grip: -1.0 };
        }
        // Align above the grasp; once on the way down, a small offset is
        // corrected while descending rather than by going back up.
        let aligned = if eef[2] < above_z - 0.01 { off < 0.02 } else { off < 0.012 };
        if !aligned || (yaw - current_yaw).abs() > 0.1 {
            return Command { goal: [g[0], g[1], above_z.max(eef[2].min(altitude))], rotation, grip: -1.0 };
        }
        if high > 0.008 {
            // Descend with the gripper open; wait above until it is.
            let goal = if v.opening < c.open_opening && high < 0.04 { eef } else { g };
            return Command { goal, rotation, grip: -1.0 };
        }
        Command { goal: g, rotation, grip: 1.0 }
    }

    /// The phase, its goal and the action are read once from the observation and
    /// held for the chunk (plus noise per step).
    fn chunk(&self, observation: &Observation, rng: &mut Rng, out: &mut Vec<f32>) -> Result<(), String> {
        let c = &self.config;
        let subgoal = self.view(observation)?;
        let command = self.decide(&subgoal);
        let eef = match &subgoal {
            Subgoal::Place { view, .. } => view.eef,
            Subgoal::Joint { hand, .. } => hand.eef,
        };
        let drop = command.grip > 0.0 && c.drop_probability > 0.0 && rng.next_f64() < c.drop_probability;
        for _ in 0..c.chunk_len {
            for (goal, at) in command.goal.iter().zip(eef) {
                let noise = if c.noise > 0.0 { rng.normal() * c.noise } else { 0.0 };
                out.push((c.gain * (goal - at) + noise).clamp(-1.0, 1.0) as f32);
            }
            out.extend(command.rotation.map(|r| (c.rotation_gain * r).clamp(-1.0, 1.0) as f32));
            out.push(if drop { -1.0 } else { command.grip as f32 });
        }
        Ok(())
    }
}

impl Vla for ScriptedPickPlace {
    fn spec(&self) -> Result<VlaSpec> {
        Ok(VlaSpec {
            chunk_len: self.config.chunk_len,
            action_dim: ACTION_DIM as u32,
            images: Vec::new(),
            deterministic: self.config.noise == 0.0 && self.config.drop_probability == 0.0,
            // The expert is its code and config, which the host records.
            digest: String::new(),
            value: false,
        })
    }

    fn predict(&mut self, observations: &[Observation], _instruction: &str, seed: u64) -> Result<Vec<f32>> {
        let mut rng = Rng::new(seed);
        let mut out = Vec::with_capacity(observations.len() * self.config.chunk_len as usize * ACTION_DIM);
        for observation in observations {
            self.chunk(observation, &mut rng, &mut out).map_err(|e| anyhow!(e))?;
        }
        Ok(out)
    }
}

fn create(context: &PluginContext) -> Result<ScriptedPickPlace> {
    ScriptedPickPlace::new(parse_plugin_config(&context.config_toml)?)
}

export_plugin!(Vla, create);

#[cfg(test)]
mod tests {
    use super::*;
    use vlaps_plugin_api::NamedVector;

    const UP: [f32; 4] = [0.0, 0.0, 0.0, 1.0];
    /// The hand at rest: pointing down, closing along world y.
    const HAND_AT_REST: [f32; 4] = [std::f32::consts::FRAC_1_SQRT_2, std::f32::consts::FRAC_1_SQRT_2, 0.0, 0.0];

    struct Scene {
        eef: [f32; 3],
        opening: f32,
        object: [f32; 3],
        /// Half-extents of the object's box (centred on its origin).
        half: [f32; 3],
        plate: [f32; 3],
        neighbours: Vec<[f32; 3]>,
        clearance: Vec<f32>,
        /// The target's half-extents, and whether the object goes in it.
        target_half: [f32; 3],
        inside: bool,
        /// The object's yaw (about world z), radians.
        object_yaw: f32,
        /// Height of what the object stands on.
        support: f32,
    }

    impl Scene {
        fn new(eef: [f32; 3], opening: f32, object: [f32; 3]) -> Scene {
            Scene {
                eef,
                opening,
                object,
                half: [0.02, 0.03, 0.02],
                plate: [0.0, 0.2, 0.8],
                neighbours: Vec::new(),
                clearance: vec![0.3; 16],
                target_half: [0.06, 0.06, 0.005],
                inside: false,
                object_yaw: 0.0,
                support: object[2] - 0.02,
            }
        }

        fn observation(&self) -> Observation {
            let v = |name: &str, values: &[f32]| NamedVector { name: name.into(), values: values.to_vec() };
            let [hx, hy, hz] = self.half;
            let [tx, ty, tz] = self.target_half;
            let object_quat = [0.0, 0.0, (self.object_yaw / 2.0).sin(), (self.object_yaw / 2.0).cos()];
            let mut vectors = vec![
                v("eef_pos", &self.eef),
                v("eef_quat", &HAND_AT_REST),
                v("gripper_qpos", &[self.opening / 2.0, -self.opening / 2.0]),
                v("goal/object_pos", &self.object),
                v("goal/object_quat", &object_quat),
                v("goal/object_box", &[0.0, 0.0, 0.0, hx, hy, hz]),
                v("goal/target_pos", &self.plate),
                v("goal/target_quat", &UP),
                v("goal/target_box", &[0.0, 0.0, 0.0, tx, ty, tz]),
                v("goal/target_inside", &[if self.inside { 1.0 } else { 0.0 }]),
                v("goal/object_clearance", &self.clearance),
                v("goal/object_support", &[self.support]),
                v("goal/subgoal", &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
            ];
            for (i, n) in self.neighbours.iter().enumerate() {
                vectors.push(v(&format!("thing_{i}_pos"), n));
            }
            Observation { images: Vec::new(), vectors }
        }

        fn first_action(&self) -> Vec<f32> {
            let mut expert = ScriptedPickPlace::new(parse_plugin_config("").unwrap()).unwrap();
            let chunk = expert.predict(&[self.observation()], "", 0).unwrap();
            assert_eq!(chunk.len(), 4 * 7);
            chunk[..7].to_vec()
        }

        fn grasp(&self) -> geometry::Grasp {
            let expert = ScriptedPickPlace::new(parse_plugin_config("").unwrap()).unwrap();
            let Subgoal::Place { view, .. } = expert.view(&self.observation()).unwrap() else {
                panic!("a placement subgoal")
            };
            plan_grasp(&view, &expert.hand, REST_YAW)
        }
    }

    #[test]
    fn phases_follow_from_the_observation() {
        let object = [0.0, 0.0, 0.82];
        // Far above and beside the object: towards it, gripper open.
        let a = Scene::new([-0.1, 0.0, 1.0], 0.08, object).first_action();
        assert!(a[0] > 0.0 && a[6] == -1.0, "{a:?}");
        // At the grasp point (2 cm below the top, across its 4 cm side) with the gripper open: close.
        let grasp = Scene::new([0.0, 0.0, 1.0], 0.08, object).grasp();
        assert!((grasp.point[2] - 0.82).abs() < 1e-6 && grasp.width < 0.04 + 0.01, "{grasp:?}");
        // (A square one, so that the hand at rest is already turned for it.)
        let square = Scene { half: [0.02, 0.02, 0.02], ..Scene::new([0.0, 0.0, 0.82], 0.08, object) };
        assert!((square.grasp().yaw - REST_YAW).abs() < 1e-9);
        let a = square.first_action();
        assert_eq!(a[6], 1.0, "{a:?}");
        // Not yet turned for the oblong one: turn first, gripper open.
        let a = Scene::new([0.0, 0.0, 0.82], 0.08, object).first_action();
        assert!(a[5].abs() > 0.1 && a[6] == -1.0, "{a:?}");
        // Closed on it, low: lift straight up, still closed.
        let a = Scene::new([0.0, 0.0, 0.82], 0.04, object).first_action();
        assert!(a[2] > 0.0 && a[1].abs() < 1e-6 && a[6] == 1.0, "{a:?}");
        // Closed on nothing: open again.
        let a = Scene::new([0.0, 0.0, 0.9], 0.0, object).first_action();
        assert_eq!(a[6], -1.0, "{a:?}");
        // Holding it over the plate, its bottom just above the plate's top: let go.
        let a = Scene::new([0.0, 0.2, 0.83], 0.04, [0.0, 0.2, 0.83]).first_action();
        assert_eq!(a[6], -1.0, "{a:?}");
        // Holding it over the plate, higher: go down, still closed.
        let a = Scene::new([0.0, 0.2, 0.9], 0.04, [0.0, 0.2, 0.9]).first_action();
        assert!(a[2] < 0.0 && a[6] == 1.0, "{a:?}");
    }

    #[test]
    fn the_grasp_closes_across_the_narrow_side_away_from_neighbours() {
        // 4 cm along x, 6 cm along y: the fingers close along x, give or take
        // the yaws within 1 cm of the narrowest width, of which the one that
        // turns the wrist least from its rest (closing along y).
        let scene = Scene::new([0.0, 0.0, 1.0], 0.08, [0.0, 0.0, 0.82]);
        let grasp = scene.grasp();
        assert!(grasp.yaw.cos().abs() > 0.95 && grasp.width < 0.05, "{grasp:?}");
        assert!(
            grasp.yaw.cos().abs() < 1.0 - 1e-9,
            "the near-narrowest yaw nearest to rest, not the narrowest: {grasp:?}"
        );
        // A square one closes along y (the hand's rest yaw), unless a neighbour
        // lies on that line.
        let mut square = Scene { half: [0.02, 0.02, 0.02], ..scene };
        assert!(square.grasp().yaw.cos().abs() < 1e-9, "{:?}", square.grasp());
        square.neighbours.push([0.0, 0.09, 0.82]);
        let yaw = square.grasp().yaw;
        // The hand's line passes the neighbour farther than the 6 cm clearance.
        assert!(0.09 * yaw.cos().abs() > 0.06, "{:?}", square.grasp());
    }

    #[test]
    fn a_bowl_wider_than_the_hand_is_taken_by_its_rim() {
        let bowl = Scene { half: [0.054, 0.054, 0.026], ..Scene::new([0.0, 0.0, 1.0], 0.08, [0.0, 0.0, 0.82]) };
        let grasp = bowl.grasp();
        let radius = (grasp.point[0].powi(2) + grasp.point[1].powi(2)).sqrt();
        assert!((radius - 0.05).abs() < 1e-6, "on the wall, 4 mm inside the outer radius: {grasp:?}");
        assert!((grasp.point[2] - (0.82 + 0.026 - 0.017)).abs() < 1e-6, "1.7 cm below the rim: {grasp:?}");
        // Closing radially: the closing axis points at the centre.
        let along = grasp.point[0] * grasp.yaw.cos() + grasp.point[1] * grasp.yaw.sin();
        assert!((along.abs() - radius).abs() < 1e-6, "{grasp:?}");
        // A wall 8 cm from the centre all round but to the south-west: the hand goes there.
        let mut walled = bowl;
        walled.clearance = vec![0.08; 16];
        walled.clearance[10] = 0.3;
        let grasp = walled.grasp();
        let direction = grasp.point[1].atan2(grasp.point[0]).rem_euclid(std::f64::consts::TAU);
        assert!((direction - 10.0 * std::f64::consts::TAU / 16.0).abs() < 0.2, "{grasp:?} at {direction}");
    }

    #[test]
    fn a_held_object_is_turned_to_fit_a_narrow_region_before_it_goes_down() {
        // A book (2.8 x 11 cm) held 40 degrees off a compartment's long axis (5.6 x 12.4 cm), above it.
        let book = |yaw: f32| Scene {
            half: [0.014, 0.055, 0.067],
            target_half: [0.028, 0.062, 0.06],
            inside: true,
            object_yaw: yaw,
            support: 0.7,
            plate: [0.0, 0.2, 0.8],
            ..Scene::new([0.0, 0.2, 1.0], 0.028, [0.0, 0.2, 1.0])
        };
        let turned = book(50f32.to_radians());
        let Subgoal::Place { view, .. } =
            ScriptedPickPlace::new(parse_plugin_config("").unwrap()).unwrap().view(&turned.observation()).unwrap()
        else {
            panic!("a placement subgoal")
        };
        let turn = fitting_turn(&view.object, &view.target, FIT_TOLERANCE);
        assert!((turn + 50f64.to_radians()).abs() < 1e-6, "the nearest quarter turn that fits: {turn}");
        let a = turned.first_action();
        assert!(a[5] < -0.1 && a[2] > 0.0 && a[6] == 1.0, "turn about z at the carry height, still holding: {a:?}");
        // Lined up: down it goes.
        let a = book(0.0).first_action();
        assert!(a[2] < -0.1 && a[5].abs() < 0.05, "{a:?}");
        // A basket it fits at any yaw: never turned.
        let roomy = Scene { target_half: [0.1, 0.1, 0.06], ..book(50f32.to_radians()) };
        assert!(roomy.first_action()[5].abs() < 0.05);
    }

    #[test]
    fn missing_goal_vectors_are_named() {
        let mut expert = ScriptedPickPlace::new(parse_plugin_config("").unwrap()).unwrap();
        let mut obs = Scene::new([0.0; 3], 0.0, [0.0; 3]).observation();
        obs.vectors.retain(|v| v.name != "goal/object_box");
        let err = expert.predict(&[obs], "", 0).unwrap_err().to_string();
        assert!(err.contains("goal/object_box") && err.contains("observation.goal"), "{err}");
    }
}
