//! One VLAPS decision: a tree search from the current real state (paper section IV).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use vlaps_plugin_api::{ChildStats, ChunkDistance, Observation, Perturbation, SelectionRule};

use crate::components::{Policy, SearchError};
use crate::library::ChunkLibrary;
use crate::rng::Rng;
use crate::sampling;
use crate::worlds::{WorldJob, Worlds};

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

#[derive(Debug, Clone, PartialEq)]
pub struct SearchSettings {
    /// MCTS iterations per decision.
    pub iterations: u32,
    /// Candidates per node, k (the VLA's own chunk among them when `include_vla_chunk`).
    pub candidates: usize,
    pub max_depth: u32,
    pub max_rollout_steps: u32,
    /// Actions of a chunk executed per tree edge (at most the chunk length).
    pub chunk_steps: u32,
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
            chunk_steps: 4,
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

/// The plugins one search runs on.
pub struct SearchParts<'a, 'b> {
    pub worlds: &'a mut Worlds<'b>,
    pub policy: &'a mut Policy<'b>,
    pub distance: &'a dyn ChunkDistance,
    pub selection: &'a dyn SelectionRule,
    pub library: &'a ChunkLibrary,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SearchStats {
    pub iterations: u32,
    pub nodes: usize,
    pub max_depth: u32,
    pub vla_calls: u64,
    pub sim_steps: u64,
    pub elapsed_s: f64,
    /// Root visits carried over from the previous decision's tree.
    pub reused_visits: u32,
    /// A carried-over tree was offered but its root state was not the real
    /// world's, so the tree was rebuilt.
    pub reuse_rejected: bool,
    /// With `search.verify`: simulated successes checked, those refused, and
    /// the actions simulated on the perturbed copies.
    pub plans_verified: u32,
    pub plans_refused: u32,
    pub verify_steps: u64,
}

#[derive(Debug, Clone)]
pub struct Decision {
    /// Actions to execute, row-major `[n, action_dim]`.
    pub actions: Vec<f32>,
    /// The actions reach a simulated success.
    pub solved: bool,
    pub stats: SearchStats,
    /// With `reuse_tree`, the subtree below the executed chunk, for the next decision.
    pub carry: Option<CarriedTree>,
    /// The tree as the search left it, when `search` was asked for it.
    pub tree: Option<TreeDump>,
}

/// A decision's tree, for people to look at (`search.dump_trees`): every node
/// made, numbered as the search made them, the root first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TreeDump {
    pub nodes: Vec<DumpedNode>,
    /// Node ids from the root to the node whose edge or rollout reached the
    /// executed simulated success; `None` when the search found none.
    pub solution: Option<Vec<usize>>,
    /// The root and the child whose chunk is executed without a solution.
    pub executed: Option<Vec<usize>>,
    /// The VLA's chunk at the root, row-major.
    pub root_vla_chunk: Vec<f32>,
    /// The columns of every row-major action list here.
    pub action_dim: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DumpedNode {
    pub id: usize,
    pub parent: Option<usize>,
    /// Its index among the parent's candidates.
    pub candidate: Option<usize>,
    pub depth: u32,
    /// The edge's prior psi among the parent's candidates (1 for the root).
    pub prior: f64,
    /// The edge chunk's distance rho to the parent's VLA chunk (0 for the root
    /// and for the VLA's own chunk).
    pub distance: f64,
    pub visits: u32,
    pub value_sum: f64,
    /// The return of the rollout from here (0 for terminal nodes).
    pub rollout_value: f64,
    pub terminal: bool,
    /// Its edge or its rollout reached a simulated success (accepted or not by `search.verify`).
    pub success: bool,
    /// The actions executed on the edge into it, row-major.
    pub edge_actions: Vec<f32>,
    /// Its candidates that have no node yet.
    pub unexpanded: usize,
}

/// The subtree under the executed root chunk. The next search starts from it
/// if its root state is exactly the real world's state after the execution.
#[derive(Debug, Clone)]
pub struct CarriedTree {
    nodes: Vec<Node>,
}

impl CarriedTree {
    /// Moves the tree's root to `state`, the real world's state as the search
    /// world took it over, so that the tree is reused although the real world
    /// never matches the model to the bit. Deeper nodes keep the states the
    /// model predicted from the old root.
    pub fn reanchor(&mut self, state: Vec<u8>) {
        self.nodes[0].state = state;
    }
}

/// One of a node's k candidate chunks. Its prior and its child travel together,
/// so pairing never depends on the order children were added.
#[derive(Debug, Clone)]
struct Candidate {
    /// In the world's action space.
    actions: Vec<f32>,
    prior: f64,
    /// rho to the node's VLA chunk.
    distance: f64,
    child: Option<usize>,
    /// The seed its child's streams derive from (`child_seed`).
    seed: u64,
}

#[derive(Debug, Clone)]
struct Node {
    state: Vec<u8>,
    depth: u32,
    /// What this node's random draws derive from (`stream`): a function of
    /// its path from the decision's root, not of the order the tree grew in.
    seed: u64,
    /// Parent node and the index of the candidate that leads here.
    parent: Option<(usize, usize)>,
    edge_reward: f64,
    /// Actions executed on the edge into this node.
    edge_steps: u32,
    terminal: bool,
    /// Its edge or its rollout reached a simulated success.
    reached_success: bool,
    /// Return of the rollout from this node (0 for terminal nodes).
    leaf_value: f64,
    visits: u32,
    /// Visits of leaves below that are selected but not yet backed up, each
    /// counted as a return of 0 (the virtual loss).
    virtual_visits: u32,
    /// Sum of returns through this node, measured from its parent's state.
    value_sum: f64,
    /// The VLA's chunk here (empty for terminal nodes).
    vla_chunk: Vec<f32>,
    candidates: Vec<Candidate>,
    /// Candidate indices in descending prior order; `expanded` of them are
    /// taken (their children exist, or are being made in the current batch).
    expansion_order: Vec<usize>,
    expanded: usize,
}

impl Node {
    fn new(state: Vec<u8>, depth: u32, parent: Option<(usize, usize)>, seed: u64) -> Self {
        Node {
            state,
            depth,
            seed,
            parent,
            edge_reward: 0.0,
            edge_steps: 0,
            terminal: false,
            reached_success: false,
            leaf_value: 0.0,
            visits: 0,
            virtual_visits: 0,
            value_sum: 0.0,
            vla_chunk: Vec::new(),
            candidates: Vec::new(),
            expansion_order: Vec::new(),
            expanded: 0,
        }
    }
}

/// What the episode leaves one decision.
#[derive(Debug, Clone, Copy, Default)]
pub struct DecisionBudget {
    /// The episode's wall-clock deadline.
    pub deadline: Option<Instant>,
    /// The steps the episode may still execute: a simulated success further
    /// away is not one, since the step limit would cut its plan short.
    pub steps_left: Option<u32>,
    /// The actions the search worlds may still simulate in the episode
    /// (`episode.max_sim_steps`). Checked where the deadline is, between
    /// rounds of simulation, so a search stops at the same point on every machine.
    pub sim_steps_left: Option<u64>,
}

/// Runs one search from `root_state`, starting from `carried` if it is given
/// and its root state is `root_state`; with `dump_tree`, the decision holds the tree.
pub fn search(
    parts: SearchParts<'_, '_>,
    settings: &SearchSettings,
    root_state: Vec<u8>,
    carried: Option<CarriedTree>,
    rng: &mut Rng,
    budget: DecisionBudget,
    dump_tree: bool,
) -> Result<Decision, SearchError> {
    let start = Instant::now();
    let decision_deadline = match (settings.decision_time.map(|t| start + t), budget.deadline) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let (sim_steps_before, vla_calls_before) = (parts.worlds.steps(), parts.policy.calls);
    parts.worlds.forget();
    let instruction = parts.worlds.instruction()?;
    let sim_step_cap = budget.sim_steps_left.map(|left| sim_steps_before + left);
    let mut tree = Tree::new(parts, settings, rng, decision_deadline, sim_step_cap, budget.steps_left);
    let mut stats = SearchStats::default();
    match carried {
        Some(carried) if carried.nodes[0].state == root_state => {
            stats.reused_visits = carried.nodes[0].visits;
            tree.nodes = carried.nodes;
        }
        carried => {
            stats.reuse_rejected = carried.is_some();
            let seed = tree.rng.next_u64();
            let observation = tree.parts.worlds.observe_at(&root_state)?;
            let vla_seed = stream(seed, Stream::Vla).next_u64();
            let vla_chunk = tree.vla_chunks(vec![observation], &instruction, vla_seed)?.remove(0);
            tree.nodes.push(Node::new(root_state, 0, None, seed));
            tree.set_candidates(0, vla_chunk)?;
        }
    }

    while stats.iterations < settings.iterations && !tree.out_of_budget() && !tree.solved() {
        let leaves = settings.parallel_leaves.max(1) as usize;
        stats.iterations += tree.iterate(leaves, settings.iterations - stats.iterations, &instruction)?;
    }

    stats.nodes = tree.nodes.len();
    stats.max_depth = tree.nodes.iter().map(|n| n.depth).max().unwrap_or(0);
    stats.vla_calls = tree.parts.policy.calls - vla_calls_before;
    stats.sim_steps = tree.parts.worlds.steps() - sim_steps_before;
    stats.elapsed_s = start.elapsed().as_secs_f64();
    stats.plans_verified = tree.verification.plans_verified;
    stats.plans_refused = tree.verification.plans_refused;
    stats.verify_steps = tree.verification.verify_steps;
    let (actions, solved, carry, chosen) = match tree.solution.take() {
        Some(plan) => (plan, true, None, None),
        None => {
            let chosen = tree.root_choice();
            let actions = tree.root_actions(chosen);
            let carry = chosen.filter(|_| settings.reuse_tree).and_then(|i| tree.subtree(i));
            (actions, false, carry, chosen)
        }
    };
    let tree = dump_tree.then(|| tree.dump(chosen));
    Ok(Decision { actions, solved, stats, carry, tree })
}

/// What one selection down the tree found.
enum Selected {
    /// A terminal or depth-limited leaf, backed up on the spot.
    BackedUp,
    /// A node with candidates left: these are expanded in this batch.
    Expand { node: usize, candidates: Vec<usize> },
    /// A node whose last children are still being made in this batch: the
    /// batch ends here, one selection short.
    Collision,
}

/// A new child made in a batch, and what its evaluation has reached.
struct NewChild {
    id: usize,
    /// Its index in the batch: the world copy that made it (`slot % copies`)
    /// also plays its rollout.
    slot: usize,
    rollout: Option<Rollout>,
}

/// A rollout in progress.
struct Rollout {
    /// Its uniform chunks' draws and its VLA queries' seeds.
    rng: Rng,
    state: Vec<u8>,
    /// The chunk to play next (`None` while its VLA query is outstanding).
    chunk: Option<Vec<f32>>,
    executed: Vec<f32>,
    value: f64,
    discount: f64,
    steps: u32,
    /// The most steps it may play (`search.max_rollout_steps`, or fewer near
    /// the step limit).
    limit: u32,
    /// Its value is final (`false`: still playing, or cut short and not backed up).
    finished: bool,
}

/// What a node's random draws are for. Each purpose has its own stream per
/// node, so that changing one component (the rollouts' length, the selection
/// rule) leaves the draws of every node both trees share as they were: an
/// ablation then compares components on common random numbers.
#[derive(Clone, Copy)]
enum Stream {
    /// Its library candidates.
    Draws,
    /// The seed of the VLA query at the node.
    Vla,
    /// The rollout from it.
    Rollout,
    /// The perturbed copies that verify a plan found through it.
    Verify,
}

fn stream(seed: u64, purpose: Stream) -> Rng {
    Rng::derive(seed, purpose as u64)
}

/// The seed of the child reached by a node's VLA chunk (`None`) or by library
/// chunk `library_index`: the same edge from the same node gets the same seed
/// whatever the candidates' order.
fn child_seed(parent_seed: u64, library_index: Option<usize>) -> u64 {
    const CHILDREN: u64 = 1 << 32;
    Rng::derive(parent_seed, CHILDREN + library_index.map_or(0, |i| i as u64 + 1)).next_u64()
}

struct Tree<'p, 'a, 'b> {
    parts: SearchParts<'a, 'b>,
    settings: &'p SearchSettings,
    /// The episode's stream: a fresh root's seed and the root choice's draw.
    rng: &'p mut Rng,
    nodes: Vec<Node>,
    /// The shortest simulated plan to success found so far.
    solution: Option<Vec<f32>>,
    /// The node whose edge or rollout reached it.
    solution_node: Option<usize>,
    deadline: Option<Instant>,
    /// The search worlds' step count at which the episode's budget is spent.
    sim_step_cap: Option<u64>,
    steps_left: Option<u32>,
    /// `plans_verified`, `plans_refused` and `verify_steps` so far.
    verification: SearchStats,
}

