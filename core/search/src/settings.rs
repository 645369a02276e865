//! What one search runs under (`[search]`): the paper's values by default.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use vlaps_plugin_api::Perturbation;

/// How candidates are drawn from the library (beta).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Proposal {
    /// `(1 - eps) softmax(-alpha_beta * rho(u, u_vla)) + eps / |Phi|`.
    Softmax,
    /// Every library chunk equally likely (ablation).
    Uniform,
}

/// How the k - 1 library candidates are drawn without replacement from beta.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProposalSampling {
    /// Successive sampling from beta itself (Gumbel-top-k): once its few heavy
    /// chunks are drawn, the rest are nearly uniform over the library.
    #[default]
    Mixture,
    /// The VLAPS reference implementation's: each draw flips an eps coin, then
    /// draws uniformly (heads) or from the softmax (tails), both renormalized
    /// over the chunks not yet drawn.
    Reference,
}

/// The selection prior over a node's candidates (psi).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prior {
    /// `(1 - eps_psi) softmax(-alpha_psi * rho(u, u_vla)) + eps_psi / k`.
    Softmax,
    Uniform,
}

/// What plays out from a new child to estimate its value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutPolicy {
    Vla,
    /// Uniformly drawn library chunks (ablation).
    Uniform,
    /// No rollout: the value is the edge reward alone.
    None,
}

/// How a new leaf is valued (`search.leaf_value`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LeafValue {
    /// The return of a rollout of up to `max_rollout_steps` (the paper).
    Rollout,
    /// The VLA's value V(s) at the leaf: no rollout, no simulated steps.
    Model,
    /// A rollout of at most `rollout_steps`; where it is cut before ending,
    /// `weight * V(s)` at the cut, discounted, stands for the rest of it.
    Mixed { rollout_steps: u32, weight: f64 },
}

impl LeafValue {
    /// Whether it asks the VLA for values.
    pub fn needs_values(&self) -> bool {
        !matches!(self, LeafValue::Rollout)
    }

    /// Its name in `search.leaf_value`.
    pub fn name(&self) -> &'static str {
        match self {
            LeafValue::Rollout => "rollout",
            LeafValue::Model => "model",
            LeafValue::Mixed { .. } => "mixed",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct SearchSettings {
    /// MCTS iterations per decision.
    pub iterations: u32,
    /// Candidates per node, k (the VLA's own chunk among them when `include_vla_chunk`).
    pub candidates: usize,
    pub max_depth: u32,
    pub max_rollout_steps: u32,
    /// Actions of a chunk executed per tree edge and per decision without a
    /// solution (at most the chunk length); the config's `search.chunk_steps`.
    pub steps_per_edge: u32,
    pub expansions_per_iteration: u32,
    pub alpha_beta: f64,
    pub alpha_psi: f64,
    /// Uniform share of beta.
    pub epsilon: f64,
    /// Uniform share of psi (the paper's implementation uses 0.1; 0 gives a plain softmax).
    pub prior_epsilon: f64,
    pub include_vla_chunk: bool,
    pub proposal: Proposal,
    pub proposal_sampling: ProposalSampling,
    pub prior: Prior,
    pub rollout: RolloutPolicy,
    pub leaf_value: LeafValue,
    /// Discount per action step.
    pub gamma: f64,
    /// End the search at the first simulated success and return its plan.
    pub stop_on_success: bool,
    /// Temperature of the visit-count choice at the root; 0 takes the most visited.
    pub temperature: f64,
    /// Wall-clock limit per decision.
    pub decision_time: Option<Duration>,
    /// Leaves selected per batch (B), each under the virtual loss of those
    /// before it; their children are simulated concurrently and their VLA
    /// queries sent together. Results depend on it; 1 is the sequential search.
    pub parallel_leaves: u32,
    /// Virtual visits (each a return of 0) added on the path of every leaf
    /// selected but not yet backed up, steering the batch's later selections elsewhere.
    pub virtual_loss: u32,
    /// World copies the search runs on, one thread each. Results never depend on it.
    pub threads: u32,
    /// Start the next decision from the subtree under the executed chunk (on
    /// by default: as successful and faster on the quickstart, see docs/benchmarks.md).
    pub reuse_tree: bool,
    /// Accept a simulated success only if its actions also succeed from
    /// perturbed copies of the root state (`[search.verify]`).
    pub verify: Option<VerifySettings>,
}

/// `search.verify`: a plan that reaches the goal in simulation is a solution
/// only if, replayed open loop from `copies` perturbed copies of the root
/// state, it reaches the goal in at least `min_successes` of them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VerifySettings {
    pub copies: u32,
    pub min_successes: u32,
    /// What each copy's `perturb` is given (its keys sit beside `copies`).
    #[serde(flatten)]
    pub perturbation: Perturbation,
}

impl Default for SearchSettings {
    /// The paper's values (section V-A), and this project's for what the paper
    /// does not set (batching, threads, tree reuse).
    fn default() -> Self {
        SearchSettings {
            iterations: 300,
            candidates: 10,
            max_depth: 100,
            max_rollout_steps: 300,
            steps_per_edge: 4,
            expansions_per_iteration: 1,
            alpha_beta: 10.0,
            alpha_psi: 5.0,
            epsilon: 0.1,
            prior_epsilon: 0.1,
            include_vla_chunk: true,
            proposal: Proposal::Softmax,
            proposal_sampling: ProposalSampling::Mixture,
            prior: Prior::Softmax,
            rollout: RolloutPolicy::Vla,
            leaf_value: LeafValue::Rollout,
            gamma: 1.0,
            stop_on_success: true,
            temperature: 0.0,
            decision_time: None,
            parallel_leaves: 1,
            virtual_loss: 1,
            threads: 1,
            reuse_tree: true,
            verify: None,
        }
    }
}
