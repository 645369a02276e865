//! What crosses the library boundary: `abi_stable` mirrors of the plain types,
//! the `#[sabi_trait]` traits, the versioned root module, and the glue that
//! [`crate::export_plugin!`] puts between them and a plugin's plain traits.
//!
//! Plugin authors never use this module; the host does, to load plugins.

use std::panic::{catch_unwind, AssertUnwindSafe};

pub use abi_stable;
use abi_stable::{
    declare_root_module_statics,
    library::RootModule,
    package_version_strings,
    prefix_type::PrefixTypeTrait,
    sabi_trait,
    sabi_trait::TD_Opaque,
    sabi_types::VersionStrings,
    std_types::{RBox, ROption, RResult, RSlice, RStr, RString, RVec},
    StableAbi,
};

use crate::types::*;
use crate::{ChunkDistance, SelectionRule, Vla, WorldModel};

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiContext {
    pub config_toml: RString,
    pub base_dir: RString,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiWorldInfo {
    pub action_dim: u32,
    pub tasks: RVec<AbiTaskInfo>,
    pub cameras: RVec<AbiCameraInfo>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiCameraInfo {
    pub name: RString,
    pub height: u32,
    pub width: u32,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiTaskInfo {
    pub name: RString,
    pub instruction: RString,
    pub num_init_states: u32,
    pub defaults: AbiEpisodeDefaults,
    pub digest: RString,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiEpisodeDefaults {
    pub max_steps: ROption<u32>,
    pub wait_steps: ROption<u32>,
    pub wait_action: ROption<RVec<f32>>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiStepOutcome {
    pub reward: f64,
    pub success: bool,
    pub terminal: bool,
    pub steps_executed: u32,
    pub failure: ROption<RString>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiImage {
    pub name: RString,
    pub height: u32,
    pub width: u32,
    pub pixels: RVec<u8>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiNamedVector {
    pub name: RString,
    pub values: RVec<f32>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiObservation {
    pub images: RVec<AbiImage>,
    pub vectors: RVec<AbiNamedVector>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiVlaSpec {
    pub chunk_len: u32,
    pub action_dim: u32,
    pub images: RVec<RString>,
    pub deterministic: bool,
    pub digest: RString,
    pub value: bool,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiCounter {
    pub name: RString,
    pub value: u64,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiStateField {
    pub name: RString,
    pub values: RVec<f64>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone)]
pub struct AbiPortableState {
    pub fields: RVec<AbiStateField>,
}

#[repr(C)]
#[derive(StableAbi, Debug, Clone, Copy)]
pub struct AbiPerturbation {
    pub qpos: f64,
    pub qvel: f64,
    pub friction: f64,
    pub mass: f64,
    pub damping: f64,
}

impl From<&PortableState> for AbiPortableState {
    fn from(s: &PortableState) -> Self {
        let field = |f: &StateField| AbiStateField { name: f.name.as_str().into(), values: f.values.as_slice().into() };
        AbiPortableState { fields: s.fields.iter().map(field).collect() }
    }
}

impl From<&AbiPortableState> for PortableState {
    fn from(s: &AbiPortableState) -> Self {
        let field = |f: &AbiStateField| StateField { name: f.name.to_string(), values: f.values.to_vec() };
        PortableState { fields: s.fields.iter().map(field).collect() }
    }
}

impl From<&Perturbation> for AbiPerturbation {
    fn from(p: &Perturbation) -> Self {
        AbiPerturbation { qpos: p.qpos, qvel: p.qvel, friction: p.friction, mass: p.mass, damping: p.damping }
    }
}

impl From<AbiPerturbation> for Perturbation {
    fn from(p: AbiPerturbation) -> Self {
        Perturbation { qpos: p.qpos, qvel: p.qvel, friction: p.friction, mass: p.mass, damping: p.damping }
    }
}

fn strings(values: &[String]) -> RVec<RString> {
    values.iter().map(|s| RString::from(s.as_str())).collect()
}

fn plain_strings(values: &[RString]) -> Vec<String> {
    values.iter().map(|s| s.to_string()).collect()
}

impl From<&PluginContext> for AbiContext {
    fn from(c: &PluginContext) -> Self {
        AbiContext { config_toml: c.config_toml.as_str().into(), base_dir: c.base_dir.display().to_string().into() }
    }
}

impl From<&AbiContext> for PluginContext {
    fn from(c: &AbiContext) -> Self {
        PluginContext { config_toml: c.config_toml.to_string(), base_dir: c.base_dir.as_str().into() }
    }
}

impl From<WorldInfo> for AbiWorldInfo {
    fn from(w: WorldInfo) -> Self {
        AbiWorldInfo {
            action_dim: w.action_dim,
            tasks: w.tasks.into_iter().map(Into::into).collect(),
            cameras: w
                .cameras
                .into_iter()
                .map(|c| AbiCameraInfo { name: c.name.into(), height: c.height, width: c.width })
                .collect(),
        }
    }
}

impl From<AbiWorldInfo> for WorldInfo {
    fn from(w: AbiWorldInfo) -> Self {
        WorldInfo {
            action_dim: w.action_dim,
            tasks: w.tasks.into_iter().map(Into::into).collect(),
            cameras: w
                .cameras
                .into_iter()
                .map(|c| CameraInfo { name: c.name.into(), height: c.height, width: c.width })
                .collect(),
        }
    }
}

impl From<TaskInfo> for AbiTaskInfo {
    fn from(t: TaskInfo) -> Self {
        AbiTaskInfo {
            name: t.name.into(),
            instruction: t.instruction.into(),
            num_init_states: t.num_init_states,
            defaults: AbiEpisodeDefaults {
                max_steps: t.defaults.max_steps.into(),
                wait_steps: t.defaults.wait_steps.into(),
                wait_action: t.defaults.wait_action.map(RVec::from).into(),
            },
            digest: t.digest.into(),
        }
    }
}

impl From<AbiTaskInfo> for TaskInfo {
    fn from(t: AbiTaskInfo) -> Self {
        TaskInfo {
            name: t.name.into(),
            instruction: t.instruction.into(),
            num_init_states: t.num_init_states,
            defaults: EpisodeDefaults {
                max_steps: t.defaults.max_steps.into(),
                wait_steps: t.defaults.wait_steps.into(),
                wait_action: t.defaults.wait_action.into_option().map(RVec::into_vec),
            },
            digest: t.digest.into(),
        }
    }
}

impl From<StepOutcome> for AbiStepOutcome {
    fn from(s: StepOutcome) -> Self {
        AbiStepOutcome {
            reward: s.reward,
            success: s.success,
            terminal: s.terminal,
            steps_executed: s.steps_executed,
            failure: s.failure.map(RString::from).into(),
        }
    }
}

impl From<AbiStepOutcome> for StepOutcome {
    fn from(s: AbiStepOutcome) -> Self {
        StepOutcome {
            reward: s.reward,
            success: s.success,
            terminal: s.terminal,
            steps_executed: s.steps_executed,
            failure: s.failure.into_option().map(Into::into),
        }
    }
}

impl From<&Observation> for AbiObservation {
    fn from(o: &Observation) -> Self {
        AbiObservation {
            images: o
                .images
                .iter()
                .map(|i| AbiImage {
                    name: i.name.as_str().into(),
                    height: i.height,
                    width: i.width,
                    pixels: i.pixels.as_slice().into(),
                })
                .collect(),
            vectors: o
                .vectors
                .iter()
                .map(|v| AbiNamedVector { name: v.name.as_str().into(), values: v.values.as_slice().into() })
                .collect(),
        }
    }
}

impl From<&AbiObservation> for Observation {
    fn from(o: &AbiObservation) -> Self {
        Observation {
            images: o
                .images
                .iter()
                .map(|i| Image {
                    name: i.name.to_string(),
                    height: i.height,
                    width: i.width,
                    pixels: i.pixels.to_vec(),
                })
                .collect(),
            vectors: o
                .vectors
                .iter()
                .map(|v| NamedVector { name: v.name.to_string(), values: v.values.to_vec() })
                .collect(),
        }
    }
}

impl From<VlaSpec> for AbiVlaSpec {
    fn from(s: VlaSpec) -> Self {
        AbiVlaSpec {
            chunk_len: s.chunk_len,
            action_dim: s.action_dim,
            images: strings(&s.images),
            deterministic: s.deterministic,
            digest: s.digest.into(),
            value: s.value,
        }
    }
}

impl From<AbiVlaSpec> for VlaSpec {
    fn from(s: AbiVlaSpec) -> Self {
        VlaSpec {
            chunk_len: s.chunk_len,
            action_dim: s.action_dim,
            images: plain_strings(&s.images),
            deterministic: s.deterministic,
            digest: s.digest.into(),
            value: s.value,
        }
    }
}

#[sabi_trait]
pub trait AbiWorldModel: Send {
    fn info(&self) -> RResult<AbiWorldInfo, RString>;
    fn reset(&mut self, task: u32, init_state: u32) -> RResult<(), RString>;
    fn save_state(&self) -> RResult<RVec<u8>, RString>;
    fn restore_state(&mut self, state: RSlice<'_, u8>) -> RResult<(), RString>;
    fn step(&mut self, actions: RSlice<'_, f32>) -> RResult<AbiStepOutcome, RString>;
    fn observe(&mut self, images: RSlice<'_, RString>) -> RResult<AbiObservation, RString>;
    fn instruction(&self) -> RResult<RString, RString>;
    fn fork(&self) -> RResult<AbiWorldModelBox, RString>;
    fn export_state(&self) -> RResult<AbiPortableState, RString>;
    fn import_state(&mut self, state: &AbiPortableState) -> RResult<(), RString>;
    #[sabi(last_prefix_field)]
    fn perturb(&mut self, perturbation: AbiPerturbation, seed: u64) -> RResult<(), RString>;
}

#[sabi_trait]
pub trait AbiVla: Send {
    fn spec(&self) -> RResult<AbiVlaSpec, RString>;
    fn counters(&self) -> RResult<RVec<AbiCounter>, RString>;
    fn predict(
        &mut self,
        observations: RSlice<'_, AbiObservation>,
        instruction: RStr<'_>,
        seed: u64,
    ) -> RResult<RVec<f32>, RString>;
    #[sabi(last_prefix_field)]
    fn values(
        &mut self,
        observations: RSlice<'_, AbiObservation>,
        instruction: RStr<'_>,
    ) -> RResult<RVec<f32>, RString>;
}

#[sabi_trait]
pub trait AbiChunkDistance: Send + Sync {
    #[sabi(last_prefix_field)]
    fn distances(
        &self,
        query: RSlice<'_, f32>,
        chunks: RSlice<'_, f32>,
        shape: ChunkShape,
    ) -> RResult<RVec<f64>, RString>;
}

#[sabi_trait]
pub trait AbiSelectionRule: Send + Sync {
    #[sabi(last_prefix_field)]
    fn select(&self, children: RSlice<'_, ChildStats>, parent_visits: u32) -> RResult<u32, RString>;
}

pub type AbiWorldModelBox = AbiWorldModel_TO<'static, RBox<()>>;
pub type AbiVlaBox = AbiVla_TO<'static, RBox<()>>;
pub type AbiChunkDistanceBox = AbiChunkDistance_TO<'static, RBox<()>>;
pub type AbiSelectionRuleBox = AbiSelectionRule_TO<'static, RBox<()>>;

/// What a plugin's `create` returns: one instance of its kind.
#[repr(u8)]
#[derive(StableAbi)]
pub enum PluginInstance {
    WorldModel(AbiWorldModelBox),
    Vla(AbiVlaBox),
    ChunkDistance(AbiChunkDistanceBox),
    SelectionRule(AbiSelectionRuleBox),
}

impl PluginInstance {
    pub fn kind(&self) -> PluginKind {
        match self {
            PluginInstance::WorldModel(_) => PluginKind::WorldModel,
            PluginInstance::Vla(_) => PluginKind::Vla,
            PluginInstance::ChunkDistance(_) => PluginKind::ChunkDistance,
            PluginInstance::SelectionRule(_) => PluginKind::SelectionRule,
        }
    }

    pub fn world_model<T: WorldModel + 'static>(world: T) -> Self {
        PluginInstance::WorldModel(AbiWorldModel_TO::from_value(Guarded(world), TD_Opaque))
    }

    pub fn vla<T: Vla + 'static>(vla: T) -> Self {
        PluginInstance::Vla(AbiVla_TO::from_value(Guarded(vla), TD_Opaque))
    }

    pub fn distance<T: ChunkDistance + 'static>(distance: T) -> Self {
        PluginInstance::ChunkDistance(AbiChunkDistance_TO::from_value(Guarded(distance), TD_Opaque))
    }

    pub fn selection<T: SelectionRule + 'static>(rule: T) -> Self {
        PluginInstance::SelectionRule(AbiSelectionRule_TO::from_value(Guarded(rule), TD_Opaque))
    }
}

/// The root module every plugin exports (through [`crate::export_plugin!`]).
#[repr(C)]
#[derive(StableAbi)]
#[sabi(kind(Prefix(prefix_ref = VlapsPluginRef)))]
#[sabi(missing_field(panic))]
pub struct VlapsPlugin {
    /// What the library makes, one plugin per kind; the host checks the one a
    /// config section needs before calling `create`.
    pub kinds: RSlice<'static, PluginKind>,
    /// The library's crate name and version, recorded with every result.
    pub name: RStr<'static>,
    pub version: RStr<'static>,
    /// Builds an instance of a kind from the plugin's own config table.
    #[sabi(last_prefix_field)]
    pub create: extern "C" fn(PluginKind, &AbiContext) -> RResult<PluginInstance, RString>,
}

impl RootModule for VlapsPluginRef {
    declare_root_module_statics! {VlapsPluginRef}
    const BASE_NAME: &'static str = "vlaps_plugin";
    const NAME: &'static str = "vlaps-plugin-api";
    const VERSION_STRINGS: VersionStrings = package_version_strings!();
}

/// The root module of a plugin library; what `export_plugin!` returns.
pub fn root_module(
    kinds: &'static [PluginKind],
    name: &'static str,
    version: &'static str,
    create: extern "C" fn(PluginKind, &AbiContext) -> RResult<PluginInstance, RString>,
) -> VlapsPluginRef {
    VlapsPlugin {
        kinds: RSlice::from_slice(kinds),
        name: RStr::from_str(name),
        version: RStr::from_str(version),
        create,
    }
    .leak_into_prefix()
}

/// `create`'s answer for a kind the library does not make (the host asks
/// only for kinds the root module lists).
pub fn not_made_here(kind: PluginKind) -> RResult<PluginInstance, RString> {
    RResult::RErr(RString::from(format!("this library makes no {} plugin", kind.describe())))
}

/// `export_plugin!`'s wrappers, one per kind and named after it.
#[allow(non_snake_case)]
pub mod wrap {
    use super::PluginInstance;

    pub fn WorldModel<T: crate::WorldModel + 'static>(world: T) -> PluginInstance {
        PluginInstance::world_model(world)
    }

    pub fn Vla<T: crate::Vla + 'static>(vla: T) -> PluginInstance {
        PluginInstance::vla(vla)
    }

    pub fn ChunkDistance<T: crate::ChunkDistance + 'static>(distance: T) -> PluginInstance {
        PluginInstance::distance(distance)
    }

    pub fn SelectionRule<T: crate::SelectionRule + 'static>(rule: T) -> PluginInstance {
        PluginInstance::selection(rule)
    }
}

/// Runs a plugin's `create`, turning an error or a panic into an error for the host.
pub fn create_guarded(
    context: &AbiContext,
    create: impl FnOnce(&PluginContext) -> crate::Result<PluginInstance>,
) -> RResult<PluginInstance, RString> {
    guard(|| create(&PluginContext::from(context)))
}

/// The text of a caught panic.
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

/// Runs one plugin method: its error (with anyhow's context chain) or its panic
/// becomes an `RErr`, so nothing unwinds across the boundary.
fn guard<T>(call: impl FnOnce() -> crate::Result<T>) -> RResult<T, RString> {
    match catch_unwind(AssertUnwindSafe(call)) {
        Ok(Ok(value)) => RResult::ROk(value),
        Ok(Err(error)) => RResult::RErr(format!("{error:#}").into()),
        Err(payload) => RResult::RErr(format!("panicked: {}", panic_message(&*payload)).into()),
    }
}

/// A plugin's plain-trait object behind the ABI traits.
struct Guarded<T>(T);

impl<T: WorldModel + 'static> AbiWorldModel for Guarded<T> {
    fn info(&self) -> RResult<AbiWorldInfo, RString> {
        guard(|| self.0.info().map(Into::into))
    }
    fn reset(&mut self, task: u32, init_state: u32) -> RResult<(), RString> {
        guard(|| self.0.reset(task, init_state))
    }
    fn save_state(&self) -> RResult<RVec<u8>, RString> {
        guard(|| self.0.save_state().map(Into::into))
    }
    fn restore_state(&mut self, state: RSlice<'_, u8>) -> RResult<(), RString> {
        guard(|| self.0.restore_state(state.as_slice()))
    }
    fn step(&mut self, actions: RSlice<'_, f32>) -> RResult<AbiStepOutcome, RString> {
        guard(|| self.0.step(actions.as_slice()).map(Into::into))
    }
    fn observe(&mut self, images: RSlice<'_, RString>) -> RResult<AbiObservation, RString> {
        guard(|| self.0.observe(&plain_strings(images.as_slice())).map(|o| AbiObservation::from(&o)))
    }
    fn instruction(&self) -> RResult<RString, RString> {
        guard(|| self.0.instruction().map(Into::into))
    }
    fn fork(&self) -> RResult<AbiWorldModelBox, RString> {
        guard(|| self.0.fork().map(|copy| AbiWorldModel_TO::from_value(Guarded(copy), TD_Opaque)))
    }
    fn export_state(&self) -> RResult<AbiPortableState, RString> {
        guard(|| self.0.export_state().map(|s| AbiPortableState::from(&s)))
    }
    fn import_state(&mut self, state: &AbiPortableState) -> RResult<(), RString> {
        guard(|| self.0.import_state(&state.into()))
    }
    fn perturb(&mut self, perturbation: AbiPerturbation, seed: u64) -> RResult<(), RString> {
        guard(|| self.0.perturb(&perturbation.into(), seed))
    }
}

impl<T: Vla + 'static> AbiVla for Guarded<T> {
    fn spec(&self) -> RResult<AbiVlaSpec, RString> {
        guard(|| self.0.spec().map(Into::into))
    }
    fn counters(&self) -> RResult<RVec<AbiCounter>, RString> {
        guard(|| {
            Ok(self.0.counters()?.into_iter().map(|c| AbiCounter { name: c.name.into(), value: c.value }).collect())
        })
    }
    fn predict(
        &mut self,
        observations: RSlice<'_, AbiObservation>,
        instruction: RStr<'_>,
        seed: u64,
    ) -> RResult<RVec<f32>, RString> {
        guard(|| {
            let observations: Vec<Observation> = observations.iter().map(Observation::from).collect();
            self.0.predict(&observations, instruction.as_str(), seed).map(Into::into)
        })
    }
    fn values(
        &mut self,
        observations: RSlice<'_, AbiObservation>,
        instruction: RStr<'_>,
    ) -> RResult<RVec<f32>, RString> {
        guard(|| {
            let observations: Vec<Observation> = observations.iter().map(Observation::from).collect();
            self.0.values(&observations, instruction.as_str()).map(Into::into)
        })
    }
}

impl<T: ChunkDistance + 'static> AbiChunkDistance for Guarded<T> {
    fn distances(
        &self,
        query: RSlice<'_, f32>,
        chunks: RSlice<'_, f32>,
        shape: ChunkShape,
    ) -> RResult<RVec<f64>, RString> {
        guard(|| self.0.distances(query.as_slice(), chunks.as_slice(), shape).map(Into::into))
    }
}

impl<T: SelectionRule + 'static> AbiSelectionRule for Guarded<T> {
    fn select(&self, children: RSlice<'_, ChildStats>, parent_visits: u32) -> RResult<u32, RString> {
        guard(|| self.0.select(children.as_slice(), parent_visits).map(|i| i as u32))
    }
}

/// A [`Counter`] from its ABI mirror.
pub fn plain_counters(counters: RVec<AbiCounter>) -> Vec<Counter> {
    counters.into_iter().map(|c| Counter { name: c.name.into(), value: c.value }).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{bail, Result};

    /// Panics in every method but `info`, which returns an error.
    struct Faulty;

    impl WorldModel for Faulty {
        fn info(&self) -> Result<WorldInfo> {
            bail!("no info today")
        }
        fn reset(&mut self, _: u32, _: u32) -> Result<()> {
            panic!("reset broke")
        }
        fn save_state(&self) -> Result<Vec<u8>> {
            panic!("save_state broke")
        }
        fn restore_state(&mut self, _: &[u8]) -> Result<()> {
            panic!("restore_state broke")
        }
        fn step(&mut self, _: &[f32]) -> Result<StepOutcome> {
            panic!("step broke at {}", 7)
        }
        fn observe(&mut self, _: &[String]) -> Result<Observation> {
            panic!("observe broke")
        }
        fn instruction(&self) -> Result<String> {
            panic!("instruction broke")
        }
        fn fork(&self) -> Result<Box<dyn WorldModel>> {
            panic!("fork broke")
        }
    }

    impl Vla for Faulty {
        fn spec(&self) -> Result<VlaSpec> {
            panic!("spec broke")
        }
        fn counters(&self) -> Result<Vec<Counter>> {
            panic!("counters broke")
        }
        fn predict(&mut self, _: &[Observation], _: &str, _: u64) -> Result<Vec<f32>> {
            panic!("predict broke")
        }
    }

    impl ChunkDistance for Faulty {
        fn distances(&self, _: &[f32], _: &[f32], _: ChunkShape) -> Result<Vec<f64>> {
            panic!("distances broke")
        }
    }

    impl SelectionRule for Faulty {
        fn select(&self, _: &[ChildStats], _: u32) -> Result<usize> {
            panic!("select broke")
        }
    }

    fn err<T>(result: RResult<T, RString>) -> String {
        match result {
            RResult::ROk(_) => panic!("expected an error"),
            RResult::RErr(e) => e.into_string(),
        }
    }

    #[test]
    fn every_method_turns_a_panic_into_an_error() {
        let PluginInstance::WorldModel(mut world) = PluginInstance::world_model(Faulty) else { unreachable!() };
        assert_eq!(err(world.info()), "no info today");
        assert_eq!(err(world.reset(0, 0)), "panicked: reset broke");
        assert_eq!(err(world.save_state()), "panicked: save_state broke");
        assert_eq!(err(world.restore_state(RSlice::from_slice(&[1]))), "panicked: restore_state broke");
        assert_eq!(err(world.step(RSlice::from_slice(&[0.0]))), "panicked: step broke at 7");
        assert_eq!(err(world.observe(RSlice::from_slice(&[]))), "panicked: observe broke");
        assert_eq!(err(world.instruction()), "panicked: instruction broke");
        assert_eq!(err(world.fork()), "panicked: fork broke");

        let PluginInstance::Vla(mut vla) = PluginInstance::vla(Faulty) else { unreachable!() };
        assert_eq!(err(vla.spec()), "panicked: spec broke");
        assert_eq!(err(vla.counters()), "panicked: counters broke");
        assert_eq!(err(vla.predict(RSlice::from_slice(&[]), RStr::from_str(""), 0)), "panicked: predict broke");

        let PluginInstance::ChunkDistance(distance) = PluginInstance::distance(Faulty) else { unreachable!() };
        let shape = ChunkShape { chunk_len: 1, action_dim: 1 };
        assert_eq!(
            err(distance.distances(RSlice::from_slice(&[]), RSlice::from_slice(&[]), shape)),
            "panicked: distances broke"
        );

        let PluginInstance::SelectionRule(selection) = PluginInstance::selection(Faulty) else { unreachable!() };
        assert_eq!(err(selection.select(RSlice::from_slice(&[]), 0)), "panicked: select broke");
    }

    #[test]
    fn create_reports_errors_with_their_context_and_panics() {
        use crate::Context;
        let context = AbiContext::from(&PluginContext { config_toml: "x = 1".into(), base_dir: "/tmp".into() });
        let failed = create_guarded(&context, |c| {
            assert_eq!((c.config_toml.as_str(), c.base_dir.to_str().unwrap()), ("x = 1", "/tmp"));
            Err(anyhow::anyhow!("no such file")).context("reading model.pt")
        });
        assert_eq!(err(failed), "reading model.pt: no such file");
        assert_eq!(err(create_guarded(&context, |_| panic!("oops"))), "panicked: oops");
    }

    #[test]
    fn export_plugin_uses_abi_stables_symbol_name() {
        assert_eq!(abi_stable::library::ROOT_MODULE_LOADER_NAME, "_1as_0lib_1header_0root_bmodule_bloader");
    }

    #[test]
    fn observations_survive_the_round_trip() {
        let observation = Observation {
            images: vec![Image { name: "top".into(), height: 1, width: 2, pixels: vec![1, 2, 3, 4, 5, 6] }],
            vectors: vec![NamedVector { name: "eef_pos".into(), values: vec![0.5, -1.0, 2.0] }],
        };
        assert_eq!(Observation::from(&AbiObservation::from(&observation)), observation);
        let info = WorldInfo {
            action_dim: 7,
            tasks: vec![TaskInfo {
                name: "t".into(),
                instruction: "do".into(),
                num_init_states: 3,
                defaults: EpisodeDefaults { max_steps: Some(5), wait_steps: None, wait_action: Some(vec![0.0; 7]) },
                digest: "d".into(),
            }],
            cameras: vec![CameraInfo { name: "agentview".into(), height: 128, width: 96 }],
        };
        assert_eq!(WorldInfo::from(AbiWorldInfo::from(info.clone())), info);
    }
}
