//! A task's compiled scene: the shared `MjModel` and the ids the world needs.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::config::{Config, PhysicsScale, Reward, TaskConfig};
use crate::control::find;
use crate::goal::GoalObservation;
use crate::portable::{scale_physics, Quantity};
use crate::predicates::Goal;

#[derive(Debug, Clone)]
pub struct Camera {
    pub name: String,
    pub id: usize,
    pub height: u32,
    pub width: u32,
}

/// What every copy of a task's world shares.
#[derive(Clone)]
pub struct Scene {
    pub model: Arc<MjModel>,
    pub init_states: InitStates,
    pub goal: Goal,
    pub cameras: Vec<Camera>,
    pub objects: Vec<(String, usize)>,
    /// What LIBERO's env observes under robosuite's names.
    pub libero: LiberoBodies,
    /// With `observation.goal` or the `progress` reward.
    pub goal_observation: Option<GoalObservation>,
    pub hidden_geom_groups: Vec<usize>,
    pub substeps: u32,
}

/// A task's initial states, read when the plugin starts (they give `num_init_states`).
#[derive(Debug, Clone)]
pub enum InitStates {
    /// Rows of `[time, qpos, qvel]`.
    Rows { path: PathBuf, width: usize, rows: Vec<f64> },
    /// One state: this keyframe, or the model's defaults.
    Keyframe(Option<String>),
}

impl Scene {
    /// The same scene simulated with another model (perturbed physics).
    pub fn with_model(&self, model: MjModel) -> Scene {
        Scene { model: Arc::new(model), ..self.clone() }
    }
}

impl InitStates {
    pub fn read(task: &TaskConfig, base_dir: &Path) -> Result<Self, String> {
        match &task.init_states {
            None => Ok(InitStates::Keyframe(task.keyframe.clone())),
            Some(path) => {
                let path = base_dir.join(path);
                let array = vlaps_npy::read(&path).map_err(|e| e.to_string())?;
                let [n, width] = array.shape[..] else {
                    return Err(format!(
                        "{}: initial states must have shape (N, 1 + nq + nv), found {:?}",
                        path.display(),
                        array.shape
                    ));
                };
                if n == 0 {
                    return Err(format!("{}: no initial states", path.display()));
                }
                Ok(InitStates::Rows { path, width, rows: array.data })
            }
        }
    }

    pub fn len(&self) -> usize {
        match self {
            InitStates::Rows { width, rows, .. } => rows.len() / width,
            InitStates::Keyframe(_) => 1,
        }
    }
}

impl Scene {
    pub fn load(config: &Config, task: &TaskConfig, base_dir: &Path, init_states: InitStates) -> Result<Self, String> {
        let path = base_dir.join(&task.scene);
        if !path.is_file() {
            return Err(format!("task '{}': scene file not found: {}", task.name, path.display()));
        }
        let mut model =
            MjModel::from_xml(&path).map_err(|e| format!("{}: MuJoCo cannot load this scene: {e}", path.display()))?;
        let scale = config.physics_scale;
        if scale != PhysicsScale::default() {
            if [scale.friction, scale.mass, scale.damping].iter().any(|&x| !(x.is_finite() && x > 0.0)) {
                return Err(format!("physics_scale: factors must be positive numbers, found {scale:?}"));
            }
            scale_physics(&mut model, |quantity| match quantity {
                Quantity::Friction => scale.friction,
                Quantity::Mass => scale.mass,
                Quantity::Damping => scale.damping,
            });
        }
        let timestep = model.opt().timestep;
        let substeps = config.substeps.unwrap_or_else(|| (config.control_period / timestep).round().max(1.0) as u32);

        let mut cameras = Vec::new();
        for (name, &[height, width]) in &config.observation.cameras {
            let id = find(&model, MjtObjBase::mjOBJ_CAMERA, name, "camera")?;
            cameras.push(Camera { name: name.clone(), id, height, width });
        }
        let global = &mut model.vis_mut().global;
        global.offwidth = global.offwidth.max(cameras.iter().map(|c| c.width as i32).max().unwrap_or(0));
        global.offheight = global.offheight.max(cameras.iter().map(|c| c.height as i32).max().unwrap_or(0));
        if config.fast_render {
            let quality = &mut model.vis_mut().quality;
            quality.shadowsize = 0;
            quality.offsamples = 0;
        }

        let (nq, nv) = (model.ffi().nq as usize, model.ffi().nv as usize);
        match &init_states {
            InitStates::Rows { path, width, .. } if *width != 1 + nq + nv => {
                return Err(format!(
                    "{}: rows have {width} values but the scene {} needs 1 + nq + nv = {} ([time, qpos, qvel])",
                    path.display(),
                    task.scene.display(),
                    1 + nq + nv
                ))
            }
            InitStates::Keyframe(Some(key)) => {
                find(&model, MjtObjBase::mjOBJ_KEY, key, "keyframe")?;
            }
            _ => {}
        }
        let objects = config
            .observation
            .objects
            .iter()
            .map(|o| find(&model, MjtObjBase::mjOBJ_BODY, o, "body").map(|id| (o.clone(), id)))
            .collect::<Result<_, _>>()?;
        let goal = Goal::compile(&model, &task.goal).map_err(|e| format!("task '{}' goal: {e}", task.name))?;
        let hidden_geom_groups = config.observation.hidden_geom_groups.clone().unwrap_or_default();
        if let Some(bad) = hidden_geom_groups.iter().find(|&&g| g >= mujoco_rs::mujoco_c::mjNGROUP as usize) {
            return Err(format!(
                "observation.hidden_geom_groups: {bad} is not a geom group (0..{})",
                mujoco_rs::mujoco_c::mjNGROUP
            ));
        }
        let libero = LiberoBodies::find(&model);
        let model = Arc::new(model);
        let preconditions = Goal::compile_conditions(&model, &task.preconditions)
            .map_err(|e| format!("task '{}' preconditions: {e}", task.name))?;
        let goal_observation = match config.observation.goal || config.reward == Reward::Progress {
            true => Some(
                GoalObservation::new(&model, &goal, preconditions).map_err(|e| format!("task '{}': {e}", task.name))?,
            ),
            false => None,
        };
        Ok(Scene { model, init_states, goal, cameras, objects, libero, goal_observation, hidden_geom_groups, substeps })
    }
}

/// The bodies behind LIBERO's observation keys: robosuite's `robot0_eef_quat`
/// is the orientation of the hand body (not of the grip site), and each movable
/// object's `<name>_pos` / `<name>_quat` is the pose of its root body, named
/// `<name>_main` by robosuite's object models.
#[derive(Debug, Clone, Default)]
pub struct LiberoBodies {
    pub hand: Option<usize>,
    pub objects: Vec<(String, usize)>,
}

impl LiberoBodies {
    pub fn find(model: &MjModel) -> LiberoBodies {
        let hand = model.name_to_id(MjtObjBase::mjOBJ_BODY, "robot0_right_hand");
        let free = |body: usize| {
            let (first, count) = (model.body_jntadr()[body], model.body_jntnum()[body]);
            (first..first + count).any(|j| j >= 0 && model.jnt_type()[j as usize] == MjtJoint::mjJNT_FREE)
        };
        let objects = (0..model.ffi().nbody as usize)
            .filter_map(|body| {
                let name = model.id_to_name(MjtObjBase::mjOBJ_BODY, body)?.strip_suffix("_main")?;
                free(body).then(|| (name.to_string(), body))
            })
            .collect();
        LiberoBodies { hand, objects }
    }
}
