//! The interface between `vlaps-host` and its plugins.
//!
//! A plugin implements one of four plain Rust traits — [`WorldModel`], [`Vla`],
//! [`ChunkDistance`] or [`SelectionRule`] — with ordinary types (`&[f32]`,
//! `Vec`, `String`) and [`Result`] (anyhow's, so `?` works on any error), then
//! exports it with [`export_plugin!`]:
//!
//! ```
//! use vlaps_plugin_api::{export_plugin, parse_plugin_config, ChunkDistance, ChunkShape, PluginContext, Result};
//!
//! struct Chebyshev;
//!
//! impl ChunkDistance for Chebyshev {
//!     fn distances(&self, query: &[f32], chunks: &[f32], shape: ChunkShape) -> Result<Vec<f64>> {
//!         let max_abs = |c: &[f32]| query.iter().zip(c).map(|(a, b)| (a - b).abs() as f64).fold(0.0, f64::max);
//!         Ok(chunks.chunks_exact(shape.len()).map(max_abs).collect())
//!     }
//! }
//!
//! fn create(context: &PluginContext) -> Result<Chebyshev> {
//!     #[derive(serde::Deserialize)]
//!     #[serde(deny_unknown_fields)]
//!     struct Config {}
//!     let _: Config = parse_plugin_config(&context.config_toml)?;
//!     Ok(Chebyshev)
//! }
//!
//! export_plugin!(ChunkDistance, create);
//! ```
//!
//! The macro generates the `abi_stable` side ([`abi`]): a versioned root module
//! and, for every trait method, glue that converts the types and turns a panic
//! into an error naming the method, so a faulty plugin cannot abort the host.
//! The crate's version is the interface version: the host loads a plugin only if
//! it was built against the same `0.x` (patch releases differ only in
//! documentation and helpers, never in what crosses the boundary).
#![allow(non_local_definitions)] // raised by every `#[sabi_trait]`
#![warn(missing_docs)]

#[allow(missing_docs)] // mirrors of the documented plain types
#[doc(hidden)] // used by `export_plugin!` and the host, never by an author
pub mod abi;
mod config;
mod normalization;
pub mod rng;
mod types;

pub use anyhow::{anyhow, bail, ensure, Context, Error};
pub use config::parse_plugin_config;
pub use normalization::Normalization;
pub use types::*;

/// What every plugin method returns: anyhow's `Result`, so that `?` converts any error.
pub type Result<T, E = anyhow::Error> = std::result::Result<T, E>;

/// The interface version the host and plugins of this build agree on.
pub const API_VERSION: &str = env!("CARGO_PKG_VERSION");

/// What a world's `step` checks first: `actions` holds whole actions of
/// `action_dim` floats, all finite. The error says which rule was broken.
pub fn check_actions(actions: &[f32], action_dim: usize) -> Result<()> {
    ensure!(
        actions.len().is_multiple_of(action_dim),
        "{} values is not a whole number of {action_dim}-D actions",
        actions.len()
    );
    if let Some(bad) = actions.iter().find(|x| !x.is_finite()) {
        bail!("action value {bad} is not finite");
    }
    Ok(())
}

/// A simulator of the task: the world model VLAPS searches in.
///
/// States are opaque bytes so that the search core can keep one per tree node
/// without knowing what a world is. Every method may fail; an error or a panic
/// ends the episode (see `experiment.on_episode_error`).
pub trait WorldModel: Send {
    /// Action dimension, tasks and cameras. Called before any `reset`: the
    /// host plans the episodes from it.
    fn info(&self) -> Result<WorldInfo>;

    /// Resets to initial state `init_state` of task `task` (indices into `info().tasks`).
    fn reset(&mut self, task: u32, init_state: u32) -> Result<()>;

    /// Everything needed to resume from the current state, as bytes.
    fn save_state(&self) -> Result<Vec<u8>>;

    /// Restores a state produced by `save_state` of this world or one of its
    /// forks. Stepping from a restored state must give what stepping on from
    /// the saved one would have, bit for bit: the search moves lines of play
    /// between world copies.
    fn restore_state(&mut self, state: &[u8]) -> Result<()>;

    /// Applies `actions` (row-major, `actions.len() / action_dim` actions) until they
    /// run out or the episode ends.
    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome>;

    /// The observation at the current state. Only the cameras named in `images`
    /// are rendered; float vectors are always included.
    fn observe(&mut self, images: &[String]) -> Result<Observation>;

    /// The language instruction of the current task.
    fn instruction(&self) -> Result<String>;

    /// An independent copy in the same state, for another worker or for search;
    /// copies may step at the same time on different threads (`search.threads`).
    fn fork(&self) -> Result<Box<dyn WorldModel>>;

    /// The current state as named arrays that another world of the same scene
    /// can [`import_state`](WorldModel::import_state): needed of a
    /// `[real_world]`, whose state is handed to the search world at every decision.
    fn export_state(&self) -> Result<PortableState> {
        bail!("this world model cannot export its state (export_state is not implemented)")
    }

    /// Takes over a state exported by another world of the same task, which
    /// `reset` has selected. Needed of a search world that has a `[real_world]`.
    fn import_state(&mut self, state: &PortableState) -> Result<()> {
        let _ = state;
        bail!("this world model cannot import a state (import_state is not implemented)")
    }

    /// Applies `perturbation` to this copy's current state and physics, with
    /// its random draws made from `seed`. Needed for `search.verify`.
    fn perturb(&mut self, perturbation: &Perturbation, seed: u64) -> Result<()> {
        let _ = (perturbation, seed);
        bail!("this world model cannot perturb its state (perturb is not implemented)")
    }
}

