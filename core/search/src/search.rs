//! One VLAPS decision (paper section IV): a thin loop of selection, expansion,
//! rollouts and backup over a [`Tree`], run on the plugins and a budget.

use std::time::{Duration, Instant};

use serde::Serialize;
use vlaps_plugin_api::{ChildStats, ChunkDistance, Observation, SelectionRule};

use crate::candidates;
use crate::components::{Policy, SearchError};
use crate::library::ChunkLibrary;
use crate::rng::Rng;
use crate::sampling;
use crate::settings::{LeafValue, RolloutPolicy, SearchSettings};
use crate::tree::{stream, Node, Stream, Tree, TreeDump, ValueMeaning};
use crate::worlds::{Observe, WorldJob, Worlds};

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
    pub carry: Option<Tree>,
    /// The tree as the search left it, when `search` was asked for it.
    pub tree: Option<TreeDump>,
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
    carried: Option<Tree>,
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
    let mut search = Search::new(parts, settings, rng, decision_deadline, sim_step_cap, budget.steps_left);
    search.keep_observations = dump_tree;
    let mut stats = SearchStats::default();
    match carried {
        Some(carried) if carried.nodes[0].state == root_state => {
            stats.reused_visits = carried.nodes[0].visits;
            search.tree = carried;
        }
        carried => {
            stats.reuse_rejected = carried.is_some();
            let seed = search.rng.next_u64();
            let observation = search.parts.worlds.observe_at(&root_state)?;
            let mut root = Node::new(root_state, 0, None, seed);
            if dump_tree {
                root.observed = observation.vectors.clone();
            }
            let vla_seed = stream(seed, Stream::Vla).next_u64();
            let vla_chunk = search.vla_chunks(vec![observation], &instruction, vla_seed)?.remove(0);
            search.tree.nodes.push(root);
            search.set_candidates(0, vla_chunk)?;
        }
    }

    while stats.iterations < settings.iterations && !search.out_of_budget() && !search.solved() {
        let leaves = settings.parallel_leaves.max(1) as usize;
        stats.iterations += search.iterate(leaves, settings.iterations - stats.iterations, &instruction)?;
    }

    stats.nodes = search.tree.nodes.len();
    stats.max_depth = search.tree.nodes.iter().map(|n| n.depth).max().unwrap_or(0);
    stats.vla_calls = search.parts.policy.calls - vla_calls_before;
    stats.sim_steps = search.parts.worlds.steps() - sim_steps_before;
    stats.elapsed_s = start.elapsed().as_secs_f64();
    stats.plans_verified = search.verification.plans_verified;
    stats.plans_refused = search.verification.plans_refused;
    stats.verify_steps = search.verification.verify_steps;
    let a = search.action_dim();
    let (actions, solved, carry, chosen) = match search.solution.take() {
        Some(plan) => (plan, true, None, None),
        None => {
            let chosen = search.root_choice();
            let actions = search.tree.root_actions(chosen, settings.steps_per_edge as usize * a);
            let carry = chosen.filter(|_| settings.reuse_tree).and_then(|i| search.tree.subtree(i));
            (actions, false, carry, chosen)
        }
    };
    let meaning = ValueMeaning { instruction, gamma: settings.gamma };
    let tree = dump_tree.then(|| search.tree.dump(chosen, search.solution_node, a, meaning));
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

struct Search<'p, 'a, 'b> {
    parts: SearchParts<'a, 'b>,
    settings: &'p SearchSettings,
    /// The episode's stream: a fresh root's seed and the root choice's draw.
    rng: &'p mut Rng,
    tree: Tree,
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
    /// Nodes keep their observations' state vectors, for the dumped tree.
    keep_observations: bool,
}

