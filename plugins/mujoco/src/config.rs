//! The plugin's config table, `[world.config]`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// One entry per task; each may have its own scene.
    #[serde(default)]
    pub tasks: Vec<TaskConfig>,
    /// LIBERO tasks exported by tools/libero/export.py, appended to `tasks`:
    /// `"libero_object/0"`, `"libero_spatial/*"`, or a list of these.
    pub libero: Option<LiberoSelection>,
    /// Where the LIBERO bundles are; default `$VLAPS_LIBERO_DIR`, else
    /// `.deps/libero` in the experiment config's folder or a folder above it.
    pub libero_dir: Option<PathBuf>,
    /// Default: LIBERO's robot when `libero` is given, else robosuite's Panda OSC_POSE.
    pub controller: Option<ControllerConfig>,
    #[serde(default)]
    pub observation: ObservationConfig,
    /// Physics steps per control step (robosuite: control period 0.05 s / timestep).
    pub substeps: Option<u32>,
    /// Control period in seconds, used when `substeps` is not given.
    #[serde(default = "default_control_period")]
    pub control_period: f64,
    /// No shadows and no multisampling: 10-20x faster frames on a software renderer.
    #[serde(default = "default_true")]
    pub fast_render: bool,
    /// Scales every friction coefficient, mass (with its inertia) and joint
    /// damping of the scenes: a deliberately wrong model, e.g. `{ mass = 1.2 }`
    /// for a search world whose objects are 20% too heavy.
    #[serde(default)]
    pub physics_scale: PhysicsScale,
    /// What a step earns: 1 on success (LIBERO's), or that plus progress.
    #[serde(default)]
    pub reward: Reward,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reward {
    /// 1 when the goal holds, else 0.
    #[default]
    Success,
    /// Also the decrease, over the step, of the hand's distance to the goal's
    /// object plus the object's distance to its target (m): potential-based
    /// shaping, so the return of a plan is the distance it covers, and
    /// rollout values (`puct-value`) can tell unfinished plans apart.
    Progress,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhysicsScale {
    pub friction: f64,
    pub mass: f64,
    pub damping: f64,
}

impl Default for PhysicsScale {
    fn default() -> Self {
        PhysicsScale { friction: 1.0, mass: 1.0, damping: 1.0 }
    }
}

fn default_control_period() -> f64 {
    0.05
}
fn default_true() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    pub name: String,
    /// MJCF file, relative to the experiment config.
    pub scene: PathBuf,
    /// `.npy` of shape `(N, 1 + nq + nv)`, rows `[time, qpos, qvel]`. Without it the
    /// task has one initial state: the keyframe `keyframe`, or the model's defaults.
    pub init_states: Option<PathBuf>,
    pub keyframe: Option<String>,
    pub instruction: String,
    /// All of these must hold for success.
    pub goal: Vec<PredicateConfig>,
    /// What the goal's placements need first but success does not ask for (a
    /// drawer open before putting into it): observed as subgoals, never judged.
    #[serde(default)]
    pub preconditions: Vec<PredicateConfig>,
    /// The benchmark's episode conventions, used where `[episode]` does not set them.
    pub max_steps: Option<u32>,
    pub wait_steps: Option<u32>,
    pub wait_action: Option<Vec<f32>>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum LiberoSelection {
    One(String),
    Many(Vec<String>),
}

impl LiberoSelection {
    pub fn patterns(&self) -> &[String] {
        match self {
            LiberoSelection::One(p) => std::slice::from_ref(p),
            LiberoSelection::Many(ps) => ps,
        }
    }
}

/// LIBERO's predicates (`envs/predicates/` of LIBERO).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "predicate", rename_all = "snake_case", deny_unknown_fields)]
pub enum PredicateConfig {
    /// `object` rests on `target`, a body or a region site. For a site: `size`
    /// replaces the site's half-extents, and the object must touch `support`
    /// (LIBERO: the fixture the region belongs to) if given.
    On { object: String, target: String, size: Option<[f64; 3]>, support: Option<String> },
    /// `object` is inside the region site `region` (`size`: as for `On`).
    In { object: String, region: String, size: Option<[f64; 3]> },
    /// Any of `joints` is past the threshold (`above` or `below`).
    Open { joints: Vec<String>, above: Option<f64>, below: Option<f64> },
    /// All of `joints` are past the threshold.
    Close { joints: Vec<String>, above: Option<f64>, below: Option<f64> },
    /// Any of `joints` has q >= `threshold`.
    TurnOn {
        joints: Vec<String>,
        #[serde(default = "default_turn_on")]
        threshold: f64,
    },
    /// All of `joints` have q < `threshold`.
    TurnOff {
        joints: Vec<String>,
        #[serde(default)]
        threshold: f64,
    },
    /// `object` is at least `height` high.
    Up {
        object: String,
        #[serde(default = "default_up_height")]
        height: f64,
    },
}

fn default_turn_on() -> f64 {
    0.5
}
fn default_up_height() -> f64 {
    1.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ControllerConfig {
    /// robosuite 1.4's OSC_POSE: delta end-effector pose, 6 values, then the gripper.
    OscPose {
        #[serde(default = "default_site")]
        site: String,
        #[serde(default = "default_arm_joints")]
        arm_joints: Vec<String>,
        #[serde(default = "default_osc_kp")]
        kp: f64,
        #[serde(default = "default_one")]
        damping_ratio: f64,
        /// Scale of a unit action: metres for position, radians for rotation.
        #[serde(default = "default_osc_output_max")]
        output_max: [f64; 6],
        #[serde(default = "default_nullspace_kp")]
        nullspace_kp: f64,
        /// Posture the nullspace term pulls towards (robosuite: the robot's init_qpos).
        #[serde(default = "default_rest_qpos")]
        rest_qpos: Vec<f64>,
        /// Reproduce robosuite's stale controller cache on the first control step
        /// after a reset (LIBERO's bundles turn it on; see control.rs).
        #[serde(default)]
        robosuite_reset_cache: bool,
        #[serde(default)]
        gripper: Option<GripperConfig>,
    },
    /// Delta joint positions, one value per arm joint, then the gripper.
    JointPosition {
        #[serde(default = "default_arm_joints")]
        arm_joints: Vec<String>,
        #[serde(default = "default_joint_kp")]
        kp: f64,
        #[serde(default = "default_one")]
        damping_ratio: f64,
        #[serde(default = "default_joint_output_max")]
        output_max: f64,
        #[serde(default)]
        gripper: Option<GripperConfig>,
    },
    /// Actions are written to `ctrl` as they are, one value per actuator.
    Ctrl {},
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig::OscPose {
            site: default_site(),
            arm_joints: default_arm_joints(),
            kp: default_osc_kp(),
            damping_ratio: 1.0,
            output_max: default_osc_output_max(),
            nullspace_kp: default_nullspace_kp(),
            rest_qpos: default_rest_qpos(),
            robosuite_reset_cache: false,
            gripper: Some(GripperConfig::default()),
        }
    }
}

/// robosuite's Panda gripper: the command ramps by `speed` per physics step
/// towards +1 (close) or -1 (open), mapped onto each actuator's ctrlrange.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperConfig {
    #[serde(default = "default_gripper_actuators")]
    pub actuators: Vec<String>,
    /// Per actuator, the direction of "close" (robosuite's Panda: -1 then +1).
    #[serde(default = "default_gripper_signs")]
    pub close_signs: Vec<f64>,
    #[serde(default = "default_gripper_speed")]
    pub speed: f64,
}

