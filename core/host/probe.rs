//! `vlaps-host check --probe`: the plugin contract probe of
//! `vlaps-plugin-test-support` on the plugins a config loads, through the
//! host's boundary (timeouts, caught panics) as a run calls them.

use std::sync::Arc;

use anyhow::{Context, Result};
use vlaps_plugin_api::WorldModel;
use vlaps_plugin_test_support::{probe_vla, probe_world, Probe};

use crate::boundary::CallWatch;
use crate::prepare::Prepared;

/// Probes the variant's world (and real world) and VLA; a broken contract is
/// an error that names the plugin, the method and the first step it broke at.
pub fn probe(prepared: &Prepared) -> Result<String> {
    let mut instances = prepared.instances(&Arc::new(CallWatch::default()))?;
    let (real_task, _) = prepared.tasks.first().context("the experiment selects no task to probe")?;
    let search_task = prepared.search_tasks.first().copied().unwrap_or(*real_task);
    let mut lines = Vec::new();
    let mut worlds: Vec<(&str, &mut Box<dyn WorldModel>, u32)> = vec![("world", &mut instances.world, search_task)];
    if let Some(real) = instances.real_world.as_mut() {
        worlds.push(("real_world", real, *real_task));
    }
    for (section, world, task) in worlds {
        let record =
            if section == "world" { &prepared.world.record } else { &prepared.real_world.as_ref().unwrap().record };
        let probe = Probe { task, ..Probe::default() };
        let report = probe_world(world.as_mut(), &probe)
            .with_context(|| format!("[{section}] plugin {}: the contract probe failed", record.name))?;
        lines.push(format!(
            "probe: [{section}] {}: {} random steps on task {task} ({} resets): a restored state steps as the saved one, \
             byte for byte ({} state bytes), observations after a restore are those stepped into, forks are independent",
            record.name, report.steps, report.resets, report.state_bytes
        ));
    }
    let world = &mut instances.world;
    world.reset(search_task, 0)?;
    let images = instances.vla.spec()?.images;
    let observation = world.observe(&images)?;
    let instruction = world.instruction()?;
    let cameras: Vec<String> = world.info()?.cameras.into_iter().map(|c| c.name).collect();
    let report = probe_vla(instances.vla.as_mut(), &observation, &instruction, &cameras)
        .with_context(|| format!("[vla] plugin {}: the contract probe failed", prepared.vla.record.name))?;
    lines.push(format!(
        "probe: [vla] {}: chunks of {} x {}, finite, for one observation and for a batch{}{}",
        prepared.vla.record.name,
        report.chunk_len,
        report.action_dim,
        if report.deterministic { ", the same again (declared deterministic)" } else { "" },
        report.value.map_or(String::new(), |v| format!("; value {v:.3} in [0, 1], the same in a batch"))
    ));
    Ok(lines.join("\n") + "\n")
}
