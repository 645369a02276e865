//! What a plugin author runs from `cargo test` (and `vlaps-host check --probe`
//! runs on loaded plugins): a probe of the contract the search relies on.
//!
//! [`probe_world`] resets a world, steps it with seeded random actions, and
//! at every step requires that restoring the state saved before the step and
//! stepping again gives the same state, byte for byte, and the same outcome
//! and observation; that an observation after a restore is the one stepped
//! into; and that a fork steps without moving the original. [`probe_vla`]
//! asks a policy for chunks and checks their shape and finiteness, and their
//! determinism where the policy declares it. Each failure names the method
//! and the first step where it went wrong.
//!
//! [`Fault`] says where a test fixture plugin fails on purpose.
//!
//! ```ignore
//! #[test]
//! fn my_world_keeps_the_contract() {
//!     let mut world = MyWorld::new(config).unwrap();
//!     vlaps_plugin_test_support::probe_world(&mut world, &Probe::default()).unwrap();
//! }
//! ```

mod fault;

pub use fault::Fault;

use vlaps_plugin_api::{Observation, StepOutcome, Vla, WorldInfo, WorldModel};

/// How much to probe.
#[derive(Debug, Clone)]
pub struct Probe {
    /// Random actions stepped, one at a time (the world is reset when an episode ends).
    pub steps: u32,
    pub task: u32,
    pub init_state: u32,
    pub seed: u64,
}

impl Default for Probe {
    fn default() -> Self {
        Probe { steps: 200, task: 0, init_state: 0, seed: 0 }
    }
}

/// What a world's probe went through.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldReport {
    pub steps: u32,
    pub resets: u32,
    pub state_bytes: usize,
}

/// A broken promise: the method, the step (from 0, counted over the probe)
/// and what was seen.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    pub method: &'static str,
    pub step: Option<u32>,
    pub what: String,
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.step {
            Some(step) => write!(f, "{} broke the contract at probe step {step}: {}", self.method, self.what),
            None => write!(f, "{} broke the contract: {}", self.method, self.what),
        }
    }
}

impl std::error::Error for Violation {}

fn violation(method: &'static str, step: Option<u32>, what: impl Into<String>) -> Violation {
    Violation { method, step, what: what.into() }
}

/// A method's own error, as a violation of it.
fn call<T>(method: &'static str, step: Option<u32>, result: vlaps_plugin_api::Result<T>) -> Result<T, Violation> {
    result.map_err(|e| violation(method, step, format!("it failed: {e:#}")))
}

/// splitmix64: seeded actions without a dependency.
struct Actions(u64);

impl Actions {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        ((z >> 40) as f64 / (1u64 << 24) as f64 * 2.0 - 1.0) as f32
    }

    fn action(&mut self, dim: u32) -> Vec<f32> {
        (0..dim).map(|_| self.next()).collect()
    }
}

/// Where two byte strings first differ, for the message.
fn first_difference(a: &[u8], b: &[u8]) -> String {
    match a.iter().zip(b).position(|(x, y)| x != y) {
        Some(i) => format!("first at byte {i} of {}", a.len()),
        None => format!("{} bytes against {}", a.len(), b.len()),
    }
}

/// The first vector two observations disagree on.
fn observation_difference(a: &Observation, b: &Observation) -> Option<String> {
    for (x, y) in a.vectors.iter().zip(&b.vectors) {
        if x.name != y.name || x.values.len() != y.values.len() {
            return Some(format!("the vectors differ ('{}' against '{}')", x.name, y.name));
        }
        if let Some(i) = (0..x.values.len()).find(|&i| x.values[i].to_bits() != y.values[i].to_bits()) {
            return Some(format!("'{}'[{i}] is {} against {}", x.name, x.values[i], y.values[i]));
        }
    }
    (a.vectors.len() != b.vectors.len())
        .then(|| format!("{} vectors against {}", a.vectors.len(), b.vectors.len()))
        .or_else(|| (a.images != b.images).then(|| "the images differ".to_string()))
}