impl<'p, 'a, 'b> Tree<'p, 'a, 'b> {
    fn new(
        parts: SearchParts<'a, 'b>,
        settings: &'p SearchSettings,
        rng: &'p mut Rng,
        deadline: Option<Instant>,
        sim_step_cap: Option<u64>,
        steps_left: Option<u32>,
    ) -> Self {
        let verification = SearchStats::default();
        Tree {
            parts,
            settings,
            rng,
            nodes: Vec::new(),
            solution: None,
            solution_node: None,
            deadline,
            sim_step_cap,
            steps_left,
            verification,
        }
    }

    fn out_of_budget(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
            || self.sim_step_cap.is_some_and(|cap| self.parts.worlds.steps() >= cap)
    }

    fn action_dim(&self) -> usize {
        self.parts.worlds.action_dim()
    }

    fn solved(&self) -> bool {
        self.settings.stop_on_success && self.solution.is_some()
    }

    /// One batched VLA query. The plugin takes one seed per query: that of
    /// the query's first item, so a stochastic VLA's draws depend on the batching.
    fn vla_chunks(
        &mut self,
        observations: Vec<Observation>,
        instruction: &str,
        seed: u64,
    ) -> Result<Vec<Vec<f32>>, SearchError> {
        self.parts.policy.chunks(&observations, instruction, seed)
    }

