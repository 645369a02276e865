//! Three plugins in one library, as a plugin author would write them from
//! docs/plugins.md: a maze world (a point with momentum among walls), a policy
//! that heads straight for the goal with some noise, and UCB1 selection.
//! `configs/maze.toml` names this library in `[world]`, `[vla]` and `[selection]`.

use serde::Deserialize;
use vlaps_plugin_api::rng::Rng;
use vlaps_plugin_api::{
    bail, check_actions, export_plugin, parse_plugin_config, ChildStats, EpisodeDefaults, NamedVector, Observation,
    PluginContext, Result, SelectionRule, StepOutcome, TaskInfo, Vla, VlaSpec, WorldInfo, WorldModel,
};

/// `#` is a wall, `S` where episodes start (jittered by the initial state), `G` the goal.
const MAZE: [&str; 7] = ["#######", "#S..#.#", "#.#.#.#", "#.#...#", "#.####.", "#....G#", "#######"];
const DRAG: f64 = 0.7;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct WorldConfig {
    /// The bug of the docs' exercise: `restore_state` forgets the velocity.
    /// `vlaps-host check --probe` names it.
    #[serde(default)]
    lossy_restore: bool,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Point {
    pos: [f64; 2],
    vel: [f64; 2],
}

#[derive(Debug, Clone)]
pub struct Maze {
    now: Point,
    lossy_restore: bool,
}

fn cell_of(c: char) -> [f64; 2] {
    let (row, line) = MAZE.iter().enumerate().find(|(_, l)| l.contains(c)).expect("the maze has S and G");
    [line.find(c).unwrap() as f64 + 0.5, row as f64 + 0.5]
}

fn wall_at(p: [f64; 2]) -> bool {
    let (x, y) = (p[0].floor(), p[1].floor());
    x < 0.0 || y < 0.0 || MAZE.get(y as usize).and_then(|l| l.as_bytes().get(x as usize)).is_none_or(|&b| b == b'#')
}

fn in_goal(p: [f64; 2]) -> bool {
    let g = cell_of('G');
    (p[0] - g[0]).abs() < 0.5 && (p[1] - g[1]).abs() < 0.5
}

impl WorldModel for Maze {
    fn info(&self) -> Result<WorldInfo> {
        let defaults = EpisodeDefaults { max_steps: Some(80), ..Default::default() };
        let task = TaskInfo {
            name: "maze".into(),
            instruction: "reach the goal".into(),
            num_init_states: 50,
            defaults,
            digest: String::new(),
        };
        Ok(WorldInfo { action_dim: 2, tasks: vec![task], cameras: Vec::new() })
    }

    fn reset(&mut self, task: u32, init_state: u32) -> Result<()> {
        if task != 0 {
            bail!("task {task}: the maze has one task");
        }
        let mut rng = Rng::new(init_state as u64);
        let s = cell_of('S');
        self.now =
            Point { pos: [s[0] + 0.6 * (rng.next_f64() - 0.5), s[1] + 0.6 * (rng.next_f64() - 0.5)], vel: [0.0; 2] };
        Ok(())
    }

    fn save_state(&self) -> Result<Vec<u8>> {
        let p = self.now;
        Ok([p.pos, p.vel].concat().iter().flat_map(|x| x.to_le_bytes()).collect())
    }

    fn restore_state(&mut self, state: &[u8]) -> Result<()> {
        if state.len() != 32 {
            bail!("a maze state is 32 bytes, got {}", state.len());
        }
        let x: Vec<f64> = state.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect();
        let vel = if self.lossy_restore { [0.0; 2] } else { [x[2], x[3]] };
        self.now = Point { pos: [x[0], x[1]], vel };
        Ok(())
    }

    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        check_actions(actions, 2)?;
        let mut outcome = StepOutcome::default();
        for action in actions.chunks_exact(2) {
            let p = &mut self.now;
            for (v, a) in p.vel.iter_mut().zip(action) {
                *v = DRAG * *v + 0.15 * (*a as f64).clamp(-1.0, 1.0);
            }
            let next = [p.pos[0] + p.vel[0], p.pos[1] + p.vel[1]];
            if wall_at(next) {
                p.vel = [0.0; 2]; // a bump stops the point where it was
            } else {
                p.pos = next;
            }
            outcome.steps_executed += 1;
            if in_goal(p.pos) {
                (outcome.success, outcome.terminal, outcome.reward) = (true, true, 1.0);
                break;
            }
        }
        Ok(outcome)
    }

    fn observe(&mut self, _images: &[String]) -> Result<Observation> {
        let vector = |name: &str, v: [f64; 2]| NamedVector { name: name.into(), values: v.map(|x| x as f32).to_vec() };
        let vectors = vec![vector("pos", self.now.pos), vector("vel", self.now.vel), vector("goal", cell_of('G'))];
        Ok(Observation { images: Vec::new(), vectors })
    }

    fn instruction(&self) -> Result<String> {
        Ok("reach the goal".into())
    }

    fn fork(&self) -> Result<Box<dyn WorldModel>> {
        Ok(Box::new(self.clone()))
    }
}

