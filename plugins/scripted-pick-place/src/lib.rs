//! `scripted-pick-place`: a scripted expert for top-down pick and place with an
//! OSC_POSE arm (7-D actions: delta position, delta rotation, gripper), reading
//! privileged state: `eef_pos`, `gripper_qpos`, `object_pos/<object>` and
//! `object_pos/<target>`.
//!
//! It is stateless: the phase (approach, descend, grasp, lift, carry, place) is
//! read from the observation, so it can be queried at any tree node. With
//! `noise` and `drop_probability` it becomes an imperfect policy that fails
//! alone, like a weak VLA; without them it is the demonstrator.

use serde::Deserialize;
use vlaps_plugin_api::{anyhow, ensure, export_plugin, parse_plugin_config, Observation, PluginContext, Result, Vla, VlaSpec};
use vlaps_search::rng::Rng;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Body to pick and body to place it on (observed as `object_pos/<name>`).
    #[serde(default = "default_object")]
    pub object: String,
    #[serde(default = "default_target")]
    pub target: String,
    #[serde(default = "default_chunk_len")]
    pub chunk_len: u32,
    /// Standard deviation of noise added to each position action.
    #[serde(default)]
    pub noise: f64,
    /// Chance per chunk that a carried object is let go.
    #[serde(default)]
    pub drop_probability: f64,
    /// Proportional gain: action = gain * error (metres), clipped to [-1, 1]; with
    /// OSC's 5 cm per unit action, 6 closes about 70% of the error per 4-step chunk.
    #[serde(default = "default_gain")]
    pub gain: f64,
    /// Height above the target (its body origin) at which the object is carried.
    #[serde(default = "default_carry_height")]
    pub carry_height: f64,
    /// Object height above the target's origin at which it is released.
    #[serde(default = "default_release_height")]
    pub release_height: f64,
    /// Finger opening (m) between which a closed hand counts as holding the object:
    /// above the opening of an empty closed hand, below the object's width.
    #[serde(default = "default_held_opening")]
    pub held_opening: [f64; 2],
    /// Finger opening above which the hand counts as open.
    #[serde(default = "default_open_opening")]
    pub open_opening: f64,
    /// End-effector height above the object's origin at which it grasps.
    #[serde(default)]
    pub grasp_height: f64,
}

fn default_object() -> String {
    "cube".into()
}
fn default_target() -> String {
    "plate".into()
}
fn default_chunk_len() -> u32 {
    4
}
fn default_gain() -> f64 {
    6.0
}
fn default_carry_height() -> f64 {
    0.12
}
fn default_release_height() -> f64 {
    0.045
}
fn default_held_opening() -> [f64; 2] {
    [0.01, 0.05]
}
fn default_open_opening() -> f64 {
    0.07
}

const ACTION_DIM: usize = 7;

pub struct ScriptedPickPlace {
    config: Config,
    object_key: String,
    target_key: String,
}

/// What the expert reads from an observation.
struct View {
    eef: [f64; 3],
    opening: f64,
    object: [f64; 3],
    target: [f64; 3],
}

impl ScriptedPickPlace {
    pub fn new(config: Config) -> Result<Self> {
        ensure!(config.chunk_len > 0, "chunk_len must be at least 1");
        ensure!(
            (0.0..=1.0).contains(&config.drop_probability),
            "drop_probability must be in [0, 1], found {}",
            config.drop_probability
        );
        Ok(ScriptedPickPlace {
            object_key: format!("object_pos/{}", config.object),
            target_key: format!("object_pos/{}", config.target),
            config,
        })
    }

    fn view(&self, observation: &Observation) -> Result<View, String> {
        let vector = |name: &str, len: usize| {
            observation.vector(name).filter(|v| v.len() == len).ok_or_else(|| {
                format!("scripted-pick-place needs the {len}-D observation vector '{name}' (add the body to the world's observation.objects)")
            })
        };
        let point = |v: &[f32]| [v[0] as f64, v[1] as f64, v[2] as f64];
        let gripper = vector("gripper_qpos", 2)?;
        Ok(View {
            eef: point(vector("eef_pos", 3)?),
            opening: (gripper[0] - gripper[1]) as f64,
            object: point(vector(&self.object_key, 3)?),
            target: point(vector(&self.target_key, 3)?),
        })
    }

