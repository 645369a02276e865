//! The goal as privileged observation (`observation.goal = true`): one fixed
//! layout for every task, so that one expert or one multi-task policy reads
//! any task, placements, drawers, knobs and two-part goals alike.
//!
//! A goal's predicates (and the task's `preconditions`, such as a drawer to
//! open before putting into it) are subgoals in the order a person would work
//! them: first what opens or switches (`open`, `turn_on`, `turn_off`, and the
//! preconditions), then the placements (`on`, `in`), then what closes
//! (`close`: put the bowl in the drawer, then shut it); the goal's own order
//! among equals. The current subgoal is the first that does not hold (a
//! precondition counts only while a placement it serves does not hold); when
//! all hold, the last. Vectors:
//!
//! - `goal/subgoal`: one-hot of the current subgoal's kind, in the order
//!   `on`, `in`, `open`, `close`, `turn_on`, `turn_off`;
//! - `goal/subgoals_left`: how many subgoals do not hold yet;
//! - the current placement's vectors (`goal/object_*`, `goal/target_*`, see
//!   placement.rs), zeros when the current subgoal moves a joint;
//! - the current joint's vectors (`goal/handle_*`, `goal/joint_*`, see
//!   articulation.rs), zeros when the current subgoal is a placement.
//!
//! `up` is judged but not observed (no suite needs it).

use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::articulation::{self, Articulation};
use crate::placement::{self, Placement};
use crate::predicates::{is_below, Goal, Kind, PlacementTarget, Role};

type Data = MjData<Arc<MjModel>>;

/// The one-hot order of `goal/subgoal`.
const KINDS: [Kind; 6] = [Kind::On, Kind::In, Kind::Open, Kind::Close, Kind::TurnOn, Kind::TurnOff];
/// What `remaining` adds per subgoal after the current one (m).
const LATER_SUBGOAL: f64 = 0.5;

#[derive(Debug, Clone)]
enum Part {
    Place(Placement),
    Move(Articulation),
}

#[derive(Debug, Clone)]
enum Source {
    /// The goal's predicate of this index.
    Goal(usize),
    /// A precondition, and the goal's predicates it serves.
    Precondition { index: usize, serves: Vec<usize> },
}

#[derive(Debug, Clone)]
struct Subgoal {
    kind: Kind,
    source: Source,
    part: Part,
}

#[derive(Debug, Clone)]
pub struct GoalObservation {
    preconditions: Goal,
    subgoals: Vec<Subgoal>,
}

fn rank(kind: Kind, precondition: bool) -> u8 {
    match kind {
        _ if precondition => 0,
        Kind::Open | Kind::TurnOn | Kind::TurnOff => 0,
        Kind::On | Kind::In | Kind::Up => 1,
        Kind::Close => 2,
    }
}

fn part(model: &Arc<MjModel>, kind: Kind, role: Role) -> Result<Option<Part>, String> {
    Ok(match role {
        Role::Place { object, target } => Some(Part::Place(Placement::new(model, object, target)?)),
        Role::Move { joints, goal, rising } => Some(Part::Move(Articulation::new(model, kind, &joints, goal, rising)?)),
        Role::Lift => None,
    })
}

impl GoalObservation {
    pub fn new(model: &Arc<MjModel>, goal: &Goal, preconditions: Goal) -> Result<Self, String> {
        let mut subgoals = Vec::new();
        let targets: Vec<Option<usize>> = goal
            .parts()
            .map(|(_, role)| match role {
                Role::Place { target: PlacementTarget::Region { site, .. }, .. } => {
                    Some(model.site_bodyid()[site] as usize)
                }
                Role::Place { target: PlacementTarget::Body(body), .. } => Some(body),
                _ => None,
            })
            .collect();
        for (index, (kind, role)) in preconditions.parts().enumerate() {
            // The placements into what this precondition's joints move.
            let moved: Vec<usize> = match &role {
                Role::Move { joints, .. } => joints.iter().map(|j| model.jnt_bodyid()[j.id] as usize).collect(),
                _ => Vec::new(),
            };
            let serves = (0..targets.len())
                .filter(|&i| targets[i].is_some_and(|t| moved.iter().any(|&m| is_below(model, t, m))))
                .collect::<Vec<_>>();
            let serves = if serves.is_empty() { (0..targets.len()).collect() } else { serves };
            if let Some(part) = part(model, kind, role)? {
                subgoals.push(Subgoal { kind, source: Source::Precondition { index, serves }, part });
            }
        }
        for (index, (kind, role)) in goal.parts().enumerate() {
            if let Some(part) = part(model, kind, role)? {
                subgoals.push(Subgoal { kind, source: Source::Goal(index), part });
            }
        }
        subgoals.sort_by_key(|s| rank(s.kind, matches!(s.source, Source::Precondition { .. })));
        if subgoals.is_empty() {
            return Err("observation.goal: the goal has no predicate to observe (only `up`)".into());
        }
        Ok(GoalObservation { preconditions, subgoals })
    }

    /// The current subgoal's index and how many do not hold yet.
    fn current(&self, goal: &Goal, data: &Data) -> (usize, usize) {
        let holds = goal.each_holds(data);
        let before = self.preconditions.each_holds(data);
        let pending: Vec<usize> = (0..self.subgoals.len())
            .filter(|&s| match &self.subgoals[s].source {
                Source::Goal(i) => !holds[*i],
                Source::Precondition { index, serves } => !before[*index] && serves.iter().any(|&i| !holds[i]),
            })
            .collect();
        (pending.first().copied().unwrap_or(self.subgoals.len() - 1), pending.len())
    }

    /// What is left to do, in metres (the `progress` reward is its decrease):
    /// the current subgoal's (`Placement::remaining`, `Articulation::remaining`)
    /// plus `LATER_SUBGOAL` for each further one that does not hold.
    pub fn remaining(&self, goal: &Goal, data: &Data, hand: Option<[f64; 3]>) -> f64 {
        let (current, left) = self.current(goal, data);
        let now = match &self.subgoals[current].part {
            Part::Place(p) => p.remaining(data, hand),
            Part::Move(a) => a.remaining(data, hand),
        };
        now + LATER_SUBGOAL * left.saturating_sub(1) as f64
    }

    pub fn vectors(&self, goal: &Goal, data: &Data) -> Vec<(&'static str, Vec<f64>)> {
        let (current, left) = self.current(goal, data);
        let subgoal = &self.subgoals[current];
        let mut vectors = match &subgoal.part {
            Part::Place(p) => p.vectors(data),
            Part::Move(_) => placement::VECTORS.iter().map(|&(name, len)| (name, vec![0.0; len])).collect(),
        };
        vectors.push(("goal/subgoal", KINDS.iter().map(|&k| if k == subgoal.kind { 1.0 } else { 0.0 }).collect()));
        vectors.push(("goal/subgoals_left", vec![left as f64]));
        match &subgoal.part {
            Part::Move(a) => vectors.extend(a.vectors(data)),
            Part::Place(_) => vectors.extend(articulation::VECTORS.iter().map(|&(name, len)| (name, vec![0.0; len]))),
        }
        vectors
    }
}