fn create_world(context: &PluginContext) -> Result<Maze> {
    let config: WorldConfig = parse_plugin_config(&context.config_toml)?;
    Ok(Maze { now: Point::default(), lossy_restore: config.lossy_restore })
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PolicyConfig {
    /// Standard deviation of the Gaussian noise on each action.
    noise: f64,
}

/// Pushes straight at the goal, walls or not: it gets stuck behind them.
pub struct Greedy {
    noise: f64,
}

impl Vla for Greedy {
    fn spec(&self) -> Result<VlaSpec> {
        Ok(VlaSpec {
            chunk_len: 4,
            action_dim: 2,
            images: Vec::new(),
            deterministic: false,
            digest: String::new(),
            value: false,
        })
    }

    fn predict(&mut self, observations: &[Observation], _instruction: &str, seed: u64) -> Result<Vec<f32>> {
        let mut rng = Rng::new(seed);
        let mut chunks = Vec::new();
        for o in observations {
            let (Some(pos), Some(goal)) = (o.vector("pos"), o.vector("goal")) else { bail!("needs `pos` and `goal`") };
            let to_goal = [goal[0] - pos[0], goal[1] - pos[1]];
            let norm = to_goal[0].hypot(to_goal[1]).max(1e-6);
            for _ in 0..4 {
                chunks.extend(to_goal.map(|d| (d / norm) as f64 + self.noise * rng.normal()).map(|a| a as f32));
            }
        }
        Ok(chunks)
    }
}

fn create_policy(context: &PluginContext) -> Result<Greedy> {
    let config: PolicyConfig = parse_plugin_config(&context.config_toml)?;
    Ok(Greedy { noise: config.noise })
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RuleConfig {
    /// The exploration constant `c` of `mean + c sqrt(ln N / n)`.
    c: f64,
}

/// UCB1: every child once, then the best mean plus an exploration bonus (no prior).
pub struct Ucb1 {
    c: f64,
}

impl SelectionRule for Ucb1 {
    fn select(&self, children: &[ChildStats], parent_visits: u32) -> Result<usize> {
        let score = |s: &ChildStats| match s.visits {
            0 => f64::INFINITY,
            n => s.mean_value() + self.c * ((parent_visits.max(1) as f64).ln() / n as f64).sqrt(),
        };
        let best =
            (0..children.len()).max_by(|&a, &b| score(&children[a]).total_cmp(&score(&children[b])).then(b.cmp(&a)));
        best.ok_or_else(|| vlaps_plugin_api::anyhow!("no children to select from"))
    }
}

fn create_rule(context: &PluginContext) -> Result<Ucb1> {
    let config: RuleConfig = parse_plugin_config(&context.config_toml)?;
    Ok(Ucb1 { c: config.c })
}

export_plugin!(WorldModel => create_world, Vla => create_policy, SelectionRule => create_rule);

#[cfg(test)]
mod tests {
    use super::*;
    use vlaps_plugin_test_support::{probe_world, Probe};

    fn maze(lossy_restore: bool) -> Maze {
        Maze { now: Point::default(), lossy_restore }
    }

    #[test]
    fn the_maze_keeps_the_contract() {
        probe_world(&mut maze(false), &Probe::default()).unwrap();
    }

    #[test]
    fn the_probe_names_a_restore_that_forgets_the_velocity() {
        let error = probe_world(&mut maze(true), &Probe::default()).unwrap_err().to_string();
        assert!(error.contains("restore_state"), "{error}");
    }

    #[test]
    fn pushing_into_a_wall_stops_the_point() {
        let mut world = maze(false);
        world.reset(0, 0).unwrap();
        world.step(&[-1.0, 0.0].repeat(20)).unwrap();
        assert!(world.now.pos[0] > 1.0 && world.now.vel == [0.0; 2], "{:?}", world.now);
    }
}