impl<'p, 'a, 'b> Search<'p, 'a, 'b> {
    fn new(
        parts: SearchParts<'a, 'b>,
        settings: &'p SearchSettings,
        rng: &'p mut Rng,
        deadline: Option<Instant>,
        sim_step_cap: Option<u64>,
        steps_left: Option<u32>,
    ) -> Self {
        let verification = SearchStats::default();
        Search {
            parts,
            settings,
            rng,
            tree: Tree::new(),
            solution: None,
            solution_node: None,
            deadline,
            sim_step_cap,
            steps_left,
            verification,
            keep_observations: false,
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
        let node_seed = self.tree.nodes[id].seed;
        let (candidates, order) =
            candidates::draw(self.settings, self.parts.library, self.parts.distance, node_seed, &vla_chunk)?;
        let node = &mut self.tree.nodes[id];
        node.vla_chunk = vla_chunk;
        node.candidates = candidates;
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
                    self.tree.add_virtual_loss(node, self.settings.virtual_loss as i64);
                    expand.push((node, candidates));
                }
                Selected::Collision => break,
            }
            selections += 1;
        }
        if !expand.is_empty() {
            let result = self.expand(&expand, instruction);
            for &(node, _) in &expand {
                self.tree.add_virtual_loss(node, -(self.settings.virtual_loss as i64));
            }
            result?;
        }
        Ok(selections)
    }

    fn select_leaf(&mut self) -> Result<Selected, SearchError> {
        let mut id = 0;
        loop {
            let node = &self.tree.nodes[id];
            if node.terminal || node.depth >= self.settings.max_depth || node.candidates.is_empty() {
                self.tree.backup(id, node.leaf_value, self.settings.gamma);
                return Ok(Selected::BackedUp);
            }
            if node.expanded < node.candidates.len() {
                let end =
                    (node.expanded + self.settings.expansions_per_iteration.max(1) as usize).min(node.candidates.len());
                let candidates = node.expansion_order[node.expanded..end].to_vec();
                self.tree.nodes[id].expanded = end;
                return Ok(Selected::Expand { node: id, candidates });
            }
            if node.candidates.iter().any(|c| c.child.is_none()) {
                return Ok(Selected::Collision);
            }
            id = self.select(id)?;
        }
    }

    fn select(&self, id: usize) -> Result<usize, SearchError> {
        let node = &self.tree.nodes[id];
        let stats: Vec<ChildStats> = node
            .candidates
            .iter()
            .map(|c| {
                let child = &self.tree.nodes[c.child.expect("select runs on fully expanded nodes")];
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

    /// Makes the children of every selected leaf on the world copies, asks the
    /// VLA for all of them in one query, rolls them out in lockstep, and backs
    /// them up in batch order.
    fn expand(&mut self, leaves: &[(usize, Vec<usize>)], instruction: &str) -> Result<(), SearchError> {
        let (mut children, observations) = self.simulate_edges(leaves)?;
        if !self.solved() {
            self.start_rollouts(&mut children, observations, instruction)?;
            self.rollouts(&mut children, instruction)?;
        }
        self.back_up(&children);
        Ok(())
    }

    /// Steps every chosen candidate's chunk from its parent's state, all at
    /// once, and adds the children to the tree; a simulated success is offered
    /// as a solution. Returns the children and the observations of those that
    /// are not terminal.
    fn simulate_edges(
        &mut self,
        leaves: &[(usize, Vec<usize>)],
    ) -> Result<(Vec<NewChild>, Vec<Observation>), SearchError> {
        let take = self.settings.steps_per_edge as usize * self.action_dim();
        let mut jobs = Vec::new();
        for (parent, candidates) in leaves {
            for &candidate in candidates {
                let actions = &self.tree.nodes[*parent].candidates[candidate].actions;
                let job = WorldJob {
                    line: self.tree.nodes.len() + jobs.len(),
                    state: self.tree.nodes[*parent].state.clone(),
                    actions: actions[..take.min(actions.len())].to_vec(),
                    observe: Observe::Always,
                };
                jobs.push((jobs.len(), job));
            }
        }
        let made = self.parts.worlds.run(jobs)?;

        let mut children = Vec::with_capacity(made.len());
        let mut observations = Vec::new();
        let edges = leaves.iter().flat_map(|(parent, candidates)| candidates.iter().map(move |&c| (*parent, c)));
        for (slot, ((parent, candidate), result)) in edges.zip(made).enumerate() {
            let id = self.tree.nodes.len();
            let seed = self.tree.nodes[parent].candidates[candidate].seed;
            let mut node = Node::new(result.state, self.tree.nodes[parent].depth + 1, Some((parent, candidate)), seed);
            node.edge_reward = result.outcome.reward;
            node.edge_steps = result.outcome.steps_executed;
            node.terminal = result.outcome.terminal || result.outcome.success;
            self.tree.nodes.push(node);
            self.tree.nodes[parent].candidates[candidate].child = Some(id);
            if result.outcome.success {
                self.offer_solution(id, self.tree.plan_to(id, self.action_dim()))?;
            }
            if let Some(observation) = result.observation.filter(|_| !self.tree.nodes[id].terminal) {
                if self.keep_observations {
                    self.tree.nodes[id].observed = observation.vectors.clone();
                }
                observations.push(observation);
            }
            children.push(NewChild { id, slot, rollout: None });
        }
        Ok((children, observations))
    }

    /// Asks the VLA, in one batch, for a chunk at every new non-terminal child;
    /// the chunk draws the child's candidates and starts its rollout. With
    /// `leaf_value = "model"`, one value query values them all instead, and
    /// no rollout plays.
    fn start_rollouts(
        &mut self,
        children: &mut [NewChild],
        observations: Vec<Observation>,
        instruction: &str,
    ) -> Result<(), SearchError> {
        let mut model_values = match self.settings.leaf_value {
            LeafValue::Model if !observations.is_empty() => {
                Some(self.parts.policy.values(&observations, instruction)?.into_iter())
            }
            _ => None,
        };
        let first = children.iter().find(|c| !self.tree.nodes[c.id].terminal);
        let mut vla_chunks = match first {
            None => Vec::new(),
            Some(first) => {
                let seed = stream(self.tree.nodes[first.id].seed, Stream::Vla).next_u64();
                self.vla_chunks(observations, instruction, seed)?
            }
        }
        .into_iter();
        for child in children.iter_mut() {
            if self.tree.nodes[child.id].terminal {
                continue;
            }
            let chunk = vla_chunks.next().expect("one chunk per observation");
            self.set_candidates(child.id, chunk.clone())?;
            let limit = self.rollout_limit(child.id);
            let mut rollout = Rollout {
                rng: stream(self.tree.nodes[child.id].seed, Stream::Rollout),
                state: self.tree.nodes[child.id].state.clone(),
                chunk: Some(chunk),
                executed: Vec::new(),
                value: 0.0,
                discount: 1.0,
                steps: 0,
                limit,
                finished: self.settings.rollout == RolloutPolicy::None || limit == 0,
            };
            if let Some(values) = &mut model_values {
                let value = values.next().expect("one value per observation");
                // A leaf with no episode steps left can reach nothing.
                rollout.value = if limit > 0 { value } else { 0.0 };
                rollout.finished = true;
            }
            child.rollout = Some(rollout);
        }
        Ok(())
    }

    /// Backs up what each child's rollout found.
    fn back_up(&mut self, children: &[NewChild]) {
        for child in children {
            match &child.rollout {
                None if self.tree.nodes[child.id].terminal => self.tree.backup(child.id, 0.0, self.settings.gamma),
                Some(rollout) if rollout.finished => {
                    self.tree.nodes[child.id].leaf_value = rollout.value;
                    self.tree.backup(child.id, rollout.value, self.settings.gamma);
                }
                // Cut short by the budget or by a solution elsewhere in the
                // batch: its value would be a guess, so it is not backed up.
                _ => {}
            }
        }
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
                let n = (s.steps_per_edge.min(rollout.limit - rollout.steps) as usize * a).min(chunk.len());
                let left = rollout.limit - rollout.steps;
                // With mixed values the state at the cut is valued too.
                let observe = match (s.leaf_value, s.rollout) {
                    (LeafValue::Mixed { .. }, RolloutPolicy::Vla) => Observe::Always,
                    (LeafValue::Mixed { .. }, _) => Observe::Reaching(left),
                    (_, RolloutPolicy::Vla) => Observe::Below(left),
                    _ => Observe::Never,
                };
                let job = WorldJob {
                    line: child.id,
                    state: std::mem::take(&mut rollout.state),
                    actions: chunk[..n].to_vec(),
                    observe,
                };
                jobs.push((child.slot, job));
                played.push(chunk);
            }
            let results = self.parts.worlds.run(jobs)?;

            let (mut waiting, mut cut) = (Vec::new(), Vec::new());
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
                    let mut plan = self.tree.plan_to(id, self.action_dim());
                    plan.extend_from_slice(&rollout.executed);
                    self.offer_solution(id, plan)?;
                }
                let at_cut = rollout.steps >= rollout.limit
                    && !(outcome.success || outcome.terminal || outcome.steps_executed == 0);
                if ended {
                    rollout.finished = true;
                }
                match result.observation {
                    Some(observation) if !ended => waiting.push((i, observation, result.finished)),
                    Some(observation) if at_cut && self.episode_goes_on(id, rollout.steps) => {
                        cut.push((i, observation))
                    }
                    _ => {}
                }
            }
            self.bootstrap(children, cut, instruction)?;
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

    /// With `leaf_value = "mixed"`: adds `weight * V` at each cut, discounted
    /// as the rollout's own rewards, to the rollouts cut in `cut`.
    fn bootstrap(
        &mut self,
        children: &mut [NewChild],
        cut: Vec<(usize, Observation)>,
        instruction: &str,
    ) -> Result<(), SearchError> {
        let LeafValue::Mixed { weight, .. } = self.settings.leaf_value else { return Ok(()) };
        if cut.is_empty() {
            return Ok(());
        }
        let (slots, observations): (Vec<usize>, Vec<Observation>) = cut.into_iter().unzip();
        for (i, value) in slots.into_iter().zip(self.parts.policy.values(&observations, instruction)?) {
            let rollout = children[i].rollout.as_mut().expect("cut rollouts exist");
            rollout.value += rollout.discount * weight * value;
        }
        Ok(())
    }

    /// The steps a rollout from `id` may play (`search.max_rollout_steps`, the
    /// mixed value's `rollout_steps`, unbounded for model values), cut to the
    /// steps the episode has left after the edges to `id`, since a success
    /// further away would be refused (`offer_solution`).
    fn rollout_limit(&self, id: usize) -> u32 {
        let max = match self.settings.leaf_value {
            LeafValue::Rollout => self.settings.max_rollout_steps,
            LeafValue::Mixed { rollout_steps, .. } => rollout_steps,
            LeafValue::Model => u32::MAX,
        };
        self.steps_left.map_or(max, |left| max.min(left.saturating_sub(self.tree.steps_to(id))))
    }

    /// Whether the episode has steps left after the edges to `id` and `played` more.
    fn episode_goes_on(&self, id: usize, played: u32) -> bool {
        self.steps_left.is_none_or(|left| self.tree.steps_to(id) + played < left)
    }

    /// Takes `plan` (from the root, reaching success on `node`'s edge or in its
    /// rollout) as the solution if it is the shortest so far, fits in the
    /// steps the episode has left and, with `search.verify`, holds on enough
    /// perturbed copies.
    fn offer_solution(&mut self, node: usize, plan: Vec<f32>) -> Result<(), SearchError> {
        self.tree.nodes[node].reached_success = true;
        if self.solution.as_ref().is_some_and(|best| plan.len() >= best.len()) {
            return Ok(());
        }
        if self.steps_left.is_some_and(|left| plan.len() > left as usize * self.action_dim()) {
            return Ok(());
        }
        if let Some(verify) = self.settings.verify {
            let mut rng = stream(self.tree.nodes[node].seed, Stream::Verify);
            let seeds: Vec<u64> = (0..verify.copies).map(|_| rng.next_u64()).collect();
            let checks =
                self.parts.worlds.replay_perturbed(&self.tree.nodes[0].state, &plan, &verify.perturbation, &seeds)?;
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

    /// The root candidate to execute without a solution, by visit counts with
    /// temperature; `None` when no child was visited.
    fn root_choice(&mut self) -> Option<usize> {
        let root = &self.tree.nodes[0];
        let visits: Vec<f64> =
            root.candidates.iter().map(|c| c.child.map_or(0.0, |child| self.tree.nodes[child].visits as f64)).collect();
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{ConstantVla, LineWorld, Puct, L2};
    use crate::tree::DumpedNode;
    use std::collections::HashMap;
    use vlaps_plugin_api::ChunkShape;
    use vlaps_plugin_api::Normalization;
    use vlaps_plugin_api::WorldModel;

    const SHAPE: ChunkShape = ChunkShape { chunk_len: 2, action_dim: 1 };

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
            steps_per_edge: 2,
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
            vla: ConstantVla { chunk: vec![0.3, 0.3], shape: SHAPE, value: None },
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

    /// Runs `iterations` of a search by hand and hands it to `inspect`.
    fn with_search(f: &mut Fixture, settings: &SearchSettings, iterations: u32, inspect: impl FnOnce(&mut Search)) {
        f.with_parts(1, |parts| {
            let mut rng = Rng::new(9);
            let mut search = Search::new(parts, settings, &mut rng, None, None, None);
            search.tree.nodes.push(Node::new(0.0f64.to_le_bytes().to_vec(), 0, None, 9));
            search.set_candidates(0, vec![0.3, 0.3]).unwrap();
            for _ in 0..iterations {
                search.iterate(1, 1, "go right").unwrap();
            }
            inspect(&mut search);
        })
    }

    fn position(state: &[u8]) -> f64 {
        f64::from_le_bytes(state.try_into().unwrap())
    }

    #[test]
    fn candidates_include_the_vla_chunk_with_the_largest_prior() {
        let mut f = fixture(None);
        with_search(&mut f, &settings(), 0, |search| {
            let tree = &search.tree;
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
        with_search(&mut f, &s, 30, |search| {
            let tree = &search.tree;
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
    fn a_tiny_root_temperature_still_takes_the_most_visited_chunk() {
        let mut f = fixture(None);
        let mut s = settings();
        s.temperature = 0.001; // (n)^(1/T) would overflow to inf for every candidate
        with_search(&mut f, &s, 40, |search| {
            let root = &search.tree.nodes[0];
            let visits: Vec<u32> =
                root.candidates.iter().map(|c| c.child.map_or(0, |id| search.tree.nodes[id].visits)).collect();
            let most = (0..visits.len()).max_by_key(|&i| (visits[i], std::cmp::Reverse(i))).unwrap();
            let expected = root.candidates[most].actions.clone();
            for _ in 0..20 {
                let chosen = search.root_choice();
                assert_eq!(search.tree.root_actions(chosen, 2), expected, "visits {visits:?}");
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
            // What a value is learned from: each node's observation and what its returns mean.
            assert_eq!((tree.instruction.as_str(), tree.gamma), ("go right", 1.0));
            for node in &tree.nodes {
                match node.terminal {
                    true => assert!(node.observation.is_empty()),
                    false => assert!((node.observation["position"][0] - line_position(&tree, node.id)).abs() < 1e-5),
                }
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
        with_search(&mut f, &s, 0, |search| {
            assert_eq!(search.iterate(3, 10, "go right").unwrap(), 3);
            let root = &search.tree.nodes[0];
            assert_eq!((root.expanded, search.tree.nodes.len()), (3, 4), "three root candidates in one batch");
            assert_eq!(root.visits, 3);
            assert!(search.tree.nodes.iter().all(|n| n.virtual_visits == 0), "virtual visits are gone after the batch");
            // One query for the three children, then one for the three rollouts'
            // second chunk (rollouts of 4 steps, 2 per chunk).
            assert_eq!(search.parts.policy.batch_sizes.get(&3), Some(&2), "{:?}", search.parts.policy.batch_sizes);
        });
    }

    #[test]
    fn a_fully_taken_node_ends_the_batch_early() {
        let mut f = fixture(None);
        with_search(&mut f, &settings(), 0, |search| {
            // Four candidates: a batch of six takes all four, then meets their pending children.
            assert_eq!(search.iterate(6, 10, "go right").unwrap(), 4);
            assert_eq!(search.iterate(6, 10, "go right").unwrap(), 6, "nothing is pending at a batch's start");
            assert_eq!(search.iterate(6, 2, "go right").unwrap(), 2, "the iteration budget bounds a batch");
        });
    }

    #[test]
    fn a_selection_ending_at_a_terminal_leaf_fills_no_slot_of_the_batch() {
        // Every child reaches the goal, so every child is terminal.
        let mut f = fixture(Some(0.15));
        let s = SearchSettings { stop_on_success: false, ..settings() };
        with_search(&mut f, &s, 0, |search| {
            assert_eq!(search.iterate(4, 10, "go right").unwrap(), 4, "four root children, one batch");
            let nodes = search.tree.nodes.len();
            // Now every selection ends at a terminal child: the batch goes on to the iteration budget.
            assert_eq!(search.iterate(4, 10, "go right").unwrap(), 10);
            assert_eq!(search.tree.nodes.len(), nodes, "nothing expanded");
            assert_eq!(search.tree.nodes[0].visits, 14);
        });
    }

    /// Every node's candidates, keyed by its path of candidate indices from the root.
    fn candidates_by_path(s: &SearchSettings, leaves: usize) -> HashMap<Vec<usize>, Vec<Vec<f32>>> {
        let mut found = HashMap::new();
        with_search(&mut fixture(None), s, 0, |search| {
            for _ in 0..30 {
                search.iterate(leaves, leaves as u32, "go right").unwrap();
            }
            for id in 0..search.tree.nodes.len() {
                let path: Vec<usize> =
                    search.tree.path_to(id)[1..].iter().map(|&n| search.tree.nodes[n].parent.unwrap().1).collect();
                found.insert(path, search.tree.nodes[id].candidates.iter().map(|c| c.actions.clone()).collect());
            }
        });
        found
    }

    #[test]
    fn a_nodes_draws_depend_on_its_path_not_on_the_rest_of_the_search() {
        // Rollouts (which query the VLA: seeds taken from the draws' stream
        // would shift it) and batching change which nodes the tree grows in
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
        with_search(&mut f, &s, 30, |search| {
            let chosen = search.root_choice().unwrap();
            let child = search.tree.nodes[0].candidates[chosen].child.unwrap();
            let carried = search.tree.subtree(chosen).unwrap();
            let root = &carried.nodes[0];
            assert_eq!((root.parent, root.depth, root.visits), (None, 0, search.tree.nodes[child].visits));
            assert_eq!(root.state, search.tree.nodes[child].state);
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

    /// Where the LineWorld is at dumped node `id`: the sum of the edge actions from the root.
    fn line_position(tree: &TreeDump, id: usize) -> f32 {
        let mut position = 0.0;
        let mut at = Some(id);
        while let Some(node) = at.map(|i| &tree.nodes[i]) {
            position += node.edge_actions.iter().sum::<f32>();
            at = node.parent;
        }
        position
    }

    /// V = position / 2, clamped to [0, 1].
    fn half_position(o: &Observation) -> f32 {
        (o.vector("position").unwrap()[0] / 2.0).clamp(0.0, 1.0)
    }

    fn valued_fixture(goal: Option<f64>) -> Fixture {
        let mut f = fixture(goal);
        f.vla.value = Some(half_position);
        f
    }

    #[test]
    fn model_leaves_simulate_their_edges_and_no_rollout_step() {
        let s = SearchSettings { max_rollout_steps: 6, leaf_value: LeafValue::Model, ..settings() };
        let model = search_within(&mut valued_fixture(None), &s, 3, true, DecisionBudget::default());
        let tree = model.tree.unwrap();
        let edges: usize = tree.nodes.iter().map(|n| n.edge_actions.len()).sum();
        assert_eq!(model.stats.sim_steps, edges as u64, "every simulated step is on an edge");
        assert!(tree.nodes.len() > 20);
        // Each new child's value is V at its own state: position / 2 along its path.
        for node in tree.nodes.iter().skip(1).filter(|n| !n.terminal) {
            let position = line_position(&tree, node.id);
            assert!((node.rollout_value - (position / 2.0).clamp(0.0, 1.0) as f64).abs() < 1e-6);
        }
        let rollouts = search_within(
            &mut fixture(None),
            &SearchSettings { max_rollout_steps: 6, ..settings() },
            3,
            false,
            DecisionBudget::default(),
        );
        assert!(rollouts.stats.sim_steps > model.stats.sim_steps);
    }

    #[test]
    fn a_mixed_value_bootstraps_the_cut_rollout_with_the_weighted_value_there() {
        // One iteration: the root's VLA chunk moves the child to 0.6 in 2 steps, and
        // a rollout cut after 2 more steps (at 1.2) is valued 0 + 0.9^2 * 0.5 * V(1.2).
        let s =
            SearchSettings { leaf_value: LeafValue::Mixed { rollout_steps: 2, weight: 0.5 }, gamma: 0.9, ..settings() };
        let mut f = valued_fixture(None);
        with_search(&mut f, &s, 1, |search| {
            let child = &search.tree.nodes[1];
            assert!((position(&child.state) - 0.6).abs() < 1e-6);
            let leaf = 0.9f64.powi(2) * 0.5 * 0.6;
            assert!((child.leaf_value - leaf).abs() < 1e-6, "{} vs {leaf}", child.leaf_value);
            // Backed up through the child's 2-step edge to the root.
            let backed = 0.9f64.powi(2) * leaf;
            assert!((child.value_sum - backed).abs() < 1e-6, "{} vs {backed}", child.value_sum);
            assert!((search.tree.nodes[0].value_sum - backed).abs() < 1e-6);
            assert_eq!(search.parts.policy.value_calls, 1);
        });
        // A rollout that succeeds before the cut keeps its own return, unbootstrapped.
        let mut f = valued_fixture(Some(1.0));
        with_search(&mut f, &SearchSettings { stop_on_success: false, ..s }, 1, |search| {
            let child = &search.tree.nodes[1];
            // 0.6 -> 0.9 -> 1.2: the success comes in the rollout's first chunk,
            // whose reward is discounted from the chunk's start.
            assert!((child.leaf_value - 1.0).abs() < 1e-6, "{}", child.leaf_value);
            assert_eq!(search.parts.policy.value_calls, 0);
        });
    }

    #[test]
    fn values_outside_0_1_are_refused() {
        let mut f = fixture(None);
        f.vla.value = Some(|_| 1.5);
        let s = SearchSettings { leaf_value: LeafValue::Model, ..settings() };
        let e = f.with_parts(1, |parts| {
            search(parts, &s, 0.0f64.to_le_bytes().to_vec(), None, &mut Rng::new(1), DecisionBudget::default(), false)
                .unwrap_err()
        });
        assert!(e.to_string().contains("value 1.5") && e.to_string().contains("outside [0, 1]"), "{e}");
    }
}
