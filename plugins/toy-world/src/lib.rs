//! `toy-world` — a TEST FIXTURE, not a simulator of anything real.
//!
//! A point in the unit square moves by `step_size * clip(action, -1, 1)` per
//! action. Walls block motion along each axis separately (so the point slides
//! along them); pits end the episode as a failure; reaching the goal disc is a
//! sparse success with reward 1. A goal-seeking policy that ignores the walls
//! gets stuck, which is what makes search worth testing here, in microseconds
//! per step and without MuJoCo. Its "physics" is the step size: `perturb`
//! jitters the position (`qpos`) and scales a copy's step (`friction`), and
//! its portable state (`position`, `goal`, `steps`, `task`) lets one toy world
//! be the real world of another.

use serde::Deserialize;
use vlaps_plugin_api::rng::Rng;
use vlaps_plugin_api::{
    bail, ensure, export_plugin, parse_plugin_config, CameraInfo, Context, Image, NamedVector, Observation,
    Perturbation, PluginContext, PortableState, Result, StepOutcome, TaskInfo, WorldInfo, WorldModel,
};
use vlaps_plugin_test_support::Fault;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub x: [f64; 2],
    pub y: [f64; 2],
}

impl Rect {
    const fn new(x0: f64, x1: f64, y0: f64, y1: f64) -> Self {
        Rect { x: [x0, x1], y: [y0, y1] }
    }

    fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.x[0] && p[0] <= self.x[1] && p[1] >= self.y[0] && p[1] <= self.y[1]
    }

    fn sample(&self, rng: &mut Rng) -> [f64; 2] {
        [self.x[0] + rng.next_f64() * (self.x[1] - self.x[0]), self.y[0] + rng.next_f64() * (self.y[1] - self.y[0])]
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub name: &'static str,
    pub instruction: &'static str,
    pub walls: &'static [Rect],
    pub pits: &'static [Rect],
    pub starts: Rect,
    pub goals: Rect,
}

/// The built-in tasks. In `corridor` and `pit` the straight line to the goal is
/// safe but passes close to pits, so a noisy policy often falls in; in `wall`
/// it runs into a wall whose only gap is at the top.
pub const LAYOUTS: &[Layout] = &[
    Layout {
        name: "corridor",
        instruction: "walk down the corridor to the goal",
        walls: &[],
        pits: &[Rect::new(0.25, 0.75, 0.0, 0.43), Rect::new(0.25, 0.75, 0.57, 1.0)],
        starts: Rect::new(0.05, 0.15, 0.45, 0.55),
        goals: Rect::new(0.85, 0.95, 0.45, 0.55),
    },
    Layout {
        name: "pit",
        instruction: "reach the goal without falling into the pit",
        walls: &[],
        pits: &[Rect::new(0.3, 0.7, 0.2, 0.55)],
        starts: Rect::new(0.05, 0.2, 0.58, 0.68),
        goals: Rect::new(0.8, 0.95, 0.58, 0.68),
    },
    Layout {
        name: "wall",
        instruction: "go around the wall to the goal",
        walls: &[Rect::new(0.45, 0.55, 0.0, 0.72)],
        pits: &[],
        starts: Rect::new(0.05, 0.3, 0.05, 0.95),
        goals: Rect::new(0.7, 0.95, 0.05, 0.65),
    },
];

const GOAL_RADIUS: f64 = 0.05;
const CAMERA: &str = "top";

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Task names to offer, from `corridor`, `pit` and `wall`; all by default.
    pub tasks: Option<Vec<String>>,
    #[serde(default = "default_init_states")]
    pub init_states: u32,
    #[serde(default = "default_step_size")]
    pub step_size: f64,
    /// Side of the square `top` camera image.
    #[serde(default = "default_image_size")]
    pub image_size: u32,
    /// Fault injection for tests: the simulation "goes unstable" at this step of an episode.
    pub unstable_at_step: Option<u32>,
    /// Fault injection for tests: `step` panics, aborts the process, dies of
    /// a segmentation fault, fills memory (1 GiB, touched) or never returns
    /// when a copy of the world reaches step `at` of one episode.
    pub panic_at_step: Option<Fault>,
    pub abort_at_step: Option<Fault>,
    pub segfault_at_step: Option<Fault>,
    pub fill_memory_at_step: Option<Fault>,
    pub hang_at_step: Option<Fault>,
    /// Fault injection for tests: `restore_state` keeps the position only to
    /// float32 precision, as a world that saves its state lossily would.
    #[serde(default)]
    pub lossy_restore: bool,
}

