//! `vlaps-host record`: demonstrations from a policy (a scripted expert, say),
//! written as robomimic-style HDF5, which h5py, robomimic and LIBERO's loaders read:
//!
//! ```text
//! data                       attrs: total (samples), env_args (JSON: the resolved config),
//!                            execution_noise (with --execution-noise: "sigma S on action dimensions A..B")
//! data/demo_<i>              attrs: num_samples, instruction, task, init_state, seed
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
use vlaps_search::{record_episode, RecordSettings, Recording};

use crate::prepare::Prepared;

pub struct RecordOptions<'a> {
    pub out: &'a Path,
    pub settings: RecordSettings,
    /// Keep failed episodes too.
    pub all: bool,
    pub quiet: bool,
}

fn text(value: &str) -> Result<VarLenUnicode> {
    value.parse::<VarLenUnicode>().map_err(|e| anyhow!("{e}"))
}

pub fn record(prepared: &Prepared, options: &RecordOptions) -> Result<(usize, usize)> {
    let file = hdf5::File::create(options.out).with_context(|| format!("creating {}", options.out.display()))?;
    let data = file.group("/").and_then(|g| g.create_group("data"))?;
    data.new_attr::<VarLenUnicode>()
        .create("env_args")?
        .write_scalar(&text(&serde_json::to_string(&prepared.resolved)?)?)?;
    if let Some(noise) = &options.settings.execution_noise {
        let described = format!("sigma {} on action dimensions {}..{}", noise.sigma, noise.dims.start, noise.dims.end);
        data.new_attr::<VarLenUnicode>().create("execution_noise")?.write_scalar(&text(&described)?)?;
    }
    let mut instances = prepared.instances(&std::sync::Arc::new(crate::boundary::CallWatch::default()))?;
    let (mut kept, mut tried, mut samples) = (0usize, 0usize, 0usize);
    for (task_index, task) in &prepared.tasks {
        for init_state in prepared.init_states(task) {
            for &seed in &prepared.config.seeds {
                tried += 1;
                let stream = (*task_index as u64) << 32 | init_state as u64;
                let recording = record_episode(
                    instances.world.as_mut(),
                    instances.vla.as_mut(),
                    &prepared.config.search,
                    &prepared.config.episode,
                    &options.settings,
                    *task_index,
                    init_state,
                    Rng::derive(seed, stream).next_u64(),
                )
                .map_err(|e| anyhow!("recording task \"{}\" init state {init_state} seed {seed}: {e}", task.name))?;
                if !options.quiet {
                    eprintln!(
                        "[{tried}] {}#{init_state} seed {seed}: {} in {} steps",
                        task.name,
                        if recording.success { "success" } else { "failure" },
                        recording.rewards.len()
                    );
                }
                if recording.rewards.is_empty() || !(recording.success || options.all) {
                    continue;
                }
                let demo = data.create_group(&format!("demo_{kept}"))?;
                write_demo(&demo, &recording, prepared.chunk_shape.action_dim as usize)?;
                for (name, value) in [("instruction", task.instruction.as_str()), ("task", task.name.as_str())] {
                    demo.new_attr::<VarLenUnicode>().create(name)?.write_scalar(&text(value)?)?;
                }
                for (name, value) in
                    [("num_samples", recording.rewards.len() as u64), ("init_state", init_state as u64), ("seed", seed)]
                {
                    demo.new_attr::<u64>().create(name)?.write_scalar(&value)?;
                }
                demo.new_attr::<u8>().create("success")?.write_scalar(&(recording.success as u8))?;
                samples += recording.rewards.len();
                kept += 1;
            }
        }
    }
    data.new_attr::<u64>().create("total")?.write_scalar(&(samples as u64))?;
    Ok((kept, tried))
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