    /// Where the end effector should go next and the gripper command (+1 close, -1 open).
    fn decide(&self, v: &View) -> ([f64; 3], f64) {
        let eef = v.eef;
        let c = &self.config;
        let xy = |a: [f64; 3], b: [f64; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let grasp_offset = [eef[0] - v.object[0], eef[1] - v.object[1], eef[2] - v.object[2]];
        let [held_low, held_high] = c.held_opening;
        let held = xy(eef, v.object) < 0.02
            && (grasp_offset[2] - c.grasp_height).abs() < 0.025
            && v.opening < held_high
            && v.opening > held_low;
        if held {
            let carry_z = v.target[2] + c.carry_height + grasp_offset[2];
            if xy(v.object, v.target) > 0.01 {
                let goal = if eef[2] < carry_z - 0.03 {
                    [eef[0], eef[1], carry_z]
                } else {
                    // Steer by the held object, not the hand.
                    [v.target[0] + grasp_offset[0], v.target[1] + grasp_offset[1], carry_z]
                };
                return (goal, 1.0);
            }
            let release = v.object[2] - v.target[2] < c.release_height;
            let goal = [eef[0], eef[1], v.target[2] + c.release_height - 0.01 + grasp_offset[2]];
            return (goal, if release { -1.0 } else { 1.0 });
        }
        let grasp = [v.object[0], v.object[1], v.object[2] + c.grasp_height];
        let above = [grasp[0], grasp[1], grasp[2] + 0.08];
        if xy(eef, v.object) > 0.012 {
            // Rise before travelling, so the fingers do not sweep the object.
            let goal = if eef[2] < grasp[2] + 0.05 { [eef[0], eef[1], above[2]] } else { above };
            return (goal, -1.0);
        }
        if eef[2] - grasp[2] > 0.008 {
            // Descend with the gripper open; wait above until it is.
            let goal = if v.opening < c.open_opening && eef[2] - grasp[2] < 0.04 { eef } else { grasp };
            return (goal, -1.0);
        }
        (grasp, 1.0)
    }

    /// The phase, its goal and the action are read once from the observation and
    /// held for the chunk (plus noise per step).
    fn chunk(&self, observation: &Observation, rng: &mut Rng, out: &mut Vec<f32>) -> Result<(), String> {
        let c = &self.config;
        let view = self.view(observation)?;
        let (goal, grip) = self.decide(&view);
        let drop = grip > 0.0 && c.drop_probability > 0.0 && rng.next_f64() < c.drop_probability;
        for _ in 0..c.chunk_len {
            for k in 0..3 {
                let noise = if c.noise > 0.0 { gaussian(rng) * c.noise } else { 0.0 };
                out.push((c.gain * (goal[k] - view.eef[k]) + noise).clamp(-1.0, 1.0) as f32);
            }
            out.extend_from_slice(&[0.0, 0.0, 0.0]);
            out.push(if drop { -1.0 } else { grip as f32 });
        }
        Ok(())
    }
}

/// A standard normal sample (Box-Muller).
fn gaussian(rng: &mut Rng) -> f64 {
    (-2.0 * rng.next_f64().ln()).sqrt() * (std::f64::consts::TAU * rng.next_f64()).cos()
}

impl Vla for ScriptedPickPlace {
    fn spec(&self) -> Result<VlaSpec> {
        Ok(VlaSpec {
            chunk_len: self.config.chunk_len,
            action_dim: ACTION_DIM as u32,
            images: Vec::new(),
            deterministic: self.config.noise == 0.0 && self.config.drop_probability == 0.0,
        })
    }