fn same_outcome(a: &StepOutcome, b: &StepOutcome) -> bool {
    a.reward.to_bits() == b.reward.to_bits()
        && a.success == b.success
        && a.terminal == b.terminal
        && a.steps_executed == b.steps_executed
        && a.failure == b.failure
}

/// Probes a world model's contract (see the crate's documentation).
pub fn probe_world(world: &mut dyn WorldModel, probe: &Probe) -> Result<WorldReport, Violation> {
    let info: WorldInfo = call("info", None, world.info())?;
    if info.action_dim == 0 {
        return Err(violation("info", None, "action_dim is 0"));
    }
    if probe.task as usize >= info.tasks.len() {
        return Err(violation(
            "info",
            None,
            format!("task {} asked for, {} tasks offered", probe.task, info.tasks.len()),
        ));
    }
    call("reset", None, world.reset(probe.task, probe.init_state))?;
    let mut actions = Actions(probe.seed);
    let mut resets = 0;
    let mut state_bytes = 0;
    for step in 0..probe.steps {
        let at = Some(step);
        let action = actions.action(info.action_dim);
        let (outcome, after) = check_restore(world, at, &action)?;
        state_bytes = after.len();
        if step % 20 == 0 {
            check_fork(world, at, &actions.action(info.action_dim), &after)?;
        }
        if outcome.terminal {
            call("reset", at, world.reset(probe.task, probe.init_state))?;
            resets += 1;
        }
    }
    Ok(WorldReport { steps: probe.steps, resets, state_bytes })
}

/// Steps once, then steps again from the restored state before it, and
/// requires the same state, outcome and observation; then restores the state
/// stepped into and requires that it saves and observes as it was. Leaves the
/// world in the state stepped into, and returns that step's outcome and state.
fn check_restore(
    world: &mut dyn WorldModel,
    at: Option<u32>,
    action: &[f32],
) -> Result<(StepOutcome, Vec<u8>), Violation> {
    let before = call("save_state", at, world.save_state())?;
    let outcome = call("step", at, world.step(action))?;
    let after = call("save_state", at, world.save_state())?;
    let seen = call("observe", at, world.observe(&[]))?;
    call("restore_state", at, world.restore_state(&before))?;
    let again = call("step", at, world.step(action))?;
    let after_again = call("save_state", at, world.save_state())?;
    if after_again != after {
        return Err(violation(
            "restore_state",
            at,
            format!(
                "stepping on from the restored state gave another state than stepping from the saved one ({}): \
                 save_state and restore_state must keep everything the next step depends on",
                first_difference(&after, &after_again)
            ),
        ));
    }
    if !same_outcome(&outcome, &again) {
        return Err(violation(
            "restore_state",
            at,
            format!("the same step from the restored state had another outcome ({outcome:?} against {again:?})"),
        ));
    }
    let seen_again = call("observe", at, world.observe(&[]))?;
    if let Some(what) = observation_difference(&seen, &seen_again) {
        return Err(violation(
            "restore_state",
            at,
            format!("the same step from the restored state observed otherwise: {what}"),
        ));
    }
    call("restore_state", at, world.restore_state(&after))?;
    let resaved = call("save_state", at, world.save_state())?;
    if resaved != after {
        return Err(violation(
            "restore_state",
            at,
            format!("save_state right after restore_state gives other bytes ({})", first_difference(&after, &resaved)),
        ));
    }
    let restored = call("observe", at, world.observe(&[]))?;
    if let Some(what) = observation_difference(&seen, &restored) {
        return Err(violation(
            "observe",
            at,
            format!("after restore_state it differs from the state stepped into: {what}"),
        ));
    }
    Ok((outcome, after))
}

/// A fork is a copy: stepping it leaves the original (in state `current`)
/// where it is.
fn check_fork(world: &mut dyn WorldModel, at: Option<u32>, action: &[f32], current: &[u8]) -> Result<(), Violation> {
    let mut copy = call("fork", at, world.fork())?;
    let stepped = call("step", at, copy.step(action));
    let unmoved = call("save_state", at, world.save_state())?;
    if unmoved != current {
        return Err(violation("fork", at, "stepping the fork moved the original"));
    }
    stepped.map(|_| ())
}

