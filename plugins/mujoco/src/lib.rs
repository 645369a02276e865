//! `mujoco`: the MuJoCo world model.
//!
//! A task is an MJCF scene, its initial states and a goal made of LIBERO's
//! predicates. The state of a node is MuJoCo's `mjSTATE_FULLPHYSICS |
//! mjSTATE_WARMSTART` plus the controller's own state (goals, gripper ramp), so
//! restoring a state and replaying a chunk reproduces qpos bit for bit. Copies
//! (`fork`) share the compiled `MjModel`.

mod articulation;
mod config;
mod control;
mod goal;
mod libero;
mod linalg;
mod placement;
mod portable;
mod predicates;
mod render;
mod sampling;
mod scene;

use std::path::PathBuf;
use std::sync::{Arc, Mutex, PoisonError};

use mujoco_rs::mujoco_c::mju_mat2Quat;
use mujoco_rs::prelude::*;
use vlaps_plugin_api::{
    anyhow, check_actions, export_plugin, parse_plugin_config, CameraInfo, EpisodeDefaults, Image, NamedVector,
    Observation, Perturbation, PluginContext, PortableState, StepOutcome, TaskInfo, WorldInfo, WorldModel,
};

pub use config::{Config, Reward};
use control::Controller;
use sampling::Clock;
use scene::{InitStates, Scene};

const STATE_SPEC: u32 = MjtState::mjSTATE_FULLPHYSICS as u32 | MjtState::mjSTATE_WARMSTART as u32;
const STATE_MAGIC: u32 = 0x4a4d_4c56; // "VLMJ"
/// LIBERO's observation key of a camera's image: `agentview` -> `agentview_image`.
const LIBERO_IMAGE_SUFFIX: &str = "_image";

type Data = MjData<Arc<MjModel>>;

/// Everything all copies of the world share: the config and the scenes of the
/// tasks last used, compiled on first use.
struct Shared {
    config: Config,
    controller: config::ControllerConfig,
    /// Per task, a digest of its scene file, initial states and settings.
    digests: Vec<String>,
    base_dir: PathBuf,
    init_states: Vec<InitStates>,
    /// Compiled scenes, the most recently used last. Only `SCENES_KEPT` stay:
    /// a worker that goes through a whole suite or four would otherwise hold
    /// every task's meshes (about 150 MB a LIBERO scene). Copies that still
    /// simulate a dropped scene keep it alive through their `Arc`.
    scenes: Mutex<Vec<(usize, Arc<Scene>)>>,
}

const SCENES_KEPT: usize = 4;

impl Shared {
    fn scene(&self, task: usize) -> Result<Arc<Scene>, String> {
        let mut kept = self.scenes.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(at) = kept.iter().position(|(t, _)| *t == task) {
            let entry = kept.remove(at);
            let scene = entry.1.clone();
            kept.push(entry);
            return Ok(scene);
        }
        let scene = Arc::new(Scene::load(
            &self.config,
            &self.config.tasks[task],
            &self.base_dir,
            self.init_states[task].clone(),
        )?);
        if kept.len() == SCENES_KEPT {
            kept.remove(0);
        }
        kept.push((task, scene.clone()));
        Ok(scene)
    }
}

fn vector(name: &str, values: Vec<f64>) -> NamedVector {
    NamedVector { name: name.into(), values: values.into_iter().map(|v| v as f32).collect() }
}

/// The task being simulated.
struct Active {
    task: usize,
    scene: Arc<Scene>,
    data: Data,
    controller: Controller,
    /// Whether positions and contacts match the state (false after a restore).
    derived_current: bool,
    action: Vec<f64>,
    /// With `observation.robosuite_sampling`: what robosuite's clock sampled last.
    sample: Option<Sample>,
}

