//! `vlaps-host replay`: a sequence of actions (`.npy`, shape `(T, action_dim)`)
//! through the world model alone, one control step at a time, from an initial
//! state, as given (no wait steps are added). Writes one JSON line per step
//! with what the world observes after it, its success flag and timings: the
//! Rust half of the LIBERO fidelity check and speed comparison.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use vlaps_config::ExperimentConfig;
use vlaps_plugin_api::{Image, PluginKind, WorldModel};

use crate::boundary::CallWatch;
use crate::plugins;
use crate::prepare::find_task;
use crate::video;

pub struct ReplayOptions {
    pub task: Option<String>,
    pub init_state: u32,
    pub actions: PathBuf,
    pub out: PathBuf,
    pub cameras: Vec<String>,
    /// Where to write each rendered image as `<step>_<camera>.npy`, (H, W, 3).
    pub images: Option<PathBuf>,
    /// Where to write the replay's video, one frame per step (`--video`).
    pub video: Option<PathBuf>,
}

/// Why a replay stopped: bad input (nothing was stepped), or a failure while stepping.
pub enum ReplayError {
    Input(anyhow::Error),
    Run(anyhow::Error),
}

#[derive(Debug, Default)]
pub struct ReplaySummary {
    pub steps: usize,
    pub first_success: Option<usize>,
    pub step_s: f64,
    pub observe_s: f64,
}

/// A step's line: the observation's vectors, the success flag, and how long
/// the control step and the observation (with rendering) took.
fn line(
    step: usize,
    success: bool,
    observation: &vlaps_plugin_api::Observation,
    step_s: f64,
    observe_s: f64,
) -> serde_json::Value {
    let vectors: serde_json::Map<String, serde_json::Value> =
        observation.vectors.iter().map(|v| (v.name.to_string(), serde_json::json!(v.values.as_slice()))).collect();
    serde_json::json!({ "step": step, "success": success, "step_s": step_s, "observe_s": observe_s, "vectors": vectors })
}

pub fn replay(config: &ExperimentConfig, options: &ReplayOptions) -> Result<ReplaySummary, ReplayError> {
    let (mut world, actions, dim, filmed) = prepare(config, options).map_err(ReplayError::Input)?;
    let mut frames = Vec::new();
    let summary = run(&mut world, &actions, dim, options, filmed.as_deref().map(|camera| (camera, &mut frames)))
        .map_err(ReplayError::Run)?;
    if let Some(path) = &options.video {
        video::write_mp4(path, &frames, config.video_fps).map_err(ReplayError::Run)?;
    }
    Ok(summary)
}

type World = Box<dyn WorldModel>;

/// The world reset to the initial state, the actions, and with `--video` the
/// camera filmed (experiment.video_camera, else --cameras' first, else the
/// world's first), checked before anything is stepped.
fn prepare(config: &ExperimentConfig, options: &ReplayOptions) -> Result<(World, Vec<f32>, usize, Option<String>)> {
    let loaded = plugins::load("world", &config.world, PluginKind::WorldModel)?;
    let mut world = loaded.world(&std::sync::Arc::new(CallWatch::default()))?;
    let info = world.info()?;
    let wanted = options.task.as_deref().or(config.tasks.as_ref().and_then(|t| t.first()).map(String::as_str));
    let task = match wanted {
        None => 0,
        Some(name) => find_task(&info, name).context("--task")?,
    };
    let array = vlaps_npy::read(&options.actions).map_err(|e| anyhow!("{}: {e}", options.actions.display()))?;
    let dim = info.action_dim as usize;
    if array.shape.len() != 2 || array.shape[1] != dim {
        bail!("{}: actions must have shape (T, {dim}), found {:?}", options.actions.display(), array.shape);
    }
    let actions: Vec<f32> = array.data.iter().map(|&x| x as f32).collect();
    if let Some(dir) = &options.images {
        std::fs::create_dir_all(dir).with_context(|| format!("--images: creating {}", dir.display()))?;
    }
    let filmed = match &options.video {
        None => None,
        Some(_) => {
            video::check_encoder().context("--video")?;
            let camera = config
                .video_camera
                .clone()
                .or_else(|| options.cameras.first().cloned())
                .or_else(|| info.cameras.first().map(|c| c.name.clone()));
            match camera {
                Some(c) if info.cameras.iter().any(|w| w.name == c) => Some(c),
                Some(c) => bail!(
                    "--video: the world renders no camera \"{c}\" (it offers: {})",
                    info.cameras.iter().map(|w| w.name.as_str()).collect::<Vec<_>>().join(", ")
                ),
                None => bail!("--video: the world renders no camera"),
            }
        }
    };
    world.reset(task as u32, options.init_state).map_err(|e| anyhow!("--init-state {}: {e:#}", options.init_state))?;
    Ok((world, actions, dim, filmed))
}

/// Steps the world, already reset to the initial state, through `actions`;
/// `filmed` keeps a camera's frame of every observation.
fn run(
    world: &mut World,
    actions: &[f32],
    dim: usize,
    options: &ReplayOptions,
    mut filmed: Option<(&str, &mut Vec<Image>)>,
) -> Result<ReplaySummary> {
    let mut cameras = options.cameras.clone();
    if let Some((camera, _)) = &filmed {
        if !cameras.iter().any(|c| c == camera) {
            cameras.push(camera.to_string());
        }
    }
    let file = std::fs::File::create(&options.out).with_context(|| format!("creating {}", options.out.display()))?;
    let mut out = std::io::BufWriter::new(file);
    let mut summary = ReplaySummary::default();
    let mut observe = |world: &mut World, step: usize| {
        let start = Instant::now();
        let mut observation = world.observe(&cameras).context("observe")?;
        let seconds = start.elapsed().as_secs_f64();
        if let Some(dir) = &options.images {
            for image in observation.images.iter() {
                let path = dir.join(format!("{step}_{}.npy", image.name));
                let pixels: Vec<f64> = image.pixels.iter().map(|&p| p as f64).collect();
                let shape = [image.height as usize, image.width as usize, 3];
                vlaps_npy::write(&path, &shape, &pixels, vlaps_npy::Dtype::F32)
                    .map_err(|e| anyhow!("{}: {e}", path.display()))?;
            }
        }
        if let Some((camera, frames)) = filmed.as_mut() {
            let at = observation
                .images
                .iter()
                .position(|i| i.name == *camera)
                .with_context(|| format!("observe returned no image of camera \"{camera}\""))?;
            frames.push(if options.cameras.iter().any(|c| c == camera) {
                observation.images[at].clone()
            } else {
                observation.images.remove(at)
            });
        }
        Ok::<_, anyhow::Error>((observation, seconds))
    };
    let (observation, observe_s) = observe(world, 0)?;
    writeln!(out, "{}", line(0, false, &observation, 0.0, observe_s))?;
    for (i, action) in actions.chunks_exact(dim).enumerate() {
        let start = Instant::now();
        let outcome = world.step(action).with_context(|| format!("step {}", i + 1))?;
        let step_s = start.elapsed().as_secs_f64();
        if let Some(failure) = outcome.failure {
            out.flush()?;
            bail!("step {}: {failure} (the steps before it are in {})", i + 1, options.out.display());
        }
        let (observation, observe_s) = observe(world, i + 1)?;
        writeln!(out, "{}", line(i + 1, outcome.success, &observation, step_s, observe_s))?;
        summary.steps += 1;
        summary.step_s += step_s;
        summary.observe_s += observe_s;
        if outcome.success && summary.first_success.is_none() {
            summary.first_success = Some(i + 1);
        }
    }
    out.flush()?;
    Ok(summary)
}
