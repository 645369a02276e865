//! The interface between `vlaps-host` and its plugins.
//!
//! Everything that crosses a dynamic-library boundary is defined here with
//! `abi_stable` types, so a plugin built with another rustc still loads. The
//! host and every plugin depend on this crate; its version is the interface
//! version, checked when a plugin is loaded (`0.x` releases must match in `x`).
//!
//! A plugin crate is a `cdylib` + `rlib` that implements one of the four
//! traits and calls [`export_plugin!`]. See the README's plugin guide.
#![allow(non_local_definitions)] // raised by every `#[sabi_trait]`

pub use abi_stable;

mod config;
mod types;

pub use config::parse_plugin_config;
pub use types::*;

use abi_stable::{
    declare_root_module_statics,
    library::RootModule,
    package_version_strings,
    sabi_trait,
    sabi_types::VersionStrings,
    std_types::{RBox, RResult, RSlice, RStr, RString, RVec},
    StableAbi,
};

/// A simulator of the task: the world model VLAPS searches in.
///
/// States are opaque bytes so that the search core can keep one per tree node
/// without knowing what a world is.
#[sabi_trait]
pub trait WorldModel: Send {
    /// Action dimension and the tasks this world can be reset to.
    fn info(&self) -> WorldInfo;

    /// Resets to initial state `init_state` of task `task` (indices into `info().tasks`).
    fn reset(&mut self, task: u32, init_state: u32) -> RResult<(), RString>;

    /// Everything needed to resume from the current state, as bytes.
    fn save_state(&self) -> RResult<RVec<u8>, RString>;