/// What a policy's probe went through.
#[derive(Debug, Clone, PartialEq)]
pub struct VlaReport {
    pub chunk_len: u32,
    pub action_dim: u32,
    pub deterministic: bool,
    /// The value it gave the observation, where it declares one.
    pub value: Option<f32>,
}

/// Probes a policy on `observation` (a world's, with the cameras the policy
/// reads): a chunk of the declared shape, finite, the same again for the same
/// observation and seed where `deterministic` is declared, and a batch of two
/// that is the chunk twice; where a value is declared, one value in [0, 1]
/// per observation, the same in a batch. `cameras` are the cameras the world renders.
pub fn probe_vla(
    vla: &mut dyn Vla,
    observation: &Observation,
    instruction: &str,
    cameras: &[String],
) -> Result<VlaReport, Violation> {
    let spec = call("spec", None, vla.spec())?;
    if let Some(missing) = spec.images.iter().find(|c| !cameras.contains(c)) {
        return Err(violation(
            "spec",
            None,
            format!(
                "the policy reads camera '{missing}', which the world does not render (it has: {})",
                cameras.join(", ")
            ),
        ));
    }
    let size = spec.chunk_len as usize * spec.action_dim as usize;
    if size == 0 {
        return Err(violation("spec", None, "an empty chunk (chunk_len or action_dim is 0)"));
    }
    let chunk = call("predict", None, vla.predict(std::slice::from_ref(observation), instruction, 7))?;
    if chunk.len() != size {
        return Err(violation(
            "predict",
            None,
            format!("{} values for one observation, {} x {} declared", chunk.len(), spec.chunk_len, spec.action_dim),
        ));
    }
    if let Some(i) = chunk.iter().position(|x| !x.is_finite()) {
        return Err(violation("predict", None, format!("value {i} of the chunk is {}", chunk[i])));
    }
    let pair = call("predict", None, vla.predict(&[observation.clone(), observation.clone()], instruction, 7))?;
    if pair.len() != 2 * size {
        return Err(violation(
            "predict",
            None,
            format!("{} values for two observations, {} expected", pair.len(), 2 * size),
        ));
    }
    if spec.deterministic {
        let again = call("predict", None, vla.predict(std::slice::from_ref(observation), instruction, 8))?;
        if again != chunk || pair[..size] != chunk[..] || pair[size..] != chunk[..] {
            return Err(violation(
                "predict",
                None,
                "declared deterministic, but the same observation gave another chunk (another seed, or in a batch)",
            ));
        }
    }
    let value = match spec.value {
        false => None,
        true => Some(probe_value(vla, observation, instruction)?),
    };
    Ok(VlaReport { chunk_len: spec.chunk_len, action_dim: spec.action_dim, deterministic: spec.deterministic, value })
}