/// The observation vector that names the episode, `episode:<task>` = `[init_state]`,
/// so that a fixture VLA can aim its faults at one episode too.
pub const EPISODE_VECTOR_PREFIX: &str = "episode:";

fn default_init_states() -> u32 {
    20
}
fn default_step_size() -> f64 {
    0.03
}
fn default_image_size() -> u32 {
    32
}

/// Everything that changes during an episode; `save_state` writes it as bytes.
#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    task: u32,
    position: [f64; 2],
    goal: [f64; 2],
    steps: u32,
}

const STATE_BYTES: usize = 4 + 4 * 8 + 4;

impl State {
    fn to_bytes(self) -> Vec<u8> {
        let mut out = Vec::with_capacity(STATE_BYTES);
        out.extend_from_slice(&self.task.to_le_bytes());
        for v in self.position.iter().chain(&self.goal) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.steps.to_le_bytes());
        out
    }

    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != STATE_BYTES {
            return None;
        }
        let f = |i: usize| f64::from_le_bytes(bytes[4 + 8 * i..12 + 8 * i].try_into().unwrap());
        Some(State {
            task: u32::from_le_bytes(bytes[0..4].try_into().unwrap()),
            position: [f(0), f(1)],
            goal: [f(2), f(3)],
            steps: u32::from_le_bytes(bytes[36..40].try_into().unwrap()),
        })
    }
}

#[derive(Debug, Clone)]
pub struct ToyWorld {
    config: Config,
    layouts: Vec<&'static Layout>,
    state: State,
    /// This copy's step size (`step_size`, unless perturbed).
    step_size: f64,
    /// The initial state of the current episode (forks share it).
    init_state: u32,
}

impl ToyWorld {
    pub fn new(config: Config) -> Result<Self> {
        let layouts = match &config.tasks {
            None => LAYOUTS.iter().collect(),
            Some(names) => names
                .iter()
                .map(|name| {
                    LAYOUTS.iter().find(|l| l.name == name).with_context(|| {
                        let known: Vec<_> = LAYOUTS.iter().map(|l| l.name).collect();
                        format!("unknown task '{name}' (toy-world has: {})", known.join(", "))
                    })
                })
                .collect::<Result<_>>()?,
        };
        ensure!(
            config.step_size > 0.0 && config.step_size < 1.0,
            "step_size must be in (0, 1), found {}",
            config.step_size
        );
        let state = State { task: 0, position: [0.0; 2], goal: [1.0; 2], steps: 0 };
        let step_size = config.step_size;
        let mut world = ToyWorld { config, layouts, state, step_size, init_state: 0 };
        world.reset_to(0, 0)?;
        Ok(world)
    }