impl Default for GripperConfig {
    fn default() -> Self {
        GripperConfig {
            actuators: default_gripper_actuators(),
            close_signs: default_gripper_signs(),
            speed: default_gripper_speed(),
        }
    }
}

fn default_site() -> String {
    "grip_site".into()
}
fn default_arm_joints() -> Vec<String> {
    (1..=7).map(|i| format!("joint{i}")).collect()
}
fn default_osc_kp() -> f64 {
    150.0
}
fn default_one() -> f64 {
    1.0
}
fn default_osc_output_max() -> [f64; 6] {
    [0.05, 0.05, 0.05, 0.5, 0.5, 0.5]
}
fn default_nullspace_kp() -> f64 {
    10.0
}
fn default_rest_qpos() -> Vec<f64> {
    use std::f64::consts::PI;
    vec![0.0, PI / 16.0, 0.0, -PI / 2.0 - PI / 3.0, 0.0, PI - 0.2, PI / 4.0]
}
fn default_joint_kp() -> f64 {
    50.0
}
fn default_joint_output_max() -> f64 {
    0.05
}
fn default_gripper_actuators() -> Vec<String> {
    vec!["gripper_finger_j1".into(), "gripper_finger_j2".into()]
}
fn default_gripper_signs() -> Vec<f64> {
    vec![-1.0, 1.0]
}
fn default_gripper_speed() -> f64 {
    0.01
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationConfig {
    /// Camera name -> `[height, width]`; rendered only when the VLA asks.
    #[serde(default)]
    pub cameras: BTreeMap<String, [u32; 2]>,
    /// Bodies whose poses are observed as `object_pos/<name>` and `object_quat/<name>`
    /// (privileged state, for scripted policies and analysis).
    #[serde(default)]
    pub objects: Vec<String>,
    /// Observe the goal's current subgoal as `goal/subgoal`, `goal/object_pos`,
    /// `goal/handle_pos`, `goal/joint_pos`, ... (see goal.rs): the same vectors
    /// for every task, for experts and multi-task policies.
    #[serde(default)]
    pub goal: bool,
    /// Also observe `qpos` and `qvel` (for replays and fidelity checks).
    #[serde(default)]
    pub joints: bool,
    /// Geom groups not drawn (robosuite hides group 0, the collision geoms).
    pub hidden_geom_groups: Option<Vec<usize>>,
    /// Take LIBERO's observation vectors (`robot0_*`, `<object>_pos`, ...) and
    /// the camera images when robosuite's observables sample them: at the
    /// first substep of each sampling period, not after the last substep
    /// (see `sampling.rs`). Default: on for LIBERO bundles, off otherwise.
    pub robosuite_sampling: Option<bool>,
}