/// LIBERO's observations as robosuite's clock last took them.
struct Sample {
    clock: Clock,
    /// The LIBERO-named vectors at that substep.
    vectors: Vec<NamedVector>,
    /// qpos at the start of that substep: the kinematics its sensors and
    /// cameras saw (mj_step integrates after computing them).
    qpos: Vec<f64>,
    /// Where images of the sampled kinematics are rendered; made on first use.
    scratch: Option<Data>,
}

pub struct MujocoWorld {
    shared: Arc<Shared>,
    active: Active,
}

impl Active {
    /// robosuite's `robot0_eef_pos` (the grip site), `robot0_eef_quat` (the
    /// hand body, xyzw), `robot0_joint_pos`, `robot0_gripper_qpos`, and each
    /// movable object's `<name>_pos` and `<name>_quat`, from the data as it is.
    fn libero_vectors(&self) -> Vec<NamedVector> {
        let (data, model) = (&self.data, &self.scene.model);
        let mut vectors = Vec::new();
        if let Some(site) = self.controller.site() {
            vectors.push(vector("robot0_eef_pos", data.site_xpos()[site].to_vec()));
        }
        if let Some(hand) = self.scene.libero.hand {
            vectors.push(vector("robot0_eef_quat", wxyz_to_xyzw(data.xquat()[hand]).to_vec()));
        }
        if let Some(arm) = self.controller.arm_qpos() {
            vectors.push(vector("robot0_joint_pos", arm.iter().map(|&i| data.qpos()[i]).collect()));
        }
        if let Some(gripper) = &self.controller.gripper {
            vectors
                .push(vector("robot0_gripper_qpos", gripper.joints(model).iter().map(|&i| data.qpos()[i]).collect()));
        }
        for (name, body) in &self.scene.libero.objects {
            vectors.push(vector(&format!("{name}_pos"), data.xpos()[*body].to_vec()));
            vectors.push(vector(&format!("{name}_quat"), wxyz_to_xyzw(data.xquat()[*body]).to_vec()));
        }
        vectors
    }

    /// The current (fresh) state as robosuite's forced update samples it.
    fn take_sample(&mut self) {
        if self.sample.is_none() {
            return;
        }
        let (vectors, qpos) = (self.libero_vectors(), self.data.qpos().to_vec());
        if let Some(sample) = self.sample.as_mut() {
            (sample.vectors, sample.qpos) = (vectors, qpos);
        }
    }

    /// The sample's part of a saved state: the clock, the vectors' values, qpos.
    fn save_sample(&self, out: &mut Vec<f64>) {
        if let Some(sample) = &self.sample {
            sample.clock.save(out);
            out.extend(sample.vectors.iter().flat_map(|v| v.values.iter().map(|&x| x as f64)));
            out.extend_from_slice(&sample.qpos);
        }
    }

    fn sample_len(&self) -> usize {
        self.sample.as_ref().map_or(0, |s| 2 + s.vectors.iter().map(|v| v.values.len()).sum::<usize>() + s.qpos.len())
    }

    fn load_sample(&mut self, mut state: &[f64]) {
        if let Some(sample) = &mut self.sample {
            sample.clock.load(state);
            state = &state[2..];
            for v in &mut sample.vectors {
                let (values, rest) = state.split_at(v.values.len());
                v.values.iter_mut().zip(values).for_each(|(x, &y)| *x = y as f32);
                state = rest;
            }
            sample.qpos.copy_from_slice(state);
        }
    }
}

impl MujocoWorld {
    pub fn new(mut config: Config, base_dir: PathBuf) -> Result<Self, String> {
        libero::expand(&mut config, &base_dir)?;
        if config.tasks.is_empty() {
            return Err("no tasks: give `tasks` or `libero`".into());
        }
        let init_states = config.tasks.iter().map(|t| InitStates::read(t, &base_dir)).collect::<Result<Vec<_>, _>>()?;
        for task in &config.tasks {
            let scene = base_dir.join(&task.scene);
            if !scene.is_file() {
                return Err(format!("task '{}': scene file not found: {}", task.name, scene.display()));
            }
        }
        let scenes = Mutex::new(Vec::with_capacity(SCENES_KEPT));
        let controller = config.controller.clone().unwrap_or_default();
        let digests = config.tasks.iter().map(|t| task_digest(t, &base_dir)).collect::<Result<_, _>>()?;
        let shared = Arc::new(Shared { config, controller, digests, base_dir, init_states, scenes });
        let active = Self::activate(&shared, 0)?;
        let mut world = MujocoWorld { shared, active };
        world.reset_to(0, 0)?;
        Ok(world)
    }