    /// Draws node `id`'s candidates around its VLA chunk and sets their prior.
    fn set_candidates(&mut self, id: usize, vla_chunk: Vec<f32>) -> Result<(), SearchError> {
        let s = self.settings;
        let library = self.parts.library;
        let a = library.shape.action_dim as usize;
        let query = library.normalization.normalize(&vla_chunk, a);
        let distances = self
            .parts
            .distance
            .distances(&query, library.normalized(), library.shape)
            .map_err(|e| SearchError::Distance(format!("{e:#}")))?;
        if distances.len() != library.len() {
            return Err(SearchError::Distance(format!(
                "returned {} distances for a library of {} chunks",
                distances.len(),
                library.len()
            )));
        }
        if let Some(i) = distances.iter().position(|d| d.is_nan()) {
            return Err(SearchError::Distance(format!("returned NaN for library chunk {i}")));
        }
        let from_library = s.candidates.saturating_sub(s.include_vla_chunk as usize);
        let node_seed = self.nodes[id].seed;
        let rng = &mut stream(node_seed, Stream::Draws);
        let drawn = match (s.proposal, s.proposal_sampling) {
            (Proposal::Softmax, ProposalSampling::Mixture) => {
                let log_beta = sampling::log_epsilon_softmax(&distances, s.alpha_beta, s.epsilon);
                sampling::sample_without_replacement(&log_beta, from_library, rng)
            }
            (Proposal::Softmax, ProposalSampling::Reference) => {
                sampling::sample_coin_then_softmax(&distances, s.alpha_beta, s.epsilon, from_library, rng)
            }
            (Proposal::Uniform, _) => {
                sampling::sample_without_replacement(&vec![0.0; library.len()], from_library, rng)
            }
        };

        let mut chunks: Vec<Vec<f32>> = Vec::with_capacity(drawn.len() + 1);
        let mut candidate_distances = Vec::with_capacity(drawn.len() + 1);
        let mut seeds = Vec::with_capacity(drawn.len() + 1);
        if s.include_vla_chunk {
            chunks.push(vla_chunk.clone());
            candidate_distances.push(0.0);
            seeds.push(child_seed(node_seed, None));
        }
        for &i in &drawn {
            chunks.push(library.actions(i).to_vec());
            candidate_distances.push(distances[i]);
            seeds.push(child_seed(node_seed, Some(i)));
        }
        let prior = match s.prior {
            Prior::Softmax => sampling::epsilon_softmax(&candidate_distances, s.alpha_psi, s.prior_epsilon),
            Prior::Uniform => sampling::uniform(chunks.len()),
        };
        let mut order: Vec<usize> = (0..chunks.len()).collect();
        order.sort_by(|&x, &y| prior[y].total_cmp(&prior[x]).then(x.cmp(&y)));

        let node = &mut self.nodes[id];
        node.vla_chunk = vla_chunk;
        node.candidates = chunks
            .into_iter()
            .zip(prior)
            .zip(candidate_distances)
            .zip(seeds)
            .map(|(((actions, prior), distance), seed)| Candidate { actions, prior, distance, child: None, seed })
            .collect();
        node.expansion_order = order;
        node.expanded = 0;
        Ok(())
    }

    /// Selections, each under the virtual loss of the ones before, until
    /// `leaves` leaves are to be expanded or `iterations` selections are made;
    /// then the batch's expansions, rollouts and backups. A selection that
    /// ends at a terminal or depth-limited leaf is backed up on the spot and
    /// fills no slot of the batch. Returns the selections made (the iterations done).
    fn iterate(&mut self, leaves: usize, iterations: u32, instruction: &str) -> Result<u32, SearchError> {
        let mut selections = 0;
        let mut expand = Vec::new();
        while selections < iterations && expand.len() < leaves {
            match self.select_leaf()? {
                Selected::BackedUp => {}
                Selected::Expand { node, candidates } => {
                    self.add_virtual_loss(node, self.settings.virtual_loss as i64);
                    expand.push((node, candidates));
                }
                Selected::Collision => break,
            }
            selections += 1;
        }
        if !expand.is_empty() {
            let result = self.expand(&expand, instruction);
            for &(node, _) in &expand {
                self.add_virtual_loss(node, -(self.settings.virtual_loss as i64));
            }
            result?;
        }
        Ok(selections)
    }

    fn select_leaf(&mut self) -> Result<Selected, SearchError> {
        let mut id = 0;
        loop {
            let node = &self.nodes[id];
            if node.terminal || node.depth >= self.settings.max_depth || node.candidates.is_empty() {
                self.backup(id, node.leaf_value);
                return Ok(Selected::BackedUp);
            }
            if node.expanded < node.candidates.len() {
                let end =
                    (node.expanded + self.settings.expansions_per_iteration.max(1) as usize).min(node.candidates.len());
                let candidates = node.expansion_order[node.expanded..end].to_vec();
                self.nodes[id].expanded = end;
                return Ok(Selected::Expand { node: id, candidates });
            }
            if node.candidates.iter().any(|c| c.child.is_none()) {
                return Ok(Selected::Collision);
            }
            id = self.select(id)?;
        }
    }

    fn select(&self, id: usize) -> Result<usize, SearchError> {
        let node = &self.nodes[id];
        let stats: Vec<ChildStats> = node
            .candidates
            .iter()
            .map(|c| {
                let child = &self.nodes[c.child.expect("select runs on fully expanded nodes")];
                ChildStats { prior: c.prior, visits: child.visits + child.virtual_visits, value_sum: child.value_sum }
            })
            .collect();
        let parent_visits = node.visits + node.virtual_visits;
        let chosen =
            self.parts.selection.select(&stats, parent_visits).map_err(|e| SearchError::Selection(format!("{e:#}")))?;
        node.candidates
            .get(chosen)
            .and_then(|c| c.child)
            .ok_or_else(|| SearchError::Selection(format!("chose child {chosen} of {}", stats.len())))
    }

    /// Adds `amount` virtual visits (or removes them, if negative) on the path from the root to `id`.
    fn add_virtual_loss(&mut self, id: usize, amount: i64) {
        let mut current = Some(id);
        while let Some(i) = current {
            let node = &mut self.nodes[i];
            node.virtual_visits = (node.virtual_visits as i64 + amount) as u32;
            current = node.parent.map(|(p, _)| p);
        }
    }

