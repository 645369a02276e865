//! The search tree as plain data (as mctx keeps it): nodes, their candidates,
//! backup, paths, subtrees and the dump, with no plugin in sight.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use vlaps_plugin_api::NamedVector;

use crate::rng::Rng;

/// A search tree as plain data: nodes numbered as the search made them, the
/// root first, each with its world state, candidates and statistics. The
/// subtree under an executed root chunk is one too: the next search starts
/// from it if its root state is exactly the real world's state then.
#[derive(Debug, Clone)]
pub struct Tree {
    pub(crate) nodes: Vec<Node>,
}

impl Tree {
    /// Moves the tree's root to `state`, the real world's state as the search
    /// world took it over, so that the tree is reused although the real world
    /// never matches the model to the bit. Deeper nodes keep the states the
    /// model predicted from the old root.
    pub fn reanchor(&mut self, state: Vec<u8>) {
        self.nodes[0].state = state;
    }

    pub(crate) fn new() -> Self {
        Tree { nodes: Vec::new() }
    }

    /// Adds `value` (a return from `id`'s state onward) to `id` and its ancestors.
    pub(crate) fn backup(&mut self, id: usize, value: f64, gamma: f64) {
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

    /// Adds `amount` virtual visits (or removes them, if negative) on the path from the root to `id`.
    pub(crate) fn add_virtual_loss(&mut self, id: usize, amount: i64) {
        let mut current = Some(id);
        while let Some(i) = current {
            let node = &mut self.nodes[i];
            node.virtual_visits = (node.virtual_visits as i64 + amount) as u32;
            current = node.parent.map(|(p, _)| p);
        }
    }

    /// The actions executed on the edges from the root to `id`.
    pub(crate) fn steps_to(&self, id: usize) -> u32 {
        let mut steps = 0u32;
        let mut current = id;
        while let Some((parent, _)) = self.nodes[current].parent {
            steps += self.nodes[current].edge_steps;
            current = parent;
        }
        steps
    }

    /// The actions executed on the edges from the root to `id`.
    pub(crate) fn plan_to(&self, id: usize, a: usize) -> Vec<f32> {
        let mut edges = Vec::new();
        let mut current = id;
        while let Some((parent, candidate)) = self.nodes[current].parent {
            let steps = self.nodes[current].edge_steps as usize;
            edges.push(&self.nodes[parent].candidates[candidate].actions[..steps * a]);
            current = parent;
        }
        edges.into_iter().rev().flatten().copied().collect()
    }

    /// The root-to-`id` node ids.
    pub(crate) fn path_to(&self, id: usize) -> Vec<usize> {
        let mut path = vec![id];
        while let Some((parent, _)) = self.nodes[path[path.len() - 1]].parent {
            path.push(parent);
        }
        path.reverse();
        path
    }

    /// The first `take` values of root candidate `chosen` (the VLA's chunk if none).
    pub(crate) fn root_actions(&self, chosen: Option<usize>, take: usize) -> Vec<f32> {
        let root = &self.nodes[0];
        let chunk = match chosen {
            Some(i) => &root.candidates[i].actions,
            None => &root.vla_chunk,
        };
        chunk[..take.min(chunk.len())].to_vec()
    }

    /// The tree for `search.dump_trees`: `chosen` is the root candidate
    /// executed without a solution, `solution` the node that reached the one found.
    pub(crate) fn dump(
        &self,
        chosen: Option<usize>,
        solution: Option<usize>,
        a: usize,
        meaning: ValueMeaning,
    ) -> TreeDump {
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
                    edge_reward: node.edge_reward,
                    unexpanded: node.candidates.iter().filter(|c| c.child.is_none()).count(),
                    observation: node.observed.iter().map(|v| (v.name.clone(), v.values.clone())).collect(),
                }
            })
            .collect();
        let executed = chosen.and_then(|c| self.nodes[0].candidates[c].child).map(|child| vec![0, child]);
        TreeDump {
            nodes,
            solution: solution.map(|n| self.path_to(n)),
            executed,
            root_vla_chunk: self.nodes[0].vla_chunk.clone(),
            action_dim: a,
            instruction: meaning.instruction,
            gamma: meaning.gamma,
        }
    }

    /// The subtree under root candidate `chosen`, renumbered with its root at 0;
    /// `None` if that child has no candidates to search from.
    pub(crate) fn subtree(&self, chosen: usize) -> Option<Tree> {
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
        Some(Tree { nodes })
    }
}