fn probe_value(vla: &mut dyn Vla, observation: &Observation, instruction: &str) -> Result<f32, Violation> {
    let pair = call("values", None, vla.values(&[observation.clone(), observation.clone()], instruction))?;
    if pair.len() != 2 {
        return Err(violation("values", None, format!("{} values for two observations, 2 expected", pair.len())));
    }
    if let Some(v) = pair.iter().find(|v| !(0.0..=1.0).contains(*v)) {
        return Err(violation("values", None, format!("the value {v}, outside [0, 1]")));
    }
    let one = call("values", None, vla.values(std::slice::from_ref(observation), instruction))?;
    if one != [pair[0]] || pair[1] != pair[0] {
        return Err(violation(
            "values",
            None,
            format!("the same observation got values {one:?} alone and {pair:?} in a batch"),
        ));
    }
    Ok(pair[0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use vlaps_plugin_api::{NamedVector, Result, TaskInfo, VlaSpec};

    /// A point with a velocity: `restore_state` may forget the velocity.
    #[derive(Clone)]
    struct Mass {
        x: f64,
        v: f64,
        forgets_velocity: bool,
    }

    impl WorldModel for Mass {
        fn info(&self) -> Result<WorldInfo> {
            Ok(WorldInfo { action_dim: 1, tasks: vec![TaskInfo::default()], cameras: Vec::new() })
        }
        fn reset(&mut self, _: u32, _: u32) -> Result<()> {
            (self.x, self.v) = (0.0, 0.0);
            Ok(())
        }
        fn save_state(&self) -> Result<Vec<u8>> {
            Ok([self.x.to_le_bytes(), self.v.to_le_bytes()].concat())
        }
        fn restore_state(&mut self, state: &[u8]) -> Result<()> {
            self.x = f64::from_le_bytes(state[..8].try_into()?);
            self.v = if self.forgets_velocity { 0.0 } else { f64::from_le_bytes(state[8..].try_into()?) };
            Ok(())
        }
        fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
            self.v += actions[0] as f64 * 0.1;
            self.x += self.v * 0.1;
            Ok(StepOutcome { steps_executed: 1, ..StepOutcome::default() })
        }
        fn observe(&mut self, _: &[String]) -> Result<Observation> {
            Ok(Observation {
                images: Vec::new(),
                vectors: vec![NamedVector { name: "x".into(), values: vec![self.x as f32] }],
            })
        }
        fn instruction(&self) -> Result<String> {
            Ok(String::new())
        }
        fn fork(&self) -> Result<Box<dyn WorldModel>> {
            Ok(Box::new(self.clone()))
        }
    }

    #[test]
    fn an_exact_world_passes_and_a_forgotten_velocity_is_caught_at_its_first_step() {
        let mut exact = Mass { x: 0.0, v: 0.0, forgets_velocity: false };
        let report = probe_world(&mut exact, &Probe::default()).unwrap();
        assert_eq!((report.steps, report.state_bytes), (200, 16));
        // The first step gives the mass a velocity, which a restore forgets.
        let mut lossy = Mass { forgets_velocity: true, ..exact };
        let err = probe_world(&mut lossy, &Probe::default()).unwrap_err();
        assert_eq!((err.method, err.step), ("restore_state", Some(0)), "{err}");
        assert!(err.to_string().contains("save_state right after restore_state gives other bytes"), "{err}");
    }

    /// One-step chunks of x; a value of `value(x, batch size)`.
    struct Valued {
        value: fn(f32, usize) -> f32,
    }

    impl Vla for Valued {
        fn spec(&self) -> Result<VlaSpec> {
            Ok(VlaSpec { chunk_len: 1, action_dim: 1, deterministic: true, value: true, ..Default::default() })
        }
        fn predict(&mut self, observations: &[Observation], _: &str, _: u64) -> Result<Vec<f32>> {
            Ok(observations.iter().map(|o| o.vector("x").unwrap()[0]).collect())
        }
        fn values(&mut self, observations: &[Observation], _: &str) -> Result<Vec<f32>> {
            Ok(observations.iter().map(|o| (self.value)(o.vector("x").unwrap()[0], observations.len())).collect())
        }
    }

    #[test]
    fn a_declared_value_is_probed_for_its_range_and_for_batching() {
        let at =
            Observation { images: Vec::new(), vectors: vec![NamedVector { name: "x".into(), values: vec![0.25] }] };
        let probe = |value| probe_vla(&mut Valued { value }, &at, "go", &[]);
        assert_eq!(probe(|x, _| x).unwrap().value, Some(0.25));
        let err = probe(|x, _| 4.0 * x + 0.5).unwrap_err();
        assert_eq!(err.method, "values");
        assert!(err.to_string().contains("the value 1.5, outside [0, 1]"), "{err}");
        let err = probe(|x, batch| x / batch as f32).unwrap_err();
        assert!(err.to_string().contains("got values [0.25] alone and [0.125, 0.125] in a batch"), "{err}");
    }
}