    fn activate(shared: &Arc<Shared>, task: usize) -> Result<Active, String> {
        Self::activate_scene(shared, task, shared.scene(task)?)
    }

    /// Task `task` simulated on `scene` (its shared scene, or a perturbed copy).
    fn activate_scene(shared: &Arc<Shared>, task: usize, scene: Arc<Scene>) -> Result<Active, String> {
        let controller = Controller::new(&scene.model, &shared.controller)
            .map_err(|e| format!("task '{}' controller: {e}", shared.config.tasks[task].name))?;
        let data = MjData::new(scene.model.clone());
        let sample = shared.config.observation.robosuite_sampling.unwrap_or(false).then(|| {
            let timestep = scene.model.opt().timestep;
            // robosuite samples at the control frequency.
            let control_hz = (1.0 / (scene.substeps as f64 * timestep)).round();
            Sample {
                clock: Clock::new(1.0 / control_hz, timestep),
                vectors: Vec::new(),
                qpos: Vec::new(),
                scratch: None,
            }
        });
        let mut active = Active { task, scene, data, controller, derived_current: false, action: Vec::new(), sample };
        active.data.forward();
        active.take_sample();
        Ok(active)
    }

    fn switch_to(&mut self, task: usize) -> Result<(), String> {
        if task >= self.shared.config.tasks.len() {
            return Err(format!("task index {task} out of range ({} tasks)", self.shared.config.tasks.len()));
        }
        if self.active.task != task {
            self.active = Self::activate(&self.shared, task)?;
        }
        Ok(())
    }

    fn reset_to(&mut self, task: usize, init_state: usize) -> Result<(), String> {
        self.switch_to(task)?;
        let a = &mut self.active;
        let count = a.scene.init_states.len();
        if init_state >= count {
            return Err(format!("initial state {init_state} out of range (task has {count})"));
        }
        let model = a.scene.model.clone();
        let (nq, nv) = (model.ffi().nq as usize, model.ffi().nv as usize);
        match &a.scene.init_states {
            InitStates::Rows { width, rows, .. } => {
                a.data.reset();
                let row = &rows[init_state * width..(init_state + 1) * width];
                // SAFETY: writing plain numbers into mjData's time field.
                unsafe { a.data.ffi_mut().time = row[0] };
                a.data.qpos_mut().copy_from_slice(&row[1..1 + nq]);
                a.data.qvel_mut().copy_from_slice(&row[1 + nq..1 + nq + nv]);
            }
            InitStates::Keyframe(None) => a.data.reset(),
            InitStates::Keyframe(Some(key)) => {
                let id = model.name_to_id(MjtObjBase::mjOBJ_KEY, key).expect("checked at load");
                a.data.reset_keyframe(id).map_err(|e| format!("keyframe '{key}': {e}"))?;
            }
        }
        a.data.forward();
        a.controller.reset(&a.data);
        a.derived_current = true;
        if let Some(sample) = &mut a.sample {
            sample.clock.reset();
        }
        a.take_sample();
        Ok(())
    }

    fn warnings(data: &Data) -> i32 {
        let w = data.warning();
        [MjtWarning::mjWARN_BADQACC, MjtWarning::mjWARN_BADQPOS, MjtWarning::mjWARN_BADQVEL]
            .iter()
            .map(|&k| w[k as usize].number)
            .sum()
    }