    /// Makes the children of every selected leaf on the world copies, asks the
    /// VLA for all of them in one query, rolls them out in lockstep, and backs
    /// them up in batch order.
    fn expand(&mut self, leaves: &[(usize, Vec<usize>)], instruction: &str) -> Result<(), SearchError> {
        let take = self.settings.chunk_steps as usize * self.action_dim();
        let mut jobs = Vec::new();
        for (parent, candidates) in leaves {
            for &candidate in candidates {
                let actions = &self.nodes[*parent].candidates[candidate].actions;
                let job = WorldJob {
                    line: self.nodes.len() + jobs.len(),
                    state: self.nodes[*parent].state.clone(),
                    actions: actions[..take.min(actions.len())].to_vec(),
                    observe_below: Some(u32::MAX),
                };
                jobs.push((jobs.len(), job));
            }
        }
        let made = self.parts.worlds.run(jobs)?;

        let mut children = Vec::with_capacity(made.len());
        let mut observations = Vec::new();
        let edges = leaves.iter().flat_map(|(parent, candidates)| candidates.iter().map(move |&c| (*parent, c)));
        for (slot, ((parent, candidate), result)) in edges.zip(made).enumerate() {
            let id = self.nodes.len();
            let seed = self.nodes[parent].candidates[candidate].seed;
            let mut node = Node::new(result.state, self.nodes[parent].depth + 1, Some((parent, candidate)), seed);
            node.edge_reward = result.outcome.reward;
            node.edge_steps = result.outcome.steps_executed;
            node.terminal = result.outcome.terminal || result.outcome.success;
            self.nodes.push(node);
            self.nodes[parent].candidates[candidate].child = Some(id);
            if result.outcome.success {
                self.offer_solution(id, self.plan_to(id))?;
            }
            observations.extend(result.observation.filter(|_| !self.nodes[id].terminal));
            children.push(NewChild { id, slot, rollout: None });
        }

        if !self.solved() {
            // One batched VLA query for every new non-terminal child.
            let first = children.iter().find(|c| !self.nodes[c.id].terminal);
            let mut vla_chunks = match first {
                None => Vec::new(),
                Some(first) => {
                    let seed = stream(self.nodes[first.id].seed, Stream::Vla).next_u64();
                    self.vla_chunks(observations, instruction, seed)?
                }
            }
            .into_iter();
            for child in children.iter_mut() {
                if self.nodes[child.id].terminal {
                    continue;
                }
                let chunk = vla_chunks.next().expect("one chunk per observation");
                self.set_candidates(child.id, chunk.clone())?;
                let limit = self.rollout_limit(child.id);
                child.rollout = Some(Rollout {
                    rng: stream(self.nodes[child.id].seed, Stream::Rollout),
                    state: self.nodes[child.id].state.clone(),
                    chunk: Some(chunk),
                    executed: Vec::new(),
                    value: 0.0,
                    discount: 1.0,
                    steps: 0,
                    limit,
                    finished: self.settings.rollout == RolloutPolicy::None || limit == 0,
                });
            }
            self.rollouts(&mut children, instruction)?;
        }

        for child in &children {
            match &child.rollout {
                None if self.nodes[child.id].terminal => self.backup(child.id, 0.0),
                Some(rollout) if rollout.finished => {
                    self.nodes[child.id].leaf_value = rollout.value;
                    self.backup(child.id, rollout.value);
                }
                // Cut short by the budget or by a solution elsewhere in the
                // batch: its value would be a guess, so it is not backed up.
                _ => {}
            }
        }
        Ok(())
    }

    /// Plays the rollout policy from every new child at once: each round steps
    /// all unfinished rollouts concurrently, then asks the VLA for all their
    /// next chunks in one query.
    fn rollouts(&mut self, children: &mut [NewChild], instruction: &str) -> Result<(), SearchError> {
        let s = self.settings;
        let a = self.action_dim();
        loop {
            let playing: Vec<usize> =
                (0..children.len()).filter(|&i| children[i].rollout.as_ref().is_some_and(|r| !r.finished)).collect();
            if playing.is_empty() || self.out_of_budget() || self.solved() {
                return Ok(());
            }
            let (mut jobs, mut played) = (Vec::with_capacity(playing.len()), Vec::with_capacity(playing.len()));
            for &i in &playing {
                let child = &mut children[i];
                let rollout = child.rollout.as_mut().expect("playing rollouts exist");
                let chunk = match s.rollout {
                    RolloutPolicy::Vla => rollout.chunk.take().expect("a playing VLA rollout has its next chunk"),
                    _ => self.parts.library.actions(rollout.rng.below(self.parts.library.len())).to_vec(),
                };
                let n = (s.chunk_steps.min(rollout.limit - rollout.steps) as usize * a).min(chunk.len());
                let observe_below = (s.rollout == RolloutPolicy::Vla).then(|| rollout.limit - rollout.steps);
                let job = WorldJob {
                    line: child.id,
                    state: std::mem::take(&mut rollout.state),
                    actions: chunk[..n].to_vec(),
                    observe_below,
                };
                jobs.push((child.slot, job));
                played.push(chunk);
            }
            let results = self.parts.worlds.run(jobs)?;

            let mut waiting = Vec::new();
            for ((&i, result), chunk) in playing.iter().zip(results).zip(played) {
                let id = children[i].id;
                let rollout = children[i].rollout.as_mut().expect("playing rollouts exist");
                let outcome = result.outcome;
                let executed = outcome.steps_executed as usize * a;
                rollout.executed.extend_from_slice(&chunk[..executed]);
                rollout.value += rollout.discount * outcome.reward;
                rollout.discount *= s.gamma.powi(outcome.steps_executed as i32);
                rollout.steps += outcome.steps_executed;
                rollout.state = result.state;
                let ended = outcome.success
                    || outcome.terminal
                    || outcome.steps_executed == 0
                    || rollout.steps >= rollout.limit;
                if outcome.success {
                    let mut plan = self.plan_to(id);
                    plan.extend_from_slice(&rollout.executed);
                    self.offer_solution(id, plan)?;
                }
                if ended {
                    rollout.finished = true;
                } else if let Some(observation) = result.observation {
                    waiting.push((i, observation, result.finished));
                }
            }
            if self.solved() || waiting.is_empty() {
                continue;
            }
            let sent = Instant::now();
            self.parts.policy.batch_wait +=
                waiting.iter().map(|(_, _, ready)| sent.duration_since(*ready)).sum::<Duration>();
            let (slots, observations): (Vec<usize>, Vec<Observation>) =
                waiting.into_iter().map(|(i, o, _)| (i, o)).unzip();
            // Every rollout draws its seed, so that its stream does not depend on the batching.
            let seeds: Vec<u64> = slots
                .iter()
                .map(|&i| children[i].rollout.as_mut().expect("playing rollouts exist").rng.next_u64())
                .collect();
            for (i, chunk) in slots.into_iter().zip(self.vla_chunks(observations, instruction, seeds[0])?) {
                children[i].rollout.as_mut().expect("playing rollouts exist").chunk = Some(chunk);
            }
        }
    }