    fn predict(&mut self, observations: &[Observation], _instruction: &str, seed: u64) -> Result<Vec<f32>> {
        let mut rng = Rng::new(seed);
        let mut out = Vec::with_capacity(observations.len() * self.config.chunk_len as usize * ACTION_DIM);
        for observation in observations {
            self.chunk(observation, &mut rng, &mut out).map_err(|e| anyhow!(e))?;
        }
        Ok(out)
    }
}

fn create(context: &PluginContext) -> Result<ScriptedPickPlace> {
    ScriptedPickPlace::new(parse_plugin_config(&context.config_toml)?)
}

export_plugin!(Vla, create);

#[cfg(test)]
mod tests {
    use super::*;
    use vlaps_plugin_api::NamedVector;

    fn observation(eef: [f32; 3], opening: f32, object: [f32; 3], target: [f32; 3]) -> Observation {
        let v = |name: &str, values: Vec<f32>| NamedVector { name: name.into(), values };
        Observation {
            images: Vec::new(),
            vectors: vec![
                v("eef_pos", eef.to_vec()),
                v("gripper_qpos", vec![opening / 2.0, -opening / 2.0]),
                v("object_pos/cube", object.to_vec()),
                v("object_pos/plate", target.to_vec()),
            ],
        }
    }

    fn first_action(obs: &Observation) -> Vec<f32> {
        let mut expert = ScriptedPickPlace::new(parse_plugin_config("").unwrap()).unwrap();
        let chunk = expert.predict(std::slice::from_ref(obs), "", 0).unwrap();
        assert_eq!(chunk.len(), 4 * 7);
        chunk[..7].to_vec()
    }

    #[test]
    fn phases_follow_from_the_observation() {
        let (cube, plate) = ([0.0, 0.0, 0.82], [0.0, 0.2, 0.805]);
        // Far above and beside the cube: move towards it with the gripper open.
        let a = first_action(&observation([-0.1, 0.0, 1.0], 0.08, cube, plate));
        assert!(a[0] > 0.0 && a[6] == -1.0, "{a:?}");
        // At the cube with the gripper open: close.
        let a = first_action(&observation([0.0, 0.0, 0.82], 0.08, cube, plate));
        assert_eq!(a[6], 1.0, "{a:?}");
        // Holding it low: lift first.
        let a = first_action(&observation([0.0, 0.0, 0.82], 0.04, cube, plate));
        assert!(a[2] > 0.0 && a[1].abs() < 1e-6 && a[6] == 1.0, "{a:?}");
        // Holding it above the plate, low enough: release.
        let a = first_action(&observation([0.0, 0.2, 0.84], 0.04, [0.0, 0.2, 0.84], plate));
        assert_eq!(a[6], -1.0, "{a:?}");
    }

    #[test]
    fn a_wide_object_counts_as_held_within_held_opening() {
        let (cube, plate) = ([0.0, 0.0, 0.82], [0.0, 0.2, 0.805]);
        // Fingers closed on a 6.6 cm can: not "held" for the default (cube-sized) range...
        let obs = observation([0.0, 0.0, 0.82], 0.066, cube, plate);
        assert_eq!(first_action(&obs)[2], 0.0, "default: keeps closing at the object");
        // ...but held, so lifted, with a range that includes the can's width.
        let config = parse_plugin_config("held_opening = [0.01, 0.075]").unwrap();
        let mut expert = ScriptedPickPlace::new(config).unwrap();
        let chunk = expert.predict(std::slice::from_ref(&obs), "", 0).unwrap();
        assert!(chunk[2] > 0.0 && chunk[6] == 1.0, "{:?}", &chunk[..7]);
    }

    #[test]
    fn missing_object_vectors_are_named() {
        let mut expert = ScriptedPickPlace::new(parse_plugin_config("object = \"bowl\"").unwrap()).unwrap();
        let obs = observation([0.0; 3], 0.0, [0.0; 3], [0.0; 3]);
        let err = expert.predict(&[obs], "", 0).unwrap_err().to_string();
        assert!(err.contains("object_pos/bowl"), "{err}");
    }
}