/// One of a node's k candidate chunks. Its prior and its child travel together,
/// so pairing never depends on the order children were added.
#[derive(Debug, Clone)]
pub(crate) struct Candidate {
    /// In the world's action space.
    pub(crate) actions: Vec<f32>,
    pub(crate) prior: f64,
    /// rho to the node's VLA chunk.
    pub(crate) distance: f64,
    pub(crate) child: Option<usize>,
    /// The seed its child's streams derive from (`child_seed`).
    pub(crate) seed: u64,
}

#[derive(Debug, Clone)]
pub(crate) struct Node {
    pub(crate) state: Vec<u8>,
    pub(crate) depth: u32,
    /// What this node's random draws derive from (`stream`): a function of
    /// its path from the decision's root, not of the order the tree grew in.
    pub(crate) seed: u64,
    /// Parent node and the index of the candidate that leads here.
    pub(crate) parent: Option<(usize, usize)>,
    pub(crate) edge_reward: f64,
    /// Actions executed on the edge into this node.
    pub(crate) edge_steps: u32,
    pub(crate) terminal: bool,
    /// Its edge or its rollout reached a simulated success.
    pub(crate) reached_success: bool,
    /// Return of the rollout from this node (0 for terminal nodes).
    pub(crate) leaf_value: f64,
    pub(crate) visits: u32,
    /// Visits of leaves below that are selected but not yet backed up, each
    /// counted as a return of 0 (the virtual loss).
    pub(crate) virtual_visits: u32,
    /// Sum of returns through this node, measured from its parent's state.
    pub(crate) value_sum: f64,
    /// The VLA's chunk here (empty for terminal nodes).
    pub(crate) vla_chunk: Vec<f32>,
    pub(crate) candidates: Vec<Candidate>,
    /// Candidate indices in descending prior order; `expanded` of them are
    /// taken (their children exist, or are being made in the current batch).
    pub(crate) expansion_order: Vec<usize>,
    pub(crate) expanded: usize,
    /// The state vectors observed here, kept only for a dumped tree.
    pub(crate) observed: Vec<NamedVector>,
}

impl Node {
    pub(crate) fn new(state: Vec<u8>, depth: u32, parent: Option<(usize, usize)>, seed: u64) -> Self {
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
            observed: Vec::new(),
        }
    }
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
    /// What the values were earned for, and their discount per action step:
    /// with the nodes' observations, samples to learn V(s) from.
    #[serde(default)]
    pub instruction: String,
    #[serde(default = "no_discount")]
    pub gamma: f64,
}

fn no_discount() -> f64 {
    1.0
}

/// What a dump says its values mean.
pub(crate) struct ValueMeaning {
    pub(crate) instruction: String,
    pub(crate) gamma: f64,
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
    /// The reward earned on that edge (`value_sum` counts it once per visit).
    #[serde(default)]
    pub edge_reward: f64,
    /// Its candidates that have no node yet.
    pub unexpanded: usize,
    /// The state vectors the VLA was given here (none for terminal nodes).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub observation: BTreeMap<String, Vec<f32>>,
}

/// What a node's random draws are for. Each purpose has its own stream per
/// node, so that changing one component (the rollouts' length, the selection
/// rule) leaves the draws of every node both trees share as they were: an
/// ablation then compares components on common random numbers.
#[derive(Clone, Copy)]
pub(crate) enum Stream {
    /// Its library candidates.
    Draws,
    /// The seed of the VLA query at the node.
    Vla,
    /// The rollout from it.
    Rollout,
    /// The perturbed copies that verify a plan found through it.
    Verify,
}

