//! `vlaps-host record`: demonstrations from a policy (a scripted expert, say),
//! written as robomimic-style HDF5, which h5py, robomimic and LIBERO's loaders read:
//!
//! ```text
//! data                       attrs: total (samples), env_args (JSON: the resolved config),
//!                            execution_noise (with --execution-noise: "sigma S on action dimensions A..B")
//! data                       attrs: mode (vla_only or vlaps), vla (plugin, version, library), vla_digest, git_revision
//! data/demo_<i>              attrs: num_samples, instruction, task, init_state, seed, episode (its key),
//!                            success; VLAPS: decisions, solved_decisions
//! data/demo_<i>/actions      float32 (T, A)
//! data/demo_<i>/rewards      float32 (T,)
//! data/demo_<i>/dones        uint8 (T,)
//! data/demo_<i>/obs/<camera>_image   uint8 (T, H, W, 3)
//! data/demo_<i>/obs/<vector>         float32 (T, d)   ('/' in names becomes '__')
//! ```

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use hdf5::types::VarLenUnicode;
use vlaps_search::rng::Rng;
use vlaps_search::{record_episode, ActionSource, Mode, RecordSettings, Recording};

use crate::identity::{self, Planned};
use crate::prepare::Prepared;
use crate::run::run_planned;

pub struct RecordOptions<'a> {
    pub out: &'a Path,
    pub settings: RecordSettings,
    /// `vla_only`: the VLA alone (a scripted expert, say); `vlaps`: VLAPS
    /// episodes, their executed actions replayed to record what was seen.
    pub mode: Mode,
    /// With `mode` vlaps: replay the episodes this run directory already
    /// played (saved with `experiment.save_actions`) instead of playing them.
    pub from: Option<&'a Path>,
    /// Keep failed episodes too.
    pub all: bool,
    pub quiet: bool,
}

fn text(value: &str) -> Result<VarLenUnicode> {
    value.parse::<VarLenUnicode>().map_err(|e| anyhow!("{e}"))
}

/// One episode's demonstration, with where it came from.
struct Demonstration {
    recording: Recording,
    key: String,
    task: String,
    instruction: String,
    init_state: u32,
    seed: u64,
    /// VLAPS episodes: decisions searched and those a simulated success ended.
    decisions: Option<(u32, u32)>,
}

pub fn record(prepared: &Prepared, options: &RecordOptions) -> Result<(usize, usize)> {
    let file = hdf5::File::create(options.out).with_context(|| format!("creating {}", options.out.display()))?;
    let data = file.group("/").and_then(|g| g.create_group("data"))?;
    describe_file(&data, prepared, options)?;
    let mut writer =
        Writer { data, options, action_dim: prepared.chunk_shape.action_dim as usize, kept: 0, tried: 0, samples: 0 };
    match options.mode {
        Mode::VlaOnly => policy_demonstrations(prepared, &mut writer)?,
        Mode::Vlaps => vlaps_demonstrations(prepared, &mut writer)?,
    }
    writer.data.new_attr::<u64>().create("total")?.write_scalar(&(writer.samples as u64))?;
    Ok((writer.kept, writer.tried))
}

/// The file's provenance: the resolved config, the mode, the VLA, the revision.
fn describe_file(data: &hdf5::Group, prepared: &Prepared, options: &RecordOptions) -> Result<()> {
    data.new_attr::<VarLenUnicode>()
        .create("env_args")?
        .write_scalar(&text(&serde_json::to_string(&prepared.resolved)?)?)?;
    let vla = &prepared.vla.record;
    for (name, value) in [
        ("mode", options.mode.name().to_string()),
        ("vla", format!("{} {} ({})", vla.name, vla.version, vla.path.display())),
        ("vla_digest", prepared.vla_digest.clone()),
        ("git_revision", env!("VLAPS_GIT_REVISION").to_string()),
    ] {
        data.new_attr::<VarLenUnicode>().create(name)?.write_scalar(&text(&value)?)?;
    }
    if let Some(noise) = &options.settings.execution_noise {
        let described = format!("sigma {} on action dimensions {}..{}", noise.sigma, noise.dims.start, noise.dims.end);
        data.new_attr::<VarLenUnicode>().create("execution_noise")?.write_scalar(&text(&described)?)?;
    }
    Ok(())
}

/// Writes the demonstrations worth keeping, and counts.
struct Writer<'a> {
    data: hdf5::Group,
    options: &'a RecordOptions<'a>,
    action_dim: usize,
    kept: usize,
    tried: usize,
    samples: usize,
}