    /// One control step: `substeps` physics steps under one action.
    /// Returns why the simulation failed, if it did.
    fn control_step(&mut self, action: &[f32], mut trace: Option<&mut Vec<f64>>) -> Option<String> {
        let a = &mut self.active;
        a.action.clear();
        a.action.extend(action.iter().map(|&x| x as f64));
        for substep in 0..a.scene.substeps {
            // robosuite runs mj_forward, the controller, then mj_step; mj_step1,
            // the controller, mj_step2 computes the same in one pass instead of two.
            let before = Self::warnings(&a.data);
            let sampled = a.sample.as_mut().is_some_and(|s| s.clock.tick());
            if sampled {
                let qpos = a.data.qpos().to_vec();
                a.sample.as_mut().expect("ticked").qpos = qpos;
            }
            a.data.step1();
            if substep == 0 {
                a.controller.set_goal(&a.data, &a.action);
            }
            a.controller.apply(&mut a.data, &a.action);
            if let Some(trace) = trace.as_deref_mut() {
                trace.extend_from_slice(a.data.ctrl());
            }
            a.data.step2();
            if Self::warnings(&a.data) > before || a.data.qpos().iter().any(|q| !q.is_finite()) {
                return Some(format!(
                    "simulation unstable at t = {:.3} s: MuJoCo reported bad accelerations or positions (the state was reset by MuJoCo)",
                    a.data.time()
                ));
            }
            if sampled {
                // After mj_step2: qpos integrated, kinematics still those of
                // the substep's start, as robosuite's sensors read them.
                a.sample.as_mut().expect("ticked").vectors = a.libero_vectors();
            }
        }
        a.derived_current = true;
        None
    }

    /// Control steps of `actions` (row-major) from the current state, returning
    /// the controls of every substep: what `bare_mj_steps` replays.
    #[doc(hidden)]
    pub fn control_trace(&mut self, actions: &[f32]) -> Vec<f64> {
        let mut trace = Vec::new();
        for action in actions.chunks_exact(self.active.controller.action_dim()) {
            self.control_step(action, Some(&mut trace));
        }
        trace
    }

    /// Bare `mj_step`s from the current state with the controls of a
    /// `control_trace`, without the controller or any check: the same physics
    /// as those control steps, the baseline of `cargo bench -p vlaps-plugin-mujoco`.
    #[doc(hidden)]
    pub fn bare_mj_steps(&mut self, trace: &[f64]) {
        let nu = self.active.data.ctrl().len();
        for ctrl in trace.chunks_exact(nu) {
            self.active.data.ctrl_mut().copy_from_slice(ctrl);
            self.active.data.step();
        }
        self.active.derived_current = false;
    }

    /// Physics substeps per control step.
    #[doc(hidden)]
    pub fn substeps(&self) -> usize {
        self.active.scene.substeps as usize
    }

    fn ensure_derived(&mut self) {
        if !self.active.derived_current {
            self.active.data.forward();
            self.active.derived_current = true;
        }
    }

    /// With the `progress` reward: what is left to do (`GoalObservation::remaining`).
    fn remaining(&mut self) -> Option<f64> {
        if self.shared.config.reward != Reward::Progress {
            return None;
        }
        self.ensure_derived();
        let a = &self.active;
        let hand = a.controller.site().map(|site| a.data.site_xpos()[site]);
        a.scene.goal_observation.as_ref().map(|goal| goal.remaining(&a.scene.goal, &a.data, hand))
    }

