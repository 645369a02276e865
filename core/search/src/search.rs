//! One VLAPS decision: a tree search from the current real state (paper section IV).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use vlaps_plugin_api::{ChildStats, ChunkDistance, Observation, SelectionRule};

use crate::components::{Policy, SearchError, Sim};
use crate::library::ChunkLibrary;
use crate::rng::Rng;
use crate::sampling;

/// How candidates are drawn from the library (beta).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Proposal {
    /// `(1 - eps) softmax(-alpha_beta * rho(u, u_vla)) + eps / |Phi|`.
    Softmax,
    /// Every library chunk equally likely (ablation).
    Uniform,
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
}

impl Default for SearchSettings {
    /// The paper's values (section V-A).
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
            prior: Prior::Softmax,
            rollout: RolloutPolicy::Vla,
            gamma: 1.0,
            stop_on_success: true,
            temperature: 0.0,
            decision_time: None,
        }
    }
}

/// The plugins one search runs on.
pub struct SearchParts<'a, 'b> {
    pub sim: &'a mut Sim<'b>,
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
}

#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// Actions to execute, row-major `[n, action_dim]`.
    pub actions: Vec<f32>,
    /// The actions reach a simulated success.
    pub solved: bool,
    pub stats: SearchStats,
}

/// One of a node's k candidate chunks. Its prior and its child travel together,
/// so pairing never depends on the order children were added.
#[derive(Debug, Clone)]
struct Candidate {
    /// In the world's action space.
    actions: Vec<f32>,
    prior: f64,
    child: Option<usize>,
}

#[derive(Debug, Clone)]
struct Node {
    state: Vec<u8>,
    depth: u32,
    /// Parent node and the index of the candidate that leads here.
    parent: Option<(usize, usize)>,
    edge_reward: f64,
    /// Actions executed on the edge into this node.
    edge_steps: u32,
    terminal: bool,
    /// Return of the rollout from this node (0 for terminal nodes).
    leaf_value: f64,
    visits: u32,
    /// Sum of returns through this node, measured from its parent's state.
    value_sum: f64,
    /// The VLA's chunk here (empty for terminal nodes).
    vla_chunk: Vec<f32>,
    candidates: Vec<Candidate>,
    /// Candidate indices in descending prior order; `expanded` of them have children.
    expansion_order: Vec<usize>,
    expanded: usize,
}

/// Runs one search from `root_state`.
pub fn search(
    parts: SearchParts<'_, '_>,
    settings: &SearchSettings,
    root_state: Vec<u8>,
    rng: &mut Rng,
    deadline: Option<Instant>,
) -> Result<Decision, SearchError> {
    let start = Instant::now();
    let decision_deadline = match (settings.decision_time.map(|t| start + t), deadline) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let (sim_steps_before, vla_calls_before) = (parts.sim.steps, parts.policy.calls);
    let mut tree = Tree { parts, settings, rng, nodes: Vec::new(), solution: None, deadline: decision_deadline };
    tree.parts.sim.restore(&root_state)?;
    let observation = tree.parts.sim.observe(&tree.parts.policy.images)?;
    let instruction = tree.parts.sim.instruction()?;
    let vla_chunk = tree.vla_chunks(&[observation], &instruction)?.remove(0);
    tree.nodes.push(Node {
        state: root_state,
        depth: 0,
        parent: None,
        edge_reward: 0.0,
        edge_steps: 0,
        terminal: false,
        leaf_value: 0.0,
        visits: 0,
        value_sum: 0.0,
        vla_chunk: Vec::new(),
        candidates: Vec::new(),
        expansion_order: Vec::new(),
        expanded: 0,
    });
    tree.set_candidates(0, vla_chunk)?;

    let mut iterations = 0;
    while iterations < settings.iterations && !tree.out_of_time() {
        if settings.stop_on_success && tree.solution.is_some() {
            break;
        }
        tree.iterate(&instruction)?;
        iterations += 1;
    }

    let stats = SearchStats {
        iterations,
        nodes: tree.nodes.len(),
        max_depth: tree.nodes.iter().map(|n| n.depth).max().unwrap_or(0),
        vla_calls: tree.parts.policy.calls - vla_calls_before,
        sim_steps: tree.parts.sim.steps - sim_steps_before,
        elapsed_s: start.elapsed().as_secs_f64(),
    };
    let (actions, solved) = match tree.solution.take() {
        Some(plan) => (plan, true),
        None => (tree.root_choice(), false),
    };
    Ok(Decision { actions, solved, stats })
}