pub(crate) fn stream(seed: u64, purpose: Stream) -> Rng {
    Rng::derive(seed, purpose as u64)
}

/// The seed of the child reached by a node's VLA chunk (`None`) or by library
/// chunk `library_index`: the same edge from the same node gets the same seed
/// whatever the candidates' order.
pub(crate) fn child_seed(parent_seed: u64, library_index: Option<usize>) -> u64 {
    const CHILDREN: u64 = 1 << 32;
    Rng::derive(parent_seed, CHILDREN + library_index.map_or(0, |i| i as u64 + 1)).next_u64()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A root and a chain of `edges` (reward, steps) below it, through candidate 0 each.
    fn chain(edges: &[(f64, u32)]) -> Tree {
        let mut tree = Tree::new();
        tree.nodes.push(Node::new(Vec::new(), 0, None, 0));
        for (i, &(reward, steps)) in edges.iter().enumerate() {
            tree.nodes[i].candidates.push(Candidate {
                actions: vec![i as f32; 6],
                prior: 1.0,
                distance: 0.0,
                child: Some(i + 1),
                seed: 0,
            });
            let mut node = Node::new(Vec::new(), i as u32 + 1, Some((i, 0)), 0);
            node.edge_reward = reward;
            node.edge_steps = steps;
            tree.nodes.push(node);
        }
        tree
    }

    #[test]
    fn backup_discounts_by_steps_per_edge() {
        // root -> a (reward 0.25, 2 steps) -> b (reward 1, 1 step)
        let mut tree = chain(&[(0.25, 2), (1.0, 1)]);
        tree.backup(2, 0.8, 0.5);
        // b: 1 + 0.5^1 * 0.8 = 1.4; a: 0.25 + 0.5^2 * 1.4 = 0.6; root: 0 + 1 * 0.6.
        assert!((tree.nodes[2].value_sum - 1.4).abs() < 1e-12);
        assert!((tree.nodes[1].value_sum - 0.6).abs() < 1e-12);
        assert!((tree.nodes[0].value_sum - 0.6).abs() < 1e-12);
        assert_eq!([tree.nodes[0].visits, tree.nodes[1].visits, tree.nodes[2].visits], [1, 1, 1]);
    }

    #[test]
    fn a_plan_is_the_executed_part_of_each_edge_from_the_root() {
        let tree = chain(&[(0.0, 2), (0.0, 1), (0.0, 3)]);
        // action_dim 2: edge i executes steps * 2 values of candidate chunk [i; 6].
        assert_eq!(tree.plan_to(3, 2), [[0.0; 4].as_slice(), &[1.0; 2], &[2.0; 6]].concat());
        assert_eq!(tree.path_to(3), vec![0, 1, 2, 3]);
        assert_eq!(tree.steps_to(3), 6);
    }

    #[test]
    fn virtual_loss_is_added_and_taken_back_along_the_path() {
        let mut tree = chain(&[(0.0, 1), (0.0, 1)]);
        tree.add_virtual_loss(2, 3);
        assert_eq!(tree.nodes.iter().map(|n| n.virtual_visits).collect::<Vec<_>>(), [3, 3, 3]);
        tree.add_virtual_loss(2, -3);
        assert!(tree.nodes.iter().all(|n| n.virtual_visits == 0));
    }

    #[test]
    fn a_subtree_is_renumbered_from_its_new_root_whose_edge_is_the_past() {
        let mut tree = chain(&[(0.5, 2), (1.0, 1)]);
        tree.nodes[1].vla_chunk = vec![0.0; 6];
        let sub = tree.subtree(0).expect("node 1 has a candidate");
        assert_eq!(sub.nodes.len(), 2);
        assert_eq!(sub.nodes[0].parent, None);
        assert_eq!((sub.nodes[0].edge_reward, sub.nodes[0].edge_steps, sub.nodes[0].depth), (0.0, 0, 0));
        assert_eq!(sub.nodes[1].parent, Some((0, 0)));
        assert_eq!(sub.nodes[0].candidates[0].child, Some(1));
        assert_eq!(sub.nodes[1].depth, 1);
    }
}