    fn observation(&mut self, images: &[String]) -> Result<Observation, String> {
        self.ensure_derived();
        let a = &mut self.active;
        let model = a.scene.model.clone();
        let mut vectors = Vec::new();
        if let Some(site) = a.controller.site() {
            let pos = a.data.site_xpos()[site];
            let quat = mat_to_quat(&a.data.site_xmat()[site]);
            vectors.push(vector("eef_pos", pos.to_vec()));
            vectors.push(vector("eef_quat", wxyz_to_xyzw(quat).to_vec()));
            vectors.push(vector("eef_axis_angle", axis_angle(quat).to_vec()));
        }
        if let Some(gripper) = &a.controller.gripper {
            let qpos: Vec<f64> = gripper.joints(&model).iter().map(|&i| a.data.qpos()[i]).collect();
            vectors.push(vector("gripper_qpos", qpos));
        }
        // LIBERO's (robosuite's) own keys, so that a policy trained on its
        // datasets sees the numbers it was trained on: as robosuite's clock
        // sampled them, or now.
        match &a.sample {
            Some(sample) => vectors.extend(sample.vectors.iter().cloned()),
            None => vectors.extend(a.libero_vectors()),
        }
        if self.shared.config.observation.joints {
            vectors.push(vector("qpos", a.data.qpos().to_vec()));
            vectors.push(vector("qvel", a.data.qvel().to_vec()));
        }
        for (name, body) in &a.scene.objects {
            vectors.push(vector(&format!("object_pos/{name}"), a.data.xpos()[*body].to_vec()));
            vectors.push(vector(&format!("object_quat/{name}"), wxyz_to_xyzw(a.data.xquat()[*body]).to_vec()));
        }
        if let Some(goal) = a.scene.goal_observation.as_ref().filter(|_| self.shared.config.observation.goal) {
            vectors.extend(goal.vectors(&a.scene.goal, &a.data).into_iter().map(|(name, values)| vector(name, values)));
        }
        let mut rendered = Vec::new();
        for name in images {
            // With robosuite's clock, `<camera>_image` is LIBERO's own key: the
            // same render in OpenGL's order, bottom row first, as LIBERO returns it.
            let (base, libero_order) = match name.strip_suffix(LIBERO_IMAGE_SUFFIX).filter(|_| a.sample.is_some()) {
                Some(base) => (base, true),
                None => (name.as_str(), false),
            };
            let camera = a.scene.cameras.iter().find(|c| c.name == base).ok_or_else(|| {
                let known: Vec<&str> = a.scene.cameras.iter().map(|c| c.name.as_str()).collect();
                format!(
                    "camera '{name}' is not in observation.cameras (configured: {})",
                    if known.is_empty() { "none".into() } else { known.join(", ") }
                )
            })?;
            let pixels = match &mut a.sample {
                Some(sample) => {
                    let scratch = sample.scratch.get_or_insert_with(|| MjData::new(model.clone()));
                    scratch.qpos_mut().copy_from_slice(&sample.qpos);
                    scratch.mocap_pos_mut().copy_from_slice(a.data.mocap_pos());
                    scratch.mocap_quat_mut().copy_from_slice(a.data.mocap_quat());
                    scratch.kinematics();
                    scratch.com_pos();
                    scratch.camlight();
                    render::render(scratch, camera, &a.scene.hidden_geom_groups)?
                }
                None => render::render(&mut a.data, camera, &a.scene.hidden_geom_groups)?,
            };
            let pixels = match libero_order {
                true => pixels.chunks_exact(camera.width as usize * 3).rev().flatten().copied().collect(),
                false => pixels,
            };
            rendered.push(Image { name: name.clone(), height: camera.height, width: camera.width, pixels });
        }
        Ok(Observation { images: rendered, vectors })
    }