impl Writer<'_> {
    /// Says how the episode went, and keeps it if it succeeded (any, with `--all`).
    fn offer(&mut self, demonstration: Demonstration) -> Result<()> {
        self.tried += 1;
        let recording = &demonstration.recording;
        if !self.options.quiet {
            eprintln!(
                "[{}] {}#{} seed {}: {} in {} steps",
                self.tried,
                demonstration.task,
                demonstration.init_state,
                demonstration.seed,
                if recording.success { "success" } else { "failure" },
                recording.rewards.len()
            );
        }
        if recording.rewards.is_empty() || !(recording.success || self.options.all) {
            return Ok(());
        }
        let demo = self.data.create_group(&format!("demo_{}", self.kept))?;
        write_demo(&demo, recording, self.action_dim)?;
        write_provenance(&demo, &demonstration)?;
        self.samples += recording.rewards.len();
        self.kept += 1;
        Ok(())
    }
}

/// The VLA alone, one action at a time.
fn policy_demonstrations(prepared: &Prepared, writer: &mut Writer) -> Result<()> {
    let mut instances = prepared.instances(&std::sync::Arc::new(crate::boundary::CallWatch::default()))?;
    for (task_index, task) in &prepared.tasks {
        for init_state in prepared.init_states(task) {
            for &seed in &prepared.config.seeds {
                let stream = (*task_index as u64) << 32 | init_state as u64;
                let recording = record_episode(
                    instances.world.as_mut(),
                    instances.vla.as_mut(),
                    &prepared.config.search,
                    &prepared.config.episode,
                    &writer.options.settings,
                    *task_index,
                    init_state,
                    ActionSource::Policy { seed: Rng::derive(seed, stream).next_u64() },
                )
                .map_err(|e| anyhow!("recording task \"{}\" init state {init_state} seed {seed}: {e}", task.name))?;
                writer.offer(Demonstration {
                    recording,
                    key: identity::episode_key(&prepared.name, Mode::VlaOnly, &task.name, init_state, seed),
                    task: task.name.to_string(),
                    instruction: task.instruction.to_string(),
                    init_state,
                    seed,
                    decisions: None,
                })?;
            }
        }
    }
    Ok(())
}

/// VLAPS's executed episodes, played here as `run` would or read from a run
/// that played them (`--from`), each replayed to record what the policy saw.
fn vlaps_demonstrations(prepared: &Prepared, writer: &mut Writer) -> Result<()> {
    let variants = std::slice::from_ref(prepared);
    let planned = identity::plan(variants)?;
    let watch = std::sync::Arc::new(crate::boundary::CallWatch::default());
    let mut cache = std::collections::HashMap::new();
    let settings = &writer.options.settings;
    match writer.options.from {
        None => {
            for p in planned.iter().filter(|p| p.mode == Mode::Vlaps) {
                let outcome = run_planned(variants, p, &mut cache, &watch)
                    .with_context(|| format!("episode {} (recording VLAPS demonstrations)", p.key))?;
                let executed = Executed {
                    success: outcome.success,
                    actions: outcome.actions,
                    decisions: (outcome.decisions, outcome.solved_decisions),
                };
                writer.offer(replay(prepared, p, &executed, &mut cache, &watch, settings)?)?;
            }
        }
        Some(run) => {
            for (p, executed) in executed_in(run, &planned, writer.options.all)? {
                writer.offer(replay(prepared, p, &executed, &mut cache, &watch, settings)?)?;
            }
        }
    }
    if writer.tried == 0 {
        bail!("no VLAPS episode to record (experiment.modes, or the run's records)");
    }
    Ok(())
}

/// What an episode executed, to be replayed.
struct Executed {
    success: bool,
    /// Row-major `[steps, action_dim]`.
    actions: Vec<f32>,
    /// Decisions searched, and those a simulated success ended.
    decisions: (u32, u32),
}

/// Replays `executed` from the episode's initial state, one action at a time,
/// recording what the policy saw before each.
fn replay(
    prepared: &Prepared,
    p: &Planned,
    executed: &Executed,
    cache: &mut std::collections::HashMap<usize, crate::prepare::Instances>,
    watch: &std::sync::Arc<crate::boundary::CallWatch>,
    settings: &RecordSettings,
) -> Result<Demonstration> {
    let instances = match cache.entry(p.variant) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(e) => e.insert(prepared.instances(watch)?),
    };
    let world = instances.real_world.as_mut().unwrap_or(&mut instances.world);
    let recording = record_episode(
        world.as_mut(),
        instances.vla.as_mut(),
        &prepared.config.search,
        &prepared.config.episode,
        settings,
        p.task_index,
        p.init_state,
        ActionSource::Executed(&executed.actions),
    )
    .with_context(|| format!("replaying episode {} to record it", p.key))?;
    // A world that does not replay its own executed actions to the same end
    // gives no demonstration of what VLAPS did.
    if recording.success != executed.success {
        bail!(
            "episode {}: VLAPS's executed actions replayed from the initial state {} where the episode {}; \
             the world is not deterministic (check --probe tells why)",
            p.key,
            if recording.success { "succeeded" } else { "failed" },
            if executed.success { "succeeded" } else { "failed" }
        );
    }
    Ok(Demonstration { recording, ..demonstration_of(prepared, p, Some(executed.decisions)) })
}