    /// Restores a state produced by `save_state` of this world or one of its forks.
    fn restore_state(&mut self, state: RSlice<'_, u8>) -> RResult<(), RString>;

    /// Applies `actions` (row-major, `actions.len() / action_dim` actions) until they
    /// run out or the episode ends.
    fn step(&mut self, actions: RSlice<'_, f32>) -> RResult<StepOutcome, RString>;

    /// The observation at the current state. Only the cameras named in `images`
    /// are rendered; float vectors are always included.
    fn observe(&mut self, images: RSlice<'_, RString>) -> RResult<Observation, RString>;

    /// The language instruction of the current task.
    fn instruction(&self) -> RString;

    /// An independent copy in the same state, for another worker or for search.
    #[sabi(last_prefix_field)]
    fn fork(&self) -> RResult<WorldModelBox, RString>;
}

/// A vision-language-action policy: observations and an instruction in, chunks out.
#[sabi_trait]
pub trait Vla: Send {
    /// Chunk shape and the cameras it reads.
    fn spec(&self) -> VlaSpec;

    /// Running totals the plugin wants recorded with each episode (cache hits,
    /// forward passes); the host records their change over the episode.
    fn counters(&self) -> RVec<Counter> {
        RVec::new()
    }

    /// One chunk per observation, row-major `[batch, chunk_len, action_dim]`.
    /// `seed` makes a stochastic policy reproducible.
    #[sabi(last_prefix_field)]
    fn predict(
        &mut self,
        observations: RSlice<'_, Observation>,
        instruction: RStr<'_>,
        seed: u64,
    ) -> RResult<RVec<f32>, RString>;
}

/// A distance between action chunks.
#[sabi_trait]
pub trait ChunkDistance: Send + Sync {
    /// The distance from `query` (one chunk) to each chunk in `chunks`
    /// (row-major `[n, shape.steps, shape.action_dim]`).
    #[sabi(last_prefix_field)]
    fn distances(
        &self,
        query: RSlice<'_, f32>,
        chunks: RSlice<'_, f32>,
        shape: ChunkShape,
    ) -> RVec<f64>;
}

/// The tree policy: which expanded child to descend into.
#[sabi_trait]
pub trait SelectionRule: Send + Sync {
    /// The index into `children` to follow. `parent_visits` counts visits of the parent.
    #[sabi(last_prefix_field)]
    fn select(&self, children: RSlice<'_, ChildStats>, parent_visits: u32) -> u32;
}

pub type WorldModelBox = WorldModel_TO<'static, RBox<()>>;
pub type VlaBox = Vla_TO<'static, RBox<()>>;
pub type ChunkDistanceBox = ChunkDistance_TO<'static, RBox<()>>;
pub type SelectionRuleBox = SelectionRule_TO<'static, RBox<()>>;

/// What a plugin's `create` returns: one instance of its kind.
#[repr(u8)]
#[derive(StableAbi)]
pub enum PluginInstance {
    WorldModel(WorldModelBox),
    Vla(VlaBox),
    Distance(ChunkDistanceBox),
    Selection(SelectionRuleBox),
}

impl PluginInstance {
    pub fn kind(&self) -> PluginKind {
        match self {
            PluginInstance::WorldModel(_) => PluginKind::WorldModel,
            PluginInstance::Vla(_) => PluginKind::Vla,
            PluginInstance::Distance(_) => PluginKind::Distance,
            PluginInstance::Selection(_) => PluginKind::Selection,
        }
    }
}

/// The root module every plugin exports (through [`export_plugin!`]).
#[repr(C)]
#[derive(StableAbi)]
#[sabi(kind(Prefix(prefix_ref = VlapsPluginRef)))]
#[sabi(missing_field(panic))]
pub struct VlapsPlugin {
    /// What the plugin makes; the host checks it before calling `create`.
    pub kind: PluginKind,
    /// The plugin's crate name and version, recorded with every result.
    pub name: RStr<'static>,
    pub version: RStr<'static>,
    /// Builds an instance from the plugin's own config table.
    #[sabi(last_prefix_field)]
    pub create: extern "C" fn(&PluginContext) -> RResult<PluginInstance, RString>,
}

impl RootModule for VlapsPluginRef {
    declare_root_module_statics! {VlapsPluginRef}
    const BASE_NAME: &'static str = "vlaps_plugin";
    const NAME: &'static str = "vlaps-plugin-api";
    const VERSION_STRINGS: VersionStrings = package_version_strings!();
}

/// The interface version the host and plugins of this build agree on.
pub const API_VERSION: &str = env!("CARGO_PKG_VERSION");

/// Exports a plugin's root module.
///
/// ```ignore
/// fn create(ctx: &PluginContext) -> Result<PluginInstance, String> { ... }
/// vlaps_plugin_api::export_plugin!(PluginKind::Distance, create);
/// ```
/// A panic in `create` becomes an error instead of crossing the boundary.
#[macro_export]
macro_rules! export_plugin {
    ($kind:expr, $create:path) => {
        #[$crate::abi_stable::export_root_module]
        pub fn vlaps_plugin_root() -> $crate::VlapsPluginRef {
            use $crate::abi_stable::prefix_type::PrefixTypeTrait;
            extern "C" fn create_instance(
                context: &$crate::PluginContext,
            ) -> $crate::abi_stable::std_types::RResult<
                $crate::PluginInstance,
                $crate::abi_stable::std_types::RString,
            > {
                $crate::call_create(context, $create)
            }
            $crate::VlapsPlugin {
                kind: $kind,
                name: $crate::abi_stable::std_types::RStr::from_str(env!("CARGO_PKG_NAME")),
                version: $crate::abi_stable::std_types::RStr::from_str(env!("CARGO_PKG_VERSION")),
                create: create_instance,
            }
            .leak_into_prefix()
        }
    };
}

/// Runs a plugin's `create`, turning an `Err` or a panic into an error for the host.
#[doc(hidden)]
pub fn call_create(
    context: &PluginContext,
    create: fn(&PluginContext) -> Result<PluginInstance, String>,
) -> RResult<PluginInstance, RString> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| create(context))) {
        Ok(Ok(instance)) => RResult::ROk(instance),
        Ok(Err(message)) => RResult::RErr(message.into()),
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            RResult::RErr(format!("plugin panicked while starting: {what}").into())
        }
    }
}