    fn save(&self) -> Vec<u8> {
        let a = &self.active;
        let model = &a.scene.model;
        let physics_len = model.state_size(STATE_SPEC);
        let mut values = vec![0.0; physics_len];
        a.data.read_state_into(STATE_SPEC, &mut values);
        a.controller.save(&mut values);
        a.save_sample(&mut values);
        let mut bytes = Vec::with_capacity(12 + values.len() * 8);
        bytes.extend_from_slice(&STATE_MAGIC.to_le_bytes());
        bytes.extend_from_slice(&(a.task as u32).to_le_bytes());
        bytes.extend_from_slice(&(physics_len as u32).to_le_bytes());
        for v in values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<(), String> {
        let word = |i: usize| bytes.get(i * 4..i * 4 + 4).map(|b| u32::from_le_bytes(b.try_into().unwrap()));
        if word(0) != Some(STATE_MAGIC) {
            return Err("not a state saved by the mujoco world model".into());
        }
        let (Some(task), Some(physics_len)) = (word(1), word(2)) else {
            return Err(format!("a saved state of {} bytes is shorter than its 12-byte header", bytes.len()));
        };
        let (task, physics_len) = (task as usize, physics_len as usize);
        self.switch_to(task)?;
        let a = &mut self.active;
        let expected = a.scene.model.state_size(STATE_SPEC) + a.controller.state_len() + a.sample_len();
        let body = &bytes[12..];
        let values: Vec<f64> = body.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect();
        if physics_len != a.scene.model.state_size(STATE_SPEC)
            || values.len() != expected
            || !body.len().is_multiple_of(8)
        {
            return Err(format!(
                "a saved state of {} values does not fit this scene ({expected} expected)",
                values.len()
            ));
        }
        a.data.set_state(&values[..physics_len], STATE_SPEC).map_err(|e| format!("restoring the MuJoCo state: {e}"))?;
        let controller_len = a.controller.state_len();
        a.controller.load(&values[physics_len..physics_len + controller_len]);
        a.load_sample(&values[physics_len + controller_len..]);
        a.derived_current = false;
        Ok(())
    }
}

/// FNV-1a (64-bit) of the scene file, the initial states file and the task's
/// settings. A LIBERO scene names its assets by their SHA-256, so its digest
/// covers the meshes and textures too; other scenes' asset files are not read.
fn task_digest(task: &config::TaskConfig, base_dir: &std::path::Path) -> Result<String, String> {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |bytes: &[u8]| {
        for &b in bytes {
            hash = (hash ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for path in std::iter::once(&task.scene).chain(task.init_states.as_ref()) {
        let path = base_dir.join(path);
        feed(&std::fs::read(&path).map_err(|e| format!("task '{}': {}: {e}", task.name, path.display()))?);
    }
    feed(
        format!(
            "{:?}{:?}{:?}{:?}{:?}{:?}",
            task.instruction, task.goal, task.keyframe, task.max_steps, task.wait_steps, task.wait_action
        )
        .as_bytes(),
    );
    // Only when there are any, so that the tasks without keep their digests.
    if !task.preconditions.is_empty() {
        feed(format!("{:?}", task.preconditions).as_bytes());
    }
    Ok(format!("fnv1a64:{hash:016x}"))
}

fn mat_to_quat(mat: &[f64; 9]) -> [f64; 4] {
    let mut quat = [0.0; 4];
    // SAFETY: mju_mat2Quat reads 9 and writes 4 numbers.
    unsafe { mju_mat2Quat(&mut quat, mat) };
    quat
}

/// robosuite reports quaternions as (x, y, z, w); MuJoCo stores (w, x, y, z).
fn wxyz_to_xyzw(q: [f64; 4]) -> [f64; 4] {
    [q[1], q[2], q[3], q[0]]
}

/// robosuite's `quat2axisangle`.
fn axis_angle(wxyz: [f64; 4]) -> [f64; 3] {
    let w = wxyz[0].clamp(-1.0, 1.0);
    let den = (1.0 - w * w).sqrt();
    if den < 1e-12 {
        return [0.0; 3];
    }
    let scale = 2.0 * w.acos() / den;
    [wxyz[1] * scale, wxyz[2] * scale, wxyz[3] * scale]
}

/// The plugin's internal errors are plain strings.
fn plain(message: String) -> vlaps_plugin_api::Error {
    anyhow!(message)
}

impl WorldModel for MujocoWorld {
    fn info(&self) -> vlaps_plugin_api::Result<WorldInfo> {
        let action_dim = self.active.controller.action_dim() as u32;
        let tasks = self
            .shared
            .config
            .tasks
            .iter()
            .zip(&self.shared.init_states)
            .zip(&self.shared.digests)
            .map(|((t, s), digest)| TaskInfo {
                name: t.name.clone(),
                instruction: t.instruction.clone(),
                num_init_states: s.len() as u32,
                defaults: EpisodeDefaults {
                    max_steps: t.max_steps,
                    wait_steps: t.wait_steps,
                    wait_action: t.wait_action.clone(),
                },
                digest: digest.clone(),
            })
            .collect();
        let cameras = self
            .active
            .scene
            .cameras
            .iter()
            .flat_map(|c| {
                let libero = self.active.sample.is_some().then(|| format!("{}{LIBERO_IMAGE_SUFFIX}", c.name));
                std::iter::once(c.name.clone()).chain(libero).map(|name| CameraInfo {
                    name,
                    height: c.height,
                    width: c.width,
                })
            })
            .collect();
        Ok(WorldInfo { action_dim, tasks, cameras })
    }

    fn reset(&mut self, task: u32, init_state: u32) -> vlaps_plugin_api::Result<()> {
        self.reset_to(task as usize, init_state as usize).map_err(plain)
    }

    fn save_state(&self) -> vlaps_plugin_api::Result<Vec<u8>> {
        Ok(self.save())
    }

    fn restore_state(&mut self, state: &[u8]) -> vlaps_plugin_api::Result<()> {
        self.restore(state).map_err(plain)
    }

    fn step(&mut self, actions: &[f32]) -> vlaps_plugin_api::Result<StepOutcome> {
        let dim = self.active.controller.action_dim();
        check_actions(actions, dim)?;
        let before = self.remaining();
        let (mut executed, mut success) = (0, false);
        for action in actions.chunks_exact(dim) {
            if let Some(reason) = self.control_step(action, None) {
                return Ok(StepOutcome::failed(reason, executed));
            }
            executed += 1;
            success = self.active.scene.goal.holds(&self.active.data);
            if success {
                break;
            }
        }
        let mut outcome = if success { StepOutcome::succeeded(executed) } else { StepOutcome::ongoing(executed) };
        // The shaping terms telescope: the step earns the distance it covered.
        if let (Some(before), Some(after)) = (before, self.remaining()) {
            outcome.reward += before - after;
        }
        Ok(outcome)
    }

    fn observe(&mut self, images: &[String]) -> vlaps_plugin_api::Result<Observation> {
        self.observation(images).map_err(plain)
    }

    fn instruction(&self) -> vlaps_plugin_api::Result<String> {
        Ok(self.shared.config.tasks[self.active.task].instruction.clone())
    }

    /// A copy of a perturbed world has the unperturbed physics.
    fn fork(&self) -> vlaps_plugin_api::Result<Box<dyn WorldModel>> {
        let active = MujocoWorld::activate(&self.shared, self.active.task).map_err(plain)?;
        let mut world = MujocoWorld { shared: self.shared.clone(), active };
        world.restore(&self.save()).map_err(plain)?;
        Ok(Box::new(world))
    }

    fn export_state(&self) -> vlaps_plugin_api::Result<PortableState> {
        Ok(self.export())
    }

    fn import_state(&mut self, state: &PortableState) -> vlaps_plugin_api::Result<()> {
        self.import(state)
    }

    fn perturb(&mut self, perturbation: &Perturbation, seed: u64) -> vlaps_plugin_api::Result<()> {
        self.perturb_copy(perturbation, seed).map_err(plain)
    }
}

fn create(context: &PluginContext) -> vlaps_plugin_api::Result<MujocoWorld> {
    let config: Config = parse_plugin_config(&context.config_toml)?;
    MujocoWorld::new(config, context.base_dir.clone()).map_err(plain)
}

export_plugin!(WorldModel, create);

#[cfg(test)]
mod tests;