    /// Adds `value` (a return from `id`'s state onward) to `id` and its ancestors.
    fn backup(&mut self, id: usize, value: f64) {
        let gamma = self.settings.gamma;
        let mut value = value;
        let mut current = Some(id);
        while let Some(i) = current {
            let node = &mut self.nodes[i];
            value = node.edge_reward + gamma.powi(node.edge_steps as i32) * value;
            node.visits += 1;
            node.value_sum += value;
            current = node.parent.map(|(p, _)| p);
        }
    }

    /// The steps a rollout from `id` may play: `search.max_rollout_steps`,
    /// cut to the steps the episode has left after the edges to `id`, since a
    /// success further away would be refused (`offer_solution`).
    fn rollout_limit(&self, id: usize) -> u32 {
        let mut to_node = 0u32;
        let mut current = id;
        while let Some((parent, _)) = self.nodes[current].parent {
            to_node += self.nodes[current].edge_steps;
            current = parent;
        }
        let max = self.settings.max_rollout_steps;
        self.steps_left.map_or(max, |left| max.min(left.saturating_sub(to_node)))
    }

    /// The actions executed on the edges from the root to `id`.
    fn plan_to(&self, id: usize) -> Vec<f32> {
        let a = self.action_dim();
        let mut edges = Vec::new();
        let mut current = id;
        while let Some((parent, candidate)) = self.nodes[current].parent {
            let steps = self.nodes[current].edge_steps as usize;
            edges.push(&self.nodes[parent].candidates[candidate].actions[..steps * a]);
            current = parent;
        }
        edges.into_iter().rev().flatten().copied().collect()
    }

    /// Takes `plan` (from the root, reaching success on `node`'s edge or in its
    /// rollout) as the solution if it is the shortest so far, fits in the
    /// steps the episode has left and, with `search.verify`, holds on enough
    /// perturbed copies.
    fn offer_solution(&mut self, node: usize, plan: Vec<f32>) -> Result<(), SearchError> {
        self.nodes[node].reached_success = true;
        if self.solution.as_ref().is_some_and(|best| plan.len() >= best.len()) {
            return Ok(());
        }
        if self.steps_left.is_some_and(|left| plan.len() > left as usize * self.action_dim()) {
            return Ok(());
        }
        if let Some(verify) = self.settings.verify {
            let mut rng = stream(self.nodes[node].seed, Stream::Verify);
            let seeds: Vec<u64> = (0..verify.copies).map(|_| rng.next_u64()).collect();
            let checks =
                self.parts.worlds.replay_perturbed(&self.nodes[0].state, &plan, &verify.perturbation, &seeds)?;
            self.verification.plans_verified += 1;
            self.verification.verify_steps += checks.iter().map(|c| c.steps_executed as u64).sum::<u64>();
            if (checks.iter().filter(|c| c.success).count() as u32) < verify.min_successes {
                self.verification.plans_refused += 1;
                return Ok(());
            }
        }
        self.solution = Some(plan);
        self.solution_node = Some(node);
        Ok(())
    }

    /// The root-to-`id` node ids.
    fn path_to(&self, id: usize) -> Vec<usize> {
        let mut path = vec![id];
        while let Some((parent, _)) = self.nodes[path[path.len() - 1]].parent {
            path.push(parent);
        }
        path.reverse();
        path
    }

    /// The tree for `search.dump_trees`; `chosen` is the root candidate executed without a solution.
    fn dump(&self, chosen: Option<usize>) -> TreeDump {
        let a = self.action_dim();
        let nodes = self
            .nodes
            .iter()
            .enumerate()
            .map(|(id, node)| {
                let edge = node.parent.map(|(p, c)| &self.nodes[p].candidates[c]);
                DumpedNode {
                    id,
                    parent: node.parent.map(|(p, _)| p),
                    candidate: node.parent.map(|(_, c)| c),
                    depth: node.depth,
                    prior: edge.map_or(1.0, |e| e.prior),
                    distance: edge.map_or(0.0, |e| e.distance),
                    visits: node.visits,
                    value_sum: node.value_sum,
                    rollout_value: node.leaf_value,
                    terminal: node.terminal,
                    success: node.reached_success,
                    edge_actions: edge.map_or(Vec::new(), |e| e.actions[..node.edge_steps as usize * a].to_vec()),
                    unexpanded: node.candidates.iter().filter(|c| c.child.is_none()).count(),
                }
            })
            .collect();
        let executed = chosen.and_then(|c| self.nodes[0].candidates[c].child).map(|child| vec![0, child]);
        TreeDump {
            nodes,
            solution: self.solution_node.map(|n| self.path_to(n)),
            executed,
            root_vla_chunk: self.nodes[0].vla_chunk.clone(),
            action_dim: a,
        }
    }

    /// The root candidate to execute without a solution, by visit counts with
    /// temperature; `None` when no child was visited.
    fn root_choice(&mut self) -> Option<usize> {
        let root = &self.nodes[0];
        let visits: Vec<f64> =
            root.candidates.iter().map(|c| c.child.map_or(0.0, |child| self.nodes[child].visits as f64)).collect();
        if visits.iter().all(|v| *v == 0.0) {
            None
        } else if self.settings.temperature <= 0.0 {
            // Most visited; ties go to the higher prior, then the lower index.
            (0..visits.len()).max_by(|&x, &y| {
                visits[x]
                    .total_cmp(&visits[y])
                    .then(root.candidates[x].prior.total_cmp(&root.candidates[y].prior))
                    .then(y.cmp(&x))
            })
        } else {
            // (n / max n)^(1/T): without the division, n^(1/T) overflows for T below about 0.008.
            let most = visits.iter().cloned().fold(0.0, f64::max);
            let weights: Vec<f64> = visits.iter().map(|v| (v / most).powf(1.0 / self.settings.temperature)).collect();
            Some(sampling::sample_index(&weights, self.rng))
        }
    }

    /// The first `chunk_steps` actions of root candidate `chosen` (the VLA's chunk if none).
    fn root_actions(&self, chosen: Option<usize>) -> Vec<f32> {
        let root = &self.nodes[0];
        let take = self.settings.chunk_steps as usize * self.action_dim();
        let chunk = match chosen {
            Some(i) => &root.candidates[i].actions,
            None => &root.vla_chunk,
        };
        chunk[..take.min(chunk.len())].to_vec()
    }