    fn layout(&self) -> &'static Layout {
        self.layouts[self.state.task as usize]
    }

    fn reset_to(&mut self, task: u32, init_state: u32) -> Result<()> {
        let layout = *self
            .layouts
            .get(task as usize)
            .with_context(|| format!("task index {task} out of range (toy-world has {} tasks)", self.layouts.len()))?;
        ensure!(
            init_state < self.config.init_states,
            "initial state {init_state} out of range (task '{}' has {})",
            layout.name,
            self.config.init_states
        );
        self.init_state = init_state;
        let mut rng = Rng::derive(init_state as u64, task as u64 + 1);
        let position = layout.starts.sample(&mut rng);
        let goal = layout.goals.sample(&mut rng);
        self.state = State { task, position, goal, steps: 0 };
        Ok(())
    }

    fn blocked(&self, p: [f64; 2]) -> bool {
        !(0.0..=1.0).contains(&p[0])
            || !(0.0..=1.0).contains(&p[1])
            || self.layout().walls.iter().any(|w| w.contains(p))
    }

    /// Moves by one action, one axis at a time so that walls are slid along.
    fn apply(&mut self, action: &[f32]) {
        for axis in 0..2 {
            let mut next = self.state.position;
            next[axis] += self.step_size * (action[axis] as f64).clamp(-1.0, 1.0);
            if !self.blocked(next) {
                self.state.position = next;
            }
        }
        self.state.steps += 1;
    }

    fn render(&self) -> Image {
        let size = self.config.image_size as usize;
        let mut pixels = vec![255u8; size * size * 3];
        let layout = self.layout();
        for row in 0..size {
            for col in 0..size {
                let p = [(col as f64 + 0.5) / size as f64, 1.0 - (row as f64 + 0.5) / size as f64];
                let dist = |q: [f64; 2]| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                let rgb = if dist(self.state.position) < 1.5 / size as f64 {
                    [220, 30, 30]
                } else if dist(self.state.goal) < GOAL_RADIUS {
                    [30, 180, 60]
                } else if layout.walls.iter().any(|w| w.contains(p)) {
                    [110, 110, 110]
                } else if layout.pits.iter().any(|w| w.contains(p)) {
                    [0, 0, 0]
                } else {
                    continue;
                };
                pixels[(row * size + col) * 3..][..3].copy_from_slice(&rgb);
            }
        }
        Image { name: CAMERA.into(), height: size as u32, width: size as u32, pixels }
    }

    fn strikes(&self, fault: &Option<Fault>) -> bool {
        Fault::strikes(fault, self.layout().name, self.init_state, self.state.steps)
    }

    /// The injected faults, checked before each action.
    fn inject_faults(&self) {
        let at =
            || format!("step {} of task {} initial state {}", self.state.steps, self.layout().name, self.init_state);
        if self.strikes(&self.config.panic_at_step) {
            panic!("injected panic at {}", at());
        }
        if self.strikes(&self.config.abort_at_step) {
            eprintln!("toy-world: injected abort at {}", at());
            std::process::abort();
        }
        if self.strikes(&self.config.segfault_at_step) {
            eprintln!("toy-world: injected segmentation fault at {}", at());
            // SAFETY: none; writing through a null pointer is the fault asked for.
            unsafe { std::ptr::null_mut::<u8>().write_volatile(1) };
        }
        if self.strikes(&self.config.fill_memory_at_step) {
            let pieces: Vec<Vec<u8>> = (0..64).map(|_| std::hint::black_box(vec![1u8; 16 << 20])).collect();
            eprintln!("toy-world: filled {} MiB at {}", pieces.len() * 16, at());
        }
        if self.strikes(&self.config.hang_at_step) {
            loop {
                std::thread::sleep(std::time::Duration::from_secs(3600));
            }
        }
    }
}

impl WorldModel for ToyWorld {
    fn info(&self) -> Result<WorldInfo> {
        let tasks = self
            .layouts
            .iter()
            .map(|l| TaskInfo {
                name: l.name.into(),
                instruction: l.instruction.into(),
                num_init_states: self.config.init_states,
                ..TaskInfo::default()
            })
            .collect();
        let size = self.config.image_size;
        Ok(WorldInfo {
            action_dim: 2,
            tasks,
            cameras: vec![CameraInfo { name: CAMERA.into(), height: size, width: size }],
        })
    }

    fn reset(&mut self, task: u32, init_state: u32) -> Result<()> {
        self.reset_to(task, init_state)
    }

    fn save_state(&self) -> Result<Vec<u8>> {
        Ok(self.state.to_bytes())
    }

    fn restore_state(&mut self, state: &[u8]) -> Result<()> {
        match State::from_bytes(state) {
            Some(mut s) if (s.task as usize) < self.layouts.len() => {
                if self.config.lossy_restore {
                    s.position = s.position.map(|p| p as f32 as f64);
                }
                self.state = s;
                Ok(())
            }
            _ => bail!("not a toy-world state ({} bytes, expected {STATE_BYTES})", state.len()),
        }
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        ensure!(actions.len().is_multiple_of(2), "{} values is not a whole number of 2-D actions", actions.len());
        let mut executed = 0;
        for action in actions.chunks_exact(2) {
            self.inject_faults();
            if self.config.unstable_at_step == Some(self.state.steps) {
                let reason = format!("simulation unstable: position became NaN at step {}", self.state.steps);
                return Ok(StepOutcome::failed(reason, executed));
            }
            self.apply(action);
            executed += 1;
            let p = self.state.position;
            if self.layout().pits.iter().any(|pit| pit.contains(p)) {
                return Ok(StepOutcome::failed("fell into a pit", executed));
            }
            let to_goal = ((p[0] - self.state.goal[0]).powi(2) + (p[1] - self.state.goal[1]).powi(2)).sqrt();
            if to_goal < GOAL_RADIUS {
                return Ok(StepOutcome::succeeded(executed));
            }
        }
        Ok(StepOutcome::ongoing(executed))
    }