struct Tree<'p, 'a, 'b> {
    parts: SearchParts<'a, 'b>,
    settings: &'p SearchSettings,
    rng: &'p mut Rng,
    nodes: Vec<Node>,
    /// The shortest simulated plan to success found so far.
    solution: Option<Vec<f32>>,
    deadline: Option<Instant>,
}

impl Tree<'_, '_, '_> {
    fn out_of_time(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }

    fn action_dim(&self) -> usize {
        self.parts.sim.action_dim
    }

    fn vla_chunks(&mut self, observations: &[Observation], instruction: &str) -> Result<Vec<Vec<f32>>, SearchError> {
        let seed = self.rng.next_u64();
        self.parts.policy.chunks(observations, instruction, seed)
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
        let log_beta = match s.proposal {
            Proposal::Softmax => sampling::log_epsilon_softmax(&distances, s.alpha_beta, s.epsilon),
            Proposal::Uniform => vec![0.0; library.len()],
        };
        let from_library = s.candidates.saturating_sub(s.include_vla_chunk as usize);
        let drawn = sampling::sample_without_replacement(&log_beta, from_library, self.rng);

        let mut chunks: Vec<Vec<f32>> = Vec::with_capacity(drawn.len() + 1);
        let mut candidate_distances = Vec::with_capacity(drawn.len() + 1);
        if s.include_vla_chunk {
            chunks.push(vla_chunk.clone());
            candidate_distances.push(0.0);
        }
        for &i in &drawn {
            chunks.push(library.actions(i).to_vec());
            candidate_distances.push(distances[i]);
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
            .map(|(actions, prior)| Candidate { actions, prior, child: None })
            .collect();
        node.expansion_order = order;
        node.expanded = 0;
        Ok(())
    }

    /// Selection down to a leaf, expansion, rollouts, backup.
    fn iterate(&mut self, instruction: &str) -> Result<(), SearchError> {
        let mut id = 0;
        loop {
            let node = &self.nodes[id];
            if node.terminal || node.depth >= self.settings.max_depth || node.candidates.is_empty() {
                self.backup(id, node.leaf_value);
                return Ok(());
            }
            if node.expanded < node.candidates.len() {
                return self.expand(id, instruction);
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
                ChildStats { prior: c.prior, visits: child.visits, value_sum: child.value_sum }
            })
            .collect();
        let chosen = self.parts.selection.select(&stats, node.visits).map_err(|e| SearchError::Selection(format!("{e:#}")))?;
        node.candidates
            .get(chosen)
            .and_then(|c| c.child)
            .ok_or_else(|| SearchError::Selection(format!("chose child {chosen} of {}", stats.len())))
    }

    fn expand(&mut self, parent: usize, instruction: &str) -> Result<(), SearchError> {
        let a = self.action_dim();
        let take = self.settings.chunk_steps as usize * a;
        let batch = {
            let node = &self.nodes[parent];
            let end = (node.expanded + self.settings.expansions_per_iteration.max(1) as usize)
                .min(node.candidates.len());
            node.expansion_order[node.expanded..end].to_vec()
        };
        self.nodes[parent].expanded += batch.len();

        let mut children = Vec::with_capacity(batch.len());
        let mut observations = Vec::new();
        for &candidate in &batch {
            let state = self.nodes[parent].state.clone();
            self.parts.sim.restore(&state)?;
            let actions = &self.nodes[parent].candidates[candidate].actions;
            let outcome = self.parts.sim.step(&actions[..take.min(actions.len())])?;
            let child = self.nodes.len();
            self.nodes.push(Node {
                state: self.parts.sim.save()?,
                depth: self.nodes[parent].depth + 1,
                parent: Some((parent, candidate)),
                edge_reward: outcome.reward,
                edge_steps: outcome.steps_executed,
                terminal: outcome.terminal || outcome.success,
                leaf_value: 0.0,
                visits: 0,
                value_sum: 0.0,
                vla_chunk: Vec::new(),
                candidates: Vec::new(),
                expansion_order: Vec::new(),
                expanded: 0,
            });
            self.nodes[parent].candidates[candidate].child = Some(child);
            if outcome.success {
                self.offer_solution(self.plan_to(child));
            } else if !outcome.terminal {
                observations.push(self.parts.sim.observe(&self.parts.policy.images)?);
            }
            children.push(child);
        }

        // One batched VLA query for every new non-terminal child.
        let mut vla_chunks = if observations.is_empty() {
            Vec::new()
        } else {
            self.vla_chunks(&observations, instruction)?
        }
        .into_iter();
        for &child in &children {
            if !self.nodes[child].terminal {
                let chunk = vla_chunks.next().expect("one chunk per observation");
                self.set_candidates(child, chunk)?;
                if self.settings.stop_on_success && self.solution.is_some() {
                    break;
                }
                match self.rollout(child)? {
                    Some(value) => self.nodes[child].leaf_value = value,
                    // Cut short by the deadline: its value would be a guess, so it is not backed up.
                    None => continue,
                }
            }
            self.backup(child, self.nodes[child].leaf_value);
        }
        Ok(())
    }

    /// Plays the rollout policy from `id`'s state; returns the discounted return,
    /// or `None` when the deadline cut the rollout short.
    fn rollout(&mut self, id: usize) -> Result<Option<f64>, SearchError> {
        let s = self.settings;
        if s.rollout == RolloutPolicy::None {
            return Ok(Some(0.0));
        }
        let a = self.action_dim();
        let state = self.nodes[id].state.clone();
        self.parts.sim.restore(&state)?;
        let instruction = self.parts.sim.instruction()?;
        let mut executed: Vec<f32> = Vec::new();
        let mut value = 0.0;
        let mut discount = 1.0;
        let mut steps = 0u32;
        let mut next_chunk = Some(self.nodes[id].vla_chunk.clone());
        while steps < s.max_rollout_steps {
            if self.out_of_time() {
                return Ok(None);
            }
            let chunk = match s.rollout {
                RolloutPolicy::Vla => match next_chunk.take() {
                    Some(chunk) => chunk,
                    None => {
                        let observation = self.parts.sim.observe(&self.parts.policy.images)?;
                        self.vla_chunks(&[observation], &instruction)?.remove(0)
                    }
                },
                _ => {
                    let i = self.rng.below(self.parts.library.len());
                    self.parts.library.actions(i).to_vec()
                }
            };
            let n = (s.chunk_steps.min(s.max_rollout_steps - steps) as usize * a).min(chunk.len());
            let outcome = self.parts.sim.step(&chunk[..n])?;
            executed.extend_from_slice(&chunk[..outcome.steps_executed as usize * a]);
            value += discount * outcome.reward;
            discount *= s.gamma.powi(outcome.steps_executed as i32);
            steps += outcome.steps_executed;
            if outcome.success {
                let mut plan = self.plan_to(id);
                plan.extend_from_slice(&executed);
                self.offer_solution(plan);
                break;
            }
            if outcome.terminal || outcome.steps_executed == 0 {
                break;
            }
        }
        Ok(Some(value))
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

    fn offer_solution(&mut self, plan: Vec<f32>) {
        if self.solution.as_ref().is_none_or(|best| plan.len() < best.len()) {
            self.solution = Some(plan);
        }
    }

    /// The root chunk to execute without a solution: by visit counts, with temperature.
    fn root_choice(&mut self) -> Vec<f32> {
        let root = &self.nodes[0];
        let a = self.parts.sim.action_dim;
        let take = self.settings.chunk_steps as usize * a;
        let visits: Vec<f64> = root
            .candidates
            .iter()
            .map(|c| c.child.map_or(0.0, |child| self.nodes[child].visits as f64))
            .collect();
        let chosen = if visits.iter().all(|v| *v == 0.0) {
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
        };
        let chunk = match chosen {
            Some(i) => &root.candidates[i].actions,
            None => &root.vla_chunk,
        };
        chunk[..take.min(chunk.len())].to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::library::Normalization;
    use crate::testing::{ConstantVla, LineWorld, Puct, L2};
    use vlaps_plugin_api::WorldModel;
    use vlaps_plugin_api::ChunkShape;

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

    /// Runs `iterations` of a tree by hand and hands it to `inspect`.
    fn with_tree(f: &mut Fixture, settings: &SearchSettings, iterations: u32, inspect: impl FnOnce(&mut Tree)) {
        let mut sim = Sim::new(&mut f.world).unwrap();
        let mut policy = Policy::new(&mut f.vla).unwrap();
        let mut rng = Rng::new(9);
        let parts = SearchParts { sim: &mut sim, policy: &mut policy, distance: &f.distance, selection: &f.selection, library: &f.library };
        let mut tree = Tree { parts, settings, rng: &mut rng, nodes: Vec::new(), solution: None, deadline: None };
        let root_state = 0.0f64.to_le_bytes().to_vec();
        tree.nodes.push(Node {
            state: root_state, depth: 0, parent: None, edge_reward: 0.0, edge_steps: 0, terminal: false,
            leaf_value: 0.0, visits: 0, value_sum: 0.0, vla_chunk: Vec::new(), candidates: Vec::new(),
            expansion_order: Vec::new(), expanded: 0,
        });
        tree.set_candidates(0, vec![0.3, 0.3]).unwrap();
        for _ in 0..iterations {
            tree.iterate("go right").unwrap();
        }
        inspect(&mut tree);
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
            let visits: Vec<u32> = root.candidates.iter().map(|c| c.child.map_or(0, |id| tree.nodes[id].visits)).collect();
            let most = (0..visits.len()).max_by_key(|&i| (visits[i], std::cmp::Reverse(i))).unwrap();
            let expected = root.candidates[most].actions.clone();
            for _ in 0..20 {
                assert_eq!(tree.root_choice(), expected, "visits {visits:?}");
            }
        });
    }

    #[test]
    fn a_simulated_success_returns_the_whole_plan() {
        let mut f = fixture(Some(1.5));
        let mut sim = Sim::new(&mut f.world).unwrap();
        let mut policy = Policy::new(&mut f.vla).unwrap();
        let parts = SearchParts { sim: &mut sim, policy: &mut policy, distance: &f.distance, selection: &f.selection, library: &f.library };
        let decision = search(parts, &settings(), 0.0f64.to_le_bytes().to_vec(), &mut Rng::new(1), None).unwrap();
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
    fn without_success_the_most_visited_root_chunk_is_returned_and_runs_repeat() {
        let run = |seed: u64| {
            let mut f = fixture(None);
            let mut sim = Sim::new(&mut f.world).unwrap();
            let mut policy = Policy::new(&mut f.vla).unwrap();
            let parts = SearchParts { sim: &mut sim, policy: &mut policy, distance: &f.distance, selection: &f.selection, library: &f.library };
            search(parts, &settings(), 0.0f64.to_le_bytes().to_vec(), &mut Rng::new(seed), None).unwrap()
        };
        let a = run(3);
        assert!(!a.solved);
        assert_eq!(a.stats.iterations, 40);
        // With Q = 0, visits follow the prior, whose largest share is the VLA chunk's.
        assert_eq!(a.actions, vec![0.3, 0.3]);
        assert_eq!(a.actions, run(3).actions);
        assert_eq!(a.stats.nodes, run(3).stats.nodes);
    }
}
