//! The VLAPS search core (paper sections IV and V): beta/psi sampling over a
//! chunk library, a PUCT-style tree with world-model states in its nodes,
//! rollouts, backup, and the receding-horizon episode loop.
//!
//! It drives plugins only through the `vlaps-plugin-api` traits and knows
//! nothing of any particular simulator or network.

mod candidates;
mod components;
mod episode;
mod library;
pub use vlaps_plugin_api::rng;
pub mod sampling;
mod search;
mod settings;
pub mod testing;
mod tree;
mod worlds;

pub use components::{Policy, SearchError, Sim};
pub use episode::{
    record_episode, run_episode, ActionSource, BudgetSpent, DecisionTree, EpisodeLimits, EpisodeOutcome, EpisodeParts,
    EpisodeSettings, ExecutionNoise, Mode, ModelWorld, RecordSettings, Recording, TimeProfile, TreeDumps,
    DEFAULT_MAX_STEPS,
};
pub use library::ChunkLibrary;
pub use search::{search, Decision, DecisionBudget, SearchParts, SearchStats};
pub use settings::{LeafValue, Prior, Proposal, ProposalSampling, RolloutPolicy, SearchSettings, VerifySettings};
pub use tree::{DumpedNode, Tree, TreeDump};
pub use vlaps_plugin_api::Normalization;
pub use worlds::{Observe, WorldJob, WorldResult, Worlds};