    fn observe(&mut self, images: &[String]) -> Result<Observation> {
        let vector = |name: String, values: Vec<f32>| NamedVector { name, values };
        let mut observation = Observation {
            images: Vec::new(),
            vectors: vec![
                vector("agent_pos".into(), self.state.position.map(|v| v as f32).to_vec()),
                vector("goal_pos".into(), self.state.goal.map(|v| v as f32).to_vec()),
                vector(format!("{EPISODE_VECTOR_PREFIX}{}", self.layout().name), vec![self.init_state as f32]),
            ],
        };
        for name in images {
            ensure!(name == CAMERA, "toy-world has no camera '{name}' (it has: {CAMERA})");
            observation.images.push(self.render());
        }
        Ok(observation)
    }

    fn instruction(&self) -> Result<String> {
        Ok(self.layout().instruction.into())
    }

    fn fork(&self) -> Result<Box<dyn WorldModel>> {
        Ok(Box::new(ToyWorld { step_size: self.config.step_size, ..self.clone() }))
    }

    fn export_state(&self) -> Result<PortableState> {
        let mut state = PortableState::default();
        state.set("position", self.state.position.to_vec());
        state.set("goal", self.state.goal.to_vec());
        state.set("steps", vec![self.state.steps as f64]);
        state.set("task", vec![self.state.task as f64]);
        Ok(state)
    }

    fn import_state(&mut self, state: &PortableState) -> Result<()> {
        let pair = |name: &str| -> Result<[f64; 2]> { Ok(state.expect(name, 2)?.try_into().expect("checked length")) };
        let task = state.expect("task", 1)?[0] as u32;
        ensure!(task == self.state.task, "a state of task {task} given to a world reset to task {}", self.state.task);
        self.state = State {
            task,
            position: pair("position")?,
            goal: pair("goal")?,
            steps: state.expect("steps", 1)?[0] as u32,
        };
        Ok(())
    }

    fn perturb(&mut self, perturbation: &Perturbation, seed: u64) -> Result<()> {
        let mut rng = Rng::new(seed);
        for p in &mut self.state.position {
            *p += perturbation.qpos * rng.normal();
        }
        self.step_size *= rng.factor(perturbation.friction);
        Ok(())
    }
}

fn create(context: &PluginContext) -> Result<ToyWorld> {
    ToyWorld::new(parse_plugin_config(&context.config_toml)?)
}

export_plugin!(WorldModel, create);

#[cfg(test)]
mod tests {
    use super::*;

    fn world(extra: &str) -> ToyWorld {
        ToyWorld::new(parse_plugin_config(extra).unwrap()).unwrap()
    }

    #[test]
    fn walls_block_and_are_slid_along() {
        let mut w = world("tasks = [\"wall\"]");
        w.state.position = [0.43, 0.3];
        w.step(&[1.0, 1.0]).unwrap();
        // x is blocked by the wall at 0.45; y still moves.
        assert_eq!(w.state.position[0], 0.43);
        assert!((w.state.position[1] - 0.33).abs() < 1e-12);
    }

    #[test]
    fn save_restore_replays_exactly_and_resets_are_deterministic() {
        let mut w = world("");
        w.reset_to(1, 3).unwrap();
        let saved = w.save_state().unwrap();
        let actions = [0.3f32, -0.2, 0.9, 0.1, -0.4, 0.8];
        w.step(&actions).unwrap();
        let after = w.state;
        w.restore_state(&saved).unwrap();
        w.step(&actions).unwrap();
        assert_eq!(w.state, after);
        let mut other = world("");
        other.reset_to(1, 3).unwrap();
        assert_eq!(other.save_state().unwrap(), saved);
    }