/// The VLAPS episodes of the run in `dir` (successes only unless `all`), in
/// plan order, with their saved actions; refused if its records are another
/// experiment's or lack their actions.
fn executed_in<'p>(dir: &Path, planned: &'p [Planned], all: bool) -> Result<Vec<(&'p Planned, Executed)>> {
    let out = crate::results::OutputDir::new(dir);
    let records = out.read_finished()?;
    if let Some(first) = identity::foreign(planned, &records).first() {
        bail!(
            "{}: episode {} is another experiment's (record --from needs the run's own config)",
            dir.display(),
            first.key
        );
    }
    let by_key: std::collections::HashMap<&str, &crate::results::EpisodeRecord> =
        records.iter().map(|r| (r.key.as_str(), r)).collect();
    let mut episodes = Vec::new();
    for p in planned.iter().filter(|p| p.mode == Mode::Vlaps) {
        let Some(record) = by_key.get(p.key.as_str()).filter(|r| r.error.is_none()) else { continue };
        if !(record.outcome.success || all) {
            continue;
        }
        let file = record.actions_file.as_ref().with_context(|| {
            format!(
                "{}: episode {} has no saved actions (run it with experiment.save_actions = true)",
                dir.display(),
                p.key
            )
        })?;
        let actions = vlaps_npy::read(&out.file(file))?.data.iter().map(|&x| x as f32).collect();
        let decisions = (record.outcome.decisions, record.outcome.solved_decisions);
        episodes.push((p, Executed { success: record.outcome.success, actions, decisions }));
    }
    Ok(episodes)
}

/// A planned episode's provenance, its recording to be filled in.
fn demonstration_of(prepared: &Prepared, p: &Planned, decisions: Option<(u32, u32)>) -> Demonstration {
    let task = &prepared.tasks.iter().find(|(i, _)| *i == p.task_index).expect("planned tasks are selected").1;
    Demonstration {
        recording: Recording::default(),
        key: p.key.clone(),
        task: p.task.clone(),
        instruction: task.instruction.to_string(),
        init_state: p.init_state,
        seed: p.seed,
        decisions,
    }
}

fn write_provenance(demo: &hdf5::Group, d: &Demonstration) -> Result<()> {
    for (name, value) in
        [("instruction", d.instruction.as_str()), ("task", d.task.as_str()), ("episode", d.key.as_str())]
    {
        demo.new_attr::<VarLenUnicode>().create(name)?.write_scalar(&text(value)?)?;
    }
    let numbers =
        [("num_samples", d.recording.rewards.len() as u64), ("init_state", d.init_state as u64), ("seed", d.seed)];
    for (name, value) in numbers {
        demo.new_attr::<u64>().create(name)?.write_scalar(&value)?;
    }
    if let Some((decisions, solved)) = d.decisions {
        for (name, value) in [("decisions", decisions), ("solved_decisions", solved)] {
            demo.new_attr::<u32>().create(name)?.write_scalar(&value)?;
        }
    }
    demo.new_attr::<u8>().create("success")?.write_scalar(&(d.recording.success as u8))?;
    Ok(())
}

fn write_demo(demo: &hdf5::Group, recording: &Recording, action_dim: usize) -> Result<()> {
    let steps = recording.rewards.len();
    demo.new_dataset::<f32>().shape((steps, action_dim)).create("actions")?.write_raw(&recording.actions)?;
    let rewards: Vec<f32> = recording.rewards.iter().map(|&r| r as f32).collect();
    demo.new_dataset::<f32>().shape(steps).create("rewards")?.write_raw(&rewards)?;
    let mut dones = vec![0u8; steps];
    dones[steps - 1] = recording.success as u8;
    demo.new_dataset::<u8>().shape(steps).create("dones")?.write_raw(&dones)?;
    let obs = demo.create_group("obs")?;
    let first = &recording.observations[0];
    for image in first.images.iter() {
        let (h, w) = (image.height as usize, image.width as usize);
        let mut pixels = Vec::with_capacity(steps.saturating_mul(image.pixels.len()));
        for o in &recording.observations {
            let frame =
                o.image(&image.name).filter(|f| (f.height, f.width) == (image.height, image.width) && f.is_whole());
            pixels.extend_from_slice(
                &frame.with_context(|| format!("camera '{}' missing or resized mid-episode", image.name))?.pixels,
            );
        }
        obs.new_dataset::<u8>()
            .shape((steps, h, w, 3))
            .create(format!("{}_image", image.name).as_str())?
            .write_raw(&pixels)?;
    }
    for vector in first.vectors.iter() {
        let d = vector.values.len();
        let mut values = Vec::with_capacity(steps * d);
        for o in &recording.observations {
            match o.vector(&vector.name) {
                Some(v) if v.len() == d => values.extend_from_slice(v),
                _ => bail!("observation vector '{}' missing or resized mid-episode", vector.name),
            }
        }
        obs.new_dataset::<f32>()
            .shape((steps, d))
            .create(vector.name.replace('/', "__").as_str())?
            .write_raw(&values)?;
    }
    Ok(())
}