    /// The subtree under root candidate `chosen`, renumbered with its root at 0;
    /// `None` if that child has no candidates to search from.
    fn subtree(&self, chosen: usize) -> Option<CarriedTree> {
        let top = self.nodes[0].candidates[chosen].child?;
        if self.nodes[top].terminal || self.nodes[top].candidates.is_empty() {
            return None;
        }
        // Breadth first, so that every parent is numbered before its children.
        let mut order = vec![top];
        let mut renumbered = std::collections::HashMap::from([(top, 0usize)]);
        let mut next = 0;
        while next < order.len() {
            for c in &self.nodes[order[next]].candidates {
                if let Some(child) = c.child {
                    renumbered.insert(child, order.len());
                    order.push(child);
                }
            }
            next += 1;
        }
        let nodes = order
            .iter()
            .map(|&old| {
                let mut node = self.nodes[old].clone();
                node.depth -= 1;
                node.parent = node.parent.filter(|_| old != top).map(|(p, c)| (renumbered[&p], c));
                for c in &mut node.candidates {
                    c.child = c.child.map(|child| renumbered[&child]);
                }
                if old == top {
                    // The new root: its edge is now the past.
                    (node.edge_reward, node.edge_steps) = (0.0, 0);
                }
                node
            })
            .collect();
        Some(CarriedTree { nodes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::library::Normalization;
    use crate::testing::{ConstantVla, LineWorld, Puct, L2};
    use std::collections::HashMap;
    use vlaps_plugin_api::ChunkShape;
    use vlaps_plugin_api::WorldModel;

    const SHAPE: ChunkShape = ChunkShape { steps: 2, action_dim: 1 };

    /// Library chunks move by 0.1, 0.2, ..., 0.8 per step.
    fn library() -> ChunkLibrary {
        let data: Vec<f32> = (1..=8).flat_map(|i| [i as f32 / 10.0; 2]).collect();
        ChunkLibrary::new(SHAPE, data, Normalization::Identity, "test".into()).unwrap()
    }

    fn settings() -> SearchSettings {
        SearchSettings {
            iterations: 40,
            candidates: 4,
            max_depth: 5,
            max_rollout_steps: 0,
            chunk_steps: 2,
            ..SearchSettings::default()
        }
    }

    struct Fixture {
        world: LineWorld,
        vla: ConstantVla,
        distance: L2,
        selection: Puct,
        library: ChunkLibrary,
    }

    fn fixture(goal: Option<f64>) -> Fixture {
        Fixture {
            world: LineWorld::new(goal, 1),
            vla: ConstantVla { chunk: vec![0.3, 0.3], shape: SHAPE },
            distance: L2,
            selection: Puct,
            library: library(),
        }
    }

    impl Fixture {
        /// Hands `run` the search's parts over this fixture's world and `copies - 1` clones of it.
        fn with_parts<R>(&mut self, copies: usize, run: impl FnOnce(SearchParts<'_, '_>) -> R) -> R {
            let mut clones: Vec<LineWorld> = (1..copies).map(|_| self.world.clone()).collect();
            let all = std::iter::once(&mut self.world).chain(clones.iter_mut()).map(|w| w as &mut dyn WorldModel);
            let mut worlds = Worlds::new(all.collect(), Vec::new()).unwrap();
            let mut policy = Policy::new(&mut self.vla, false).unwrap();
            run(SearchParts {
                worlds: &mut worlds,
                policy: &mut policy,
                distance: &self.distance,
                selection: &self.selection,
                library: &self.library,
            })
        }
    }

    /// Runs `iterations` of a tree by hand and hands it to `inspect`.
    fn with_tree(f: &mut Fixture, settings: &SearchSettings, iterations: u32, inspect: impl FnOnce(&mut Tree)) {
        f.with_parts(1, |parts| {
            let mut rng = Rng::new(9);
            let mut tree = Tree::new(parts, settings, &mut rng, None, None, None);
            tree.nodes.push(Node::new(0.0f64.to_le_bytes().to_vec(), 0, None, 9));
            tree.set_candidates(0, vec![0.3, 0.3]).unwrap();
            for _ in 0..iterations {
                tree.iterate(1, 1, "go right").unwrap();
            }
            inspect(&mut tree);
        })
    }

    fn position(state: &[u8]) -> f64 {
        f64::from_le_bytes(state.try_into().unwrap())
    }

    #[test]
    fn candidates_include_the_vla_chunk_with_the_largest_prior() {
        let mut f = fixture(None);
        with_tree(&mut f, &settings(), 0, |tree| {
            let root = &tree.nodes[0];
            assert_eq!(root.candidates.len(), 4);
            assert_eq!(root.candidates[0].actions, vec![0.3, 0.3]);
            // psi = (1 - 0.1) softmax(-5 d) + 0.1 / 4 over the candidates' distances.
            let distances: Vec<f64> = root
                .candidates
                .iter()
                .map(|c| c.actions.iter().map(|a| ((a - 0.3) as f64).powi(2)).sum::<f64>().sqrt())
                .collect();
            let expected = sampling::epsilon_softmax(&distances, 5.0, 0.1);
            for (c, p) in root.candidates.iter().zip(expected) {
                assert!((c.prior - p).abs() < 1e-9, "{} vs {p}", c.prior);
            }
            assert_eq!(root.expansion_order[0], 0, "the VLA chunk (distance 0) expands first");
            let mut drawn: Vec<_> = root.candidates[1..].iter().map(|c| (c.actions[0] * 10.0).round() as i32).collect();
            drawn.sort();
            drawn.dedup();
            assert_eq!(drawn.len(), 3, "library chunks are drawn without replacement");
        });
    }

    #[test]
    fn each_child_belongs_to_its_candidate_index() {
        let mut f = fixture(None);
        let mut s = settings();
        s.expansions_per_iteration = 3;
        with_tree(&mut f, &s, 30, |tree| {
            let mut checked = 0;
            for (id, node) in tree.nodes.iter().enumerate() {
                for (i, candidate) in node.candidates.iter().enumerate() {
                    let Some(child) = candidate.child else { continue };
                    assert_eq!(tree.nodes[child].parent, Some((id, i)));
                    let moved = position(&tree.nodes[child].state) - position(&node.state);
                    let expected: f32 = candidate.actions.iter().sum();
                    assert!((moved - expected as f64).abs() < 1e-6, "child {child} of candidate {i}");
                    checked += 1;
                }
                // Children were created in descending prior order.
                let created: Vec<usize> = node.expansion_order[..node.expanded].to_vec();
                let priors: Vec<f64> = created.iter().map(|&i| node.candidates[i].prior).collect();
                assert!(priors.windows(2).all(|w| w[0] >= w[1]), "{priors:?}");
            }
            assert!(checked > 20);
            // Visits add up: each iteration backs up one value per new child or leaf.
            let root = &tree.nodes[0];
            let child_visits: u32 = root.candidates.iter().filter_map(|c| c.child).map(|c| tree.nodes[c].visits).sum();
            assert_eq!(child_visits, root.visits);
        });
    }

    #[test]
    fn backup_discounts_by_steps_per_edge() {
        let mut f = fixture(None);
        let mut s = settings();
        s.gamma = 0.5;
        with_tree(&mut f, &s, 0, |tree| {
            // root -> a (reward 0.25, 2 steps) -> b (reward 1, 1 step)
            for (parent, reward, steps) in [(0usize, 0.25, 2u32), (1, 1.0, 1)] {
                let mut node = tree.nodes[parent].clone();
                node.parent = Some((parent, 0));
                node.edge_reward = reward;
                node.edge_steps = steps;
                tree.nodes.push(node);
            }
            tree.nodes[0].visits = 0;
            tree.backup(2, 0.8);
            // b: 1 + 0.5^1 * 0.8 = 1.4; a: 0.25 + 0.5^2 * 1.4 = 0.6; root: 0 + 1 * 0.6.
            assert!((tree.nodes[2].value_sum - 1.4).abs() < 1e-12);
            assert!((tree.nodes[1].value_sum - 0.6).abs() < 1e-12);
            assert!((tree.nodes[0].value_sum - 0.6).abs() < 1e-12);
            assert_eq!([tree.nodes[0].visits, tree.nodes[1].visits, tree.nodes[2].visits], [1, 1, 1]);
        });
    }

    #[test]
    fn a_tiny_root_temperature_still_takes_the_most_visited_chunk() {
        let mut f = fixture(None);
        let mut s = settings();
        s.temperature = 0.001; // (n)^(1/T) would overflow to inf for every candidate
        with_tree(&mut f, &s, 40, |tree| {
            let root = &tree.nodes[0];
            let visits: Vec<u32> =
                root.candidates.iter().map(|c| c.child.map_or(0, |id| tree.nodes[id].visits)).collect();
            let most = (0..visits.len()).max_by_key(|&i| (visits[i], std::cmp::Reverse(i))).unwrap();
            let expected = root.candidates[most].actions.clone();
            for _ in 0..20 {
                let chosen = tree.root_choice();
                assert_eq!(tree.root_actions(chosen), expected, "visits {visits:?}");
            }
        });
    }

    /// One whole search on `f` from position 0.
    fn search_on(f: &mut Fixture, seed: u64, dump_tree: bool) -> Decision {
        search_within(f, &settings(), seed, dump_tree, DecisionBudget::default())
    }

    fn search_within(
        f: &mut Fixture,
        s: &SearchSettings,
        seed: u64,
        dump_tree: bool,
        budget: DecisionBudget,
    ) -> Decision {
        f.with_parts(1, |parts| {
            search(parts, s, 0.0f64.to_le_bytes().to_vec(), None, &mut Rng::new(seed), budget, dump_tree).unwrap()
        })
    }

    #[test]
    fn a_simulated_success_returns_the_whole_plan() {
        let decision = search_on(&mut fixture(Some(1.5)), 1, false);
        assert!(decision.solved);
        let reached: f32 = decision.actions.iter().sum();
        assert!(reached as f64 >= 1.5, "plan reaches {reached}");
        // Executing it in a fresh world succeeds on its last action.
        let mut world = LineWorld::new(Some(1.5), 1);
        let outcome = world.step(&decision.actions).unwrap();
        assert!(outcome.success);
        assert_eq!(outcome.steps_executed as usize, decision.actions.len());
    }

    #[test]
    fn a_success_beyond_the_steps_left_is_not_taken() {
        let unlimited = search_on(&mut fixture(Some(1.5)), 1, false);
        assert!(unlimited.solved);
        let shortest = unlimited.actions.len() as u32;
        assert!(shortest > 1);
        // The same search, one step short of that plan: whatever it returns fits.
        let budget = |left| DecisionBudget { steps_left: Some(left), ..DecisionBudget::default() };
        let short = search_within(&mut fixture(Some(1.5)), &settings(), 1, false, budget(shortest - 1));
        assert!(!short.solved || (short.actions.len() as u32) < shortest, "a plan of {} steps", short.actions.len());
        // No chunk moves 1.5 in one step: nothing is solved and the budget is spent.
        let one = search_within(&mut fixture(Some(1.5)), &settings(), 1, false, budget(1));
        assert!(!one.solved);
        assert_eq!(one.stats.iterations, settings().iterations);
    }

    #[test]
    fn rollouts_stop_at_the_steps_the_episode_has_left() {
        // No goal: nothing is solved, so every rollout plays to its limit.
        let s = SearchSettings { max_rollout_steps: 6, ..settings() };
        let run = |steps_left| {
            let budget = DecisionBudget { steps_left, ..DecisionBudget::default() };
            search_within(&mut fixture(None), &s, 1, false, budget)
        };
        let free = run(None);
        let roomy = run(Some(2 * s.max_depth + s.max_rollout_steps));
        let cut = run(Some(3));
        for decision in [&roomy, &cut] {
            assert_eq!(
                (&decision.actions, decision.stats.nodes, decision.stats.iterations),
                (&free.actions, free.stats.nodes, free.stats.iterations),
                "the limit saves steps and changes no choice"
            );
        }
        assert_eq!(roomy.stats.sim_steps, free.stats.sim_steps);
        // Two steps per edge; of 3 steps left, the root's 4 children roll out
        // 1 step each, and deeper nodes none.
        assert_eq!(cut.stats.sim_steps, 2 * (cut.stats.nodes as u64 - 1) + 4);
    }

    #[test]
    fn without_success_the_most_visited_root_chunk_is_returned_and_runs_repeat() {
        let run = |seed: u64| search_on(&mut fixture(None), seed, false);
        let a = run(3);
        assert!(!a.solved);
        assert_eq!(a.stats.iterations, 40);
        // With Q = 0, visits follow the prior, whose largest share is the VLA chunk's.
        assert_eq!(a.actions, vec![0.3, 0.3]);
        assert_eq!(a.actions, run(3).actions);
        assert_eq!(a.stats.nodes, run(3).stats.nodes);
    }

    /// The dump's paths, read edge by edge, are what the decision executes.
    fn path_actions(tree: &TreeDump, path: &[usize]) -> Vec<f32> {
        path[1..].iter().flat_map(|&id| tree.nodes[id].edge_actions.clone()).collect()
    }

    #[test]
    fn a_dumped_tree_is_the_searched_one() {
        for (goal, solved) in [(Some(1.5), true), (None, false)] {
            let mut f = fixture(goal);
            let decision = search_on(&mut f, 1, true);
            assert_eq!(decision.solved, solved);
            let tree = decision.tree.expect("asked for");
            assert_eq!(tree.nodes.len(), decision.stats.nodes);
            assert_eq!(
                (tree.nodes[0].parent, tree.nodes[0].depth, tree.root_vla_chunk.clone()),
                (None, 0, vec![0.3, 0.3])
            );
            for node in &tree.nodes[1..] {
                let parent = &tree.nodes[node.parent.unwrap()];
                assert_eq!(node.depth, parent.depth + 1);
                assert!(node.id > parent.id, "parents are numbered first");
                // The LineWorld moves by each action: the edge's actions are the candidate's chunk.
                assert_eq!(node.edge_actions.len(), 2 * tree.action_dim);
            }
            for node in &tree.nodes {
                let children: Vec<&DumpedNode> = tree.nodes.iter().filter(|c| c.parent == Some(node.id)).collect();
                assert!(children.iter().map(|c| c.visits).sum::<u32>() <= node.visits);
                assert!(children.iter().map(|c| c.prior).sum::<f64>() <= 1.0 + 1e-12);
                // The VLA's own chunk (candidate 0) is at distance 0.
                assert!(children.iter().all(|c| c.candidate != Some(0) || c.distance == 0.0));
                assert!(children.iter().all(|c| c.distance >= 0.0 && c.prior > 0.0));
            }
            assert!(tree.nodes[0].visits <= decision.stats.iterations);
            match (&tree.solution, &tree.executed) {
                (Some(solution), None) => {
                    let last = &tree.nodes[*solution.last().unwrap()];
                    assert!(last.success);
                    assert!(decision.actions.starts_with(&path_actions(&tree, solution)));
                }
                (None, Some(executed)) => {
                    assert_eq!(executed.len(), 2);
                    assert_eq!(path_actions(&tree, executed), decision.actions);
                    assert!(tree.nodes.iter().all(|n| !n.success));
                }
                paths => panic!("a decision is solved or executes a root child: {paths:?}"),
            }
        }
        assert!(search_on(&mut fixture(None), 1, false).tree.is_none());
    }

    #[test]
    fn a_batch_selects_distinct_leaves_under_the_virtual_loss() {
        let mut f = fixture(None);
        let s = SearchSettings { max_rollout_steps: 4, ..settings() };
        with_tree(&mut f, &s, 0, |tree| {
            assert_eq!(tree.iterate(3, 10, "go right").unwrap(), 3);
            let root = &tree.nodes[0];
            assert_eq!((root.expanded, tree.nodes.len()), (3, 4), "three root candidates in one batch");
            assert_eq!(root.visits, 3);
            assert!(tree.nodes.iter().all(|n| n.virtual_visits == 0), "virtual visits are gone after the batch");
            // One query for the three children, then one for the three rollouts'
            // second chunk (rollouts of 4 steps, 2 per chunk).
            assert_eq!(tree.parts.policy.batch_sizes.get(&3), Some(&2), "{:?}", tree.parts.policy.batch_sizes);
        });
    }

    #[test]
    fn a_fully_taken_node_ends_the_batch_early() {
        let mut f = fixture(None);
        with_tree(&mut f, &settings(), 0, |tree| {
            // Four candidates: a batch of six takes all four, then meets their pending children.
            assert_eq!(tree.iterate(6, 10, "go right").unwrap(), 4);
            assert_eq!(tree.iterate(6, 10, "go right").unwrap(), 6, "nothing is pending at a batch's start");
            assert_eq!(tree.iterate(6, 2, "go right").unwrap(), 2, "the iteration budget bounds a batch");
        });
    }

    #[test]
    fn a_selection_ending_at_a_terminal_leaf_fills_no_slot_of_the_batch() {
        // Every child reaches the goal, so every child is terminal.
        let mut f = fixture(Some(0.15));
        let s = SearchSettings { stop_on_success: false, ..settings() };
        with_tree(&mut f, &s, 0, |tree| {
            assert_eq!(tree.iterate(4, 10, "go right").unwrap(), 4, "four root children, one batch");
            let nodes = tree.nodes.len();
            // Now every selection ends at a terminal child: the batch goes on to the iteration budget.
            assert_eq!(tree.iterate(4, 10, "go right").unwrap(), 10);
            assert_eq!(tree.nodes.len(), nodes, "nothing expanded");
            assert_eq!(tree.nodes[0].visits, 14);
        });
    }

    /// Every node's candidates, keyed by its path of candidate indices from the root.
    fn candidates_by_path(s: &SearchSettings, leaves: usize) -> HashMap<Vec<usize>, Vec<Vec<f32>>> {
        let mut found = HashMap::new();
        with_tree(&mut fixture(None), s, 0, |tree| {
            for _ in 0..30 {
                tree.iterate(leaves, leaves as u32, "go right").unwrap();
            }
            for id in 0..tree.nodes.len() {
                let path: Vec<usize> = tree.path_to(id)[1..].iter().map(|&n| tree.nodes[n].parent.unwrap().1).collect();
                found.insert(path, tree.nodes[id].candidates.iter().map(|c| c.actions.clone()).collect());
            }
        });
        found
    }

    #[test]
    fn a_nodes_draws_depend_on_its_path_not_on_the_rest_of_the_search() {
        // Rollouts (which query the VLA and so used to take seeds from the
        // draws' stream) and batching change which nodes the tree grows in
        // which order; the nodes both trees have drew the same candidates.
        let base = candidates_by_path(&settings(), 1);
        let rollouts = candidates_by_path(&SearchSettings { max_rollout_steps: 6, ..settings() }, 1);
        let uniform = SearchSettings { max_rollout_steps: 6, rollout: RolloutPolicy::Uniform, ..settings() };
        for other in [rollouts, candidates_by_path(&settings(), 3), candidates_by_path(&uniform, 1)] {
            let shared: Vec<&Vec<usize>> = base.keys().filter(|path| other.contains_key(*path)).collect();
            assert!(shared.len() > 10, "{} nodes in common", shared.len());
            for path in shared {
                assert_eq!(base[path], other[path], "node {path:?}");
            }
        }
    }

    #[test]
    fn world_copies_change_nothing_the_search_finds() {
        let run = |copies: usize, seed: u64| {
            let s = SearchSettings { parallel_leaves: 3, max_rollout_steps: 6, max_depth: 8, ..settings() };
            let d = fixture(Some(4.0)).with_parts(copies, |parts| {
                let start = 0.0f64.to_le_bytes().to_vec();
                search(parts, &s, start, None, &mut Rng::new(seed), DecisionBudget::default(), false).unwrap()
            });
            (d.actions, d.solved, d.stats.nodes, d.stats.sim_steps, d.stats.vla_calls, d.stats.iterations)
        };
        // A seed whose search reaches the goal, so that the plan is compared too.
        let seed = (0..20).find(|&seed| run(1, seed).1).expect("some seed reaches the goal");
        let one = run(1, seed);
        assert_eq!(one, run(2, seed));
        assert_eq!(one, run(3, seed));
    }

    #[test]
    fn the_carried_subtree_is_rooted_at_the_executed_child() {
        let mut f = fixture(None);
        let s = SearchSettings { reuse_tree: true, ..settings() };
        with_tree(&mut f, &s, 30, |tree| {
            let chosen = tree.root_choice().unwrap();
            let child = tree.nodes[0].candidates[chosen].child.unwrap();
            let carried = tree.subtree(chosen).unwrap();
            let root = &carried.nodes[0];
            assert_eq!((root.parent, root.depth, root.visits), (None, 0, tree.nodes[child].visits));
            assert_eq!(root.state, tree.nodes[child].state);
            // Every carried child points back at its renumbered parent, one level deeper.
            for (id, node) in carried.nodes.iter().enumerate() {
                for (i, c) in node.candidates.iter().enumerate() {
                    if let Some(c) = c.child {
                        assert_eq!(carried.nodes[c].parent, Some((id, i)));
                        assert_eq!(carried.nodes[c].depth, node.depth + 1);
                    }
                }
            }
        });
    }
}