    #[test]
    fn pit_fails_goal_succeeds_fault_reports() {
        let mut w = world("tasks = [\"pit\"]");
        w.state.position = [0.29, 0.5];
        let outcome = w.step(&[1.0, 0.0, 1.0, 0.0]).unwrap();
        assert!(outcome.terminal && !outcome.success && outcome.steps_executed == 1);
        assert_eq!(outcome.failure.unwrap(), "fell into a pit");

        w.state.position = [w.state.goal[0] - 0.06, w.state.goal[1]];
        let outcome = w.step(&[1.0, 0.0, 1.0, 0.0]).unwrap();
        assert!(outcome.success && outcome.reward == 1.0 && outcome.steps_executed == 1);

        let mut w = world("unstable_at_step = 2");
        let outcome = w.step(&[0.0; 8]).unwrap();
        assert_eq!(outcome.steps_executed, 2);
        assert!(outcome.failure.unwrap().contains("unstable"));
    }

    #[test]
    fn an_injected_panic_strikes_only_its_episode_and_step() {
        let mut w = world("panic_at_step = { task = \"pit\", init_state = 2, at = 3 }");
        w.reset(1, 1).unwrap();
        w.step(&[0.0; 10]).unwrap();
        w.reset(0, 2).unwrap();
        w.step(&[0.0; 10]).unwrap();
        w.reset(1, 2).unwrap();
        w.step(&[0.0; 6]).unwrap();
        let panic = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| w.step(&[0.0; 2]))).unwrap_err();
        let message = vlaps_plugin_api::abi::panic_message(&*panic);
        assert_eq!(message, "injected panic at step 3 of task pit initial state 2");
    }

    #[test]
    fn renders_only_known_cameras_and_lists_them() {
        let mut w = world("image_size = 16");
        let obs = w.observe(&["top".into()]).unwrap();
        assert_eq!(obs.images[0].pixels.len(), 16 * 16 * 3);
        assert_eq!(obs.vector("agent_pos").unwrap().len(), 2);
        assert_eq!(obs.vector("episode:corridor").unwrap(), &[0.0]);
        let err = w.observe(&["wrist".into()]).unwrap_err().to_string();
        assert!(err.contains("no camera 'wrist'"));
        assert_eq!(w.info().unwrap().cameras, vec![CameraInfo { name: "top".into(), height: 16, width: 16 }]);
    }

    #[test]
    fn bad_config_is_reported() {
        let err = ToyWorld::new(parse_plugin_config("tasks = [\"maze\"]").unwrap()).unwrap_err().to_string();
        assert!(err.contains("unknown task 'maze'"), "{err}");
        let err = parse_plugin_config::<Config>("step = 1").unwrap_err().to_string();
        assert!(err.contains("unknown field `step`"), "{err}");
        let err = parse_plugin_config::<Config>("hang_at_step = { task = \"pit\", at = 1 }").unwrap_err().to_string();
        assert!(err.contains("missing field `init_state`"), "{err}");
    }

    /// Heads straight for the goal: the fixture VLA of the verification tests.
    struct Homing;

    impl vlaps_plugin_api::Vla for Homing {
        fn spec(&self) -> Result<vlaps_plugin_api::VlaSpec> {
            Ok(vlaps_plugin_api::VlaSpec {
                chunk_len: 2,
                action_dim: 2,
                images: Vec::new(),
                deterministic: true,
                digest: String::new(),
                value: false,
            })
        }
        fn predict(&mut self, observations: &[Observation], _: &str, _: u64) -> Result<Vec<f32>> {
            Ok(observations
                .iter()
                .flat_map(|o| {
                    let (p, g) = (o.vector("agent_pos").unwrap(), o.vector("goal_pos").unwrap());
                    let d = [(g[0] - p[0]) / 0.03, (g[1] - p[1]) / 0.03];
                    [d[0].clamp(-1.0, 1.0), d[1].clamp(-1.0, 1.0)].repeat(2)
                })
                .collect())
        }
    }

    /// One decision on the corridor's initial state 0 under `verify`.
    fn verified_search(verify: Option<vlaps_search::VerifySettings>) -> vlaps_search::Decision {
        use vlaps_search::{
            search, ChunkLibrary, DecisionBudget, Normalization, Policy, SearchParts, SearchSettings, Worlds,
        };
        let mut w = world("tasks = [\"corridor\"]");
        w.reset(0, 0).unwrap();
        let root = w.save_state().unwrap();
        let directions: Vec<f32> = [[1.0, 0.0], [1.0, 0.5], [1.0, -0.5], [0.5, 1.0], [0.5, -1.0], [-1.0, 0.0]]
            .iter()
            .flat_map(|d| d.repeat(2))
            .collect();
        let shape = vlaps_plugin_api::ChunkShape { chunk_len: 2, action_dim: 2 };
        let library = ChunkLibrary::new(shape, directions, Normalization::Identity, "test".into()).unwrap();
        let mut vla = Homing;
        let mut copy = w.clone();
        let mut worlds = Worlds::new(vec![&mut copy], Vec::new()).unwrap();
        let mut policy = Policy::new(&mut vla, false).unwrap();
        let settings = SearchSettings {
            iterations: 30,
            candidates: 3,
            max_depth: 10,
            max_rollout_steps: 60,
            steps_per_edge: 2,
            verify,
            ..SearchSettings::default()
        };
        let parts = SearchParts {
            worlds: &mut worlds,
            policy: &mut policy,
            distance: &vlaps_search::testing::L2,
            selection: &vlaps_search::testing::Puct,
            library: &library,
        };
        search(parts, &settings, root, None, &mut Rng::new(5), DecisionBudget::default(), false).unwrap()
    }

    fn verify(copies: u32, min_successes: u32, qpos: f64) -> Option<vlaps_search::VerifySettings> {
        Some(vlaps_search::VerifySettings {
            copies,
            min_successes,
            perturbation: Perturbation { qpos, ..Perturbation::default() },
        })
    }

    #[test]
    fn verify_accepts_a_plan_only_if_enough_perturbed_copies_succeed() {
        let plain = verified_search(None);
        assert!(plain.solved && plain.stats.plans_verified == 0);
        // Unperturbed copies replay the plan exactly: the first plan found is accepted.
        let exact = verified_search(verify(4, 4, 0.0));
        assert_eq!((exact.solved, exact.stats.plans_verified, exact.stats.plans_refused), (true, 1, 0));
        assert_eq!(exact.actions, plain.actions);
        assert_eq!(exact.stats.verify_steps, 4 * (exact.actions.len() / 2) as u64, "each copy replays the whole plan");
        // Jitter of 0.2 puts copies in the corridor's pits or off the goal: all four never hold...
        let strict = verified_search(verify(4, 4, 0.2));
        assert!(!strict.solved && strict.stats.plans_verified >= 1, "{:?}", strict.stats);
        assert_eq!(strict.stats.plans_refused, strict.stats.plans_verified);
        // ...while asking for none of them accepts the first plan again.
        let lax = verified_search(verify(4, 0, 0.2));
        assert_eq!((lax.solved, lax.stats.plans_refused), (true, 0));
    }

    #[test]
    fn perturbations_move_the_point_and_scale_the_step_and_forks_are_unperturbed() {
        let mut w = world("");
        let before = w.state.position;
        w.perturb(&Perturbation { qpos: 0.01, friction: 0.5, ..Perturbation::default() }, 3).unwrap();
        assert_ne!(w.state.position, before);
        assert!(w.step_size != w.config.step_size && (w.step_size / w.config.step_size - 1.0).abs() <= 0.5);
        let mut again = world("");
        again.perturb(&Perturbation { qpos: 0.01, friction: 0.5, ..Perturbation::default() }, 3).unwrap();
        assert_eq!((again.state.position, again.step_size), (w.state.position, w.step_size), "seeded");
        let mut fork = w.fork().unwrap();
        fork.step(&[1.0, 0.0]).unwrap();
        let moved = fork.export_state().unwrap().get("position").unwrap()[0] - w.state.position[0];
        assert!((moved - w.config.step_size).abs() < 1e-12);
        // The portable state carries an episode from one toy world to another.
        let mut other = world("");
        other.import_state(&w.export_state().unwrap()).unwrap();
        assert_eq!(other.state, w.state);
    }
}