/// A vision-language-action policy: observations and an instruction in, chunks out.
pub trait Vla: Send {
    /// Chunk shape and the cameras it reads.
    fn spec(&self) -> Result<VlaSpec>;

    /// Running totals to record with each episode (cache hits, forward passes);
    /// the host records their change over the episode.
    fn counters(&self) -> Result<Vec<Counter>> {
        Ok(Vec::new())
    }

    /// One chunk per observation, row-major `[batch, chunk_len, action_dim]`.
    /// `seed` makes a stochastic policy reproducible; a batch shares one seed.
    fn predict(&mut self, observations: &[Observation], instruction: &str, seed: u64) -> Result<Vec<f32>>;

    /// With [`VlaSpec::value`]: V(s) in [0, 1] per observation, the chance
    /// that the task succeeds from there, on the same inputs as `predict`.
    fn values(&mut self, observations: &[Observation], instruction: &str) -> Result<Vec<f32>> {
        let _ = (observations, instruction);
        Err(anyhow::anyhow!("this VLA has no value output (VlaSpec::value is false)"))
    }
}

/// A distance between action chunks.
pub trait ChunkDistance: Send + Sync {
    /// The distance from `query` (one chunk) to each chunk in `chunks`
    /// (row-major `[n, shape.chunk_len, shape.action_dim]`).
    fn distances(&self, query: &[f32], chunks: &[f32], shape: ChunkShape) -> Result<Vec<f64>>;
}

/// The tree policy: which expanded child to descend into.
pub trait SelectionRule: Send + Sync {
    /// The index into `children` to follow. `parent_visits` counts visits of
    /// the parent, its virtual visits (leaves pending in a batch) included.
    fn select(&self, children: &[ChildStats], parent_visits: u32) -> Result<usize>;
}

impl<W: WorldModel + ?Sized> WorldModel for Box<W> {
    fn info(&self) -> Result<WorldInfo> {
        (**self).info()
    }
    fn reset(&mut self, task: u32, init_state: u32) -> Result<()> {
        (**self).reset(task, init_state)
    }
    fn save_state(&self) -> Result<Vec<u8>> {
        (**self).save_state()
    }
    fn restore_state(&mut self, state: &[u8]) -> Result<()> {
        (**self).restore_state(state)
    }
    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        (**self).step(actions)
    }
    fn observe(&mut self, images: &[String]) -> Result<Observation> {
        (**self).observe(images)
    }
    fn instruction(&self) -> Result<String> {
        (**self).instruction()
    }
    fn fork(&self) -> Result<Box<dyn WorldModel>> {
        (**self).fork()
    }
    fn export_state(&self) -> Result<PortableState> {
        (**self).export_state()
    }
    fn import_state(&mut self, state: &PortableState) -> Result<()> {
        (**self).import_state(state)
    }
    fn perturb(&mut self, perturbation: &Perturbation, seed: u64) -> Result<()> {
        (**self).perturb(perturbation, seed)
    }
}

/// Exports a plugin: `export_plugin!(Trait, create)`, where `Trait` is one of
/// `WorldModel`, `Vla`, `ChunkDistance`, `SelectionRule` and `create` is a
/// `fn(&PluginContext) -> Result<T>` for a `T` implementing it. The host calls
/// `create` once per worker thread.
///
/// One library may export one plugin of each kind, all in one call:
/// `export_plugin!(WorldModel => create_world, Vla => create_policy)`. Each
/// config section that names the library gets the plugin of the kind it needs;
/// they share the library's table of `[world.config]`-style settings only in
/// the sense that each section passes its own.
#[macro_export]
macro_rules! export_plugin {
    ($kind:ident, $create:path) => {
        $crate::export_plugin!($kind => $create);
    };
    ($($kind:ident => $create:path),+ $(,)?) => {
        /// The plugin's root module (what `#[abi_stable::export_root_module]`
        /// would generate, spelled with `$crate` paths so that plugin crates
        /// need no abi_stable dependency of their own).
        pub fn vlaps_plugin_root() -> $crate::abi::VlapsPluginRef {
            extern "C" fn create_instance(
                kind: $crate::PluginKind,
                context: &$crate::abi::AbiContext,
            ) -> $crate::abi::abi_stable::std_types::RResult<$crate::abi::PluginInstance, $crate::abi::abi_stable::std_types::RString> {
                $(
                    if kind == $crate::PluginKind::$kind {
                        return $crate::abi::create_guarded(context, |context| $create(context).map($crate::abi::wrap::$kind));
                    }
                )+
                $crate::abi::not_made_here(kind)
            }
            const KINDS: &[$crate::PluginKind] = &[$($crate::PluginKind::$kind),+];
            $crate::abi::root_module(KINDS, env!("CARGO_PKG_NAME"), env!("CARGO_PKG_VERSION"), create_instance)
        }

        #[export_name = "_1as_0lib_1header_0root_bmodule_bloader"]
        pub static VLAPS_PLUGIN_HEADER: $crate::abi::abi_stable::library::LibHeader = {
            extern "C" fn load_root_module() -> $crate::abi::abi_stable::library::RootModuleResult {
                $crate::abi::abi_stable::library::__call_root_module_loader(vlaps_plugin_root)
            }
            // SAFETY: as in abi_stable's `export_root_module`: the loader returns
            // the module type the header is built for, and its layout is checked.
            unsafe {
                $crate::abi::abi_stable::library::LibHeader::from_constructor::<$crate::abi::VlapsPluginRef>(
                    load_root_module,
                    $crate::abi::abi_stable::library::CheckTypeLayout::Yes,
                )
            }
        };
    };
}
