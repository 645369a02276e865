//! The host's side of the plugin boundary: loaded plugin objects behind the
//! plain traits the search core drives. Every call is timed by the worker's
//! [`CallWatch`], so a watchdog can name a plugin that stopped answering, and
//! every error names the plugin and the method.

use std::sync::{Arc, Mutex};
use std::thread::ThreadId;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use vlaps_plugin_api::abi::abi_stable::std_types::{RResult, RSlice, RStr, RString, RVec};
use vlaps_plugin_api::abi::{
    plain_counters, AbiChunkDistanceBox, AbiObservation, AbiPortableState, AbiSelectionRuleBox, AbiVlaBox,
    AbiWorldModelBox,
};
use vlaps_plugin_api::{
    ChildStats, ChunkDistance, ChunkShape, Counter, Observation, Perturbation, PortableState, SelectionRule,
    StepOutcome, Vla, VlaSpec, WorldInfo, WorldModel,
};

use crate::plugins::PluginRecord;

/// A plugin call under way on one worker thread.
#[derive(Debug, Clone)]
pub struct OpenCall {
    pub plugin: Arc<PluginRecord>,
    pub method: &'static str,
    pub deadline: Instant,
    pub timeout: Duration,
}

impl OpenCall {
    pub fn describe_timeout(&self) -> String {
        format!(
            "{}, method `{}`: no answer within {} s ([{}] timeout_s); the call was abandoned",
            self.plugin.describe(),
            self.method,
            self.timeout.as_secs_f64(),
            self.plugin.section
        )
    }
}

/// What one worker is calling, if anything, by thread (its search's world
/// copies call from threads of their own); read by the watchdog.
#[derive(Debug, Default)]
pub struct CallWatch {
    open: Mutex<Vec<(ThreadId, OpenCall)>>,
}

impl CallWatch {
    /// An open call that has run past its deadline, if any.
    pub fn overdue(&self, now: Instant) -> Option<OpenCall> {
        let open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        open.iter().map(|(_, call)| call).find(|call| now >= call.deadline).cloned()
    }

    fn set(&self, call: Option<OpenCall>) {
        let thread = std::thread::current().id();
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        open.retain(|(t, _)| *t != thread);
        open.extend(call.map(|call| (thread, call)));
    }
}

/// Who a plugin object is, and the watch its calls report to.
#[derive(Clone)]
pub struct Boundary {
    pub plugin: Arc<PluginRecord>,
    pub timeout: Option<Duration>,
    pub watch: Arc<CallWatch>,
}

impl Boundary {
    fn call<T>(&self, method: &'static str, f: impl FnOnce() -> RResult<T, RString>) -> Result<T> {
        if let Some(timeout) = self.timeout {
            self.watch.set(Some(OpenCall {
                plugin: self.plugin.clone(),
                method,
                deadline: Instant::now() + timeout,
                timeout,
            }));
        }
        let result = f();
        if self.timeout.is_some() {
            self.watch.set(None);
        }
        result.into_result().map_err(|message| anyhow!("{}, method `{method}`: {message}", self.plugin.describe()))
    }
}

pub struct HostWorld {
    pub inner: AbiWorldModelBox,
    pub boundary: Boundary,
}

impl WorldModel for HostWorld {
    fn info(&self) -> Result<WorldInfo> {
        self.boundary.call("info", || self.inner.info()).map(Into::into)
    }
    fn reset(&mut self, task: u32, init_state: u32) -> Result<()> {
        let inner = &mut self.inner;
        self.boundary.call("reset", || inner.reset(task, init_state))
    }
    fn save_state(&self) -> Result<Vec<u8>> {
        self.boundary.call("save_state", || self.inner.save_state()).map(RVec::into_vec)
    }
    fn restore_state(&mut self, state: &[u8]) -> Result<()> {
        let inner = &mut self.inner;
        self.boundary.call("restore_state", || inner.restore_state(RSlice::from_slice(state)))
    }
    fn step(&mut self, actions: &[f32]) -> Result<StepOutcome> {
        let inner = &mut self.inner;
        self.boundary.call("step", || inner.step(RSlice::from_slice(actions))).map(Into::into)
    }
    fn observe(&mut self, images: &[String]) -> Result<vlaps_plugin_api::Observation> {
        let names: Vec<RString> = images.iter().map(|s| RString::from(s.as_str())).collect();
        let inner = &mut self.inner;
        self.boundary.call("observe", || inner.observe(RSlice::from_slice(&names))).map(|o| Observation::from(&o))
    }
    fn instruction(&self) -> Result<String> {
        self.boundary.call("instruction", || self.inner.instruction()).map(RString::into_string)
    }
    fn fork(&self) -> Result<Box<dyn WorldModel>> {
        let inner = self.boundary.call("fork", || self.inner.fork())?;
        Ok(Box::new(HostWorld { inner, boundary: self.boundary.clone() }))
    }
    fn export_state(&self) -> Result<PortableState> {
        self.boundary.call("export_state", || self.inner.export_state()).map(|s| PortableState::from(&s))
    }
    fn import_state(&mut self, state: &PortableState) -> Result<()> {
        let state = AbiPortableState::from(state);
        let inner = &mut self.inner;
        self.boundary.call("import_state", || inner.import_state(&state))
    }
    fn perturb(&mut self, perturbation: &Perturbation, seed: u64) -> Result<()> {
        let inner = &mut self.inner;
        self.boundary.call("perturb", || inner.perturb(perturbation.into(), seed))
    }
}

pub struct HostVla {
    pub inner: AbiVlaBox,
    pub boundary: Boundary,
}

impl Vla for HostVla {
    fn spec(&self) -> Result<VlaSpec> {
        self.boundary.call("spec", || self.inner.spec()).map(Into::into)
    }
    fn counters(&self) -> Result<Vec<Counter>> {
        self.boundary.call("counters", || self.inner.counters()).map(plain_counters)
    }
    fn predict(&mut self, observations: &[Observation], instruction: &str, seed: u64) -> Result<Vec<f32>> {
        let batch: Vec<AbiObservation> = observations.iter().map(AbiObservation::from).collect();
        let inner = &mut self.inner;
        self.boundary
            .call("predict", || inner.predict(RSlice::from_slice(&batch), RStr::from_str(instruction), seed))
            .map(RVec::into_vec)
    }
    fn values(&mut self, observations: &[Observation], instruction: &str) -> Result<Vec<f32>> {
        let batch: Vec<AbiObservation> = observations.iter().map(AbiObservation::from).collect();
        let inner = &mut self.inner;
        self.boundary
            .call("values", || inner.values(RSlice::from_slice(&batch), RStr::from_str(instruction)))
            .map(RVec::into_vec)
    }
}

pub struct HostDistance {
    pub inner: AbiChunkDistanceBox,
    pub boundary: Boundary,
}

impl ChunkDistance for HostDistance {
    fn distances(&self, query: &[f32], chunks: &[f32], shape: ChunkShape) -> Result<Vec<f64>> {
        self.boundary
            .call("distances", || self.inner.distances(RSlice::from_slice(query), RSlice::from_slice(chunks), shape))
            .map(RVec::into_vec)
    }
}

pub struct HostSelection {
    pub inner: AbiSelectionRuleBox,
    pub boundary: Boundary,
}

impl SelectionRule for HostSelection {
    fn select(&self, children: &[ChildStats], parent_visits: u32) -> Result<usize> {
        self.boundary
            .call("select", || self.inner.select(RSlice::from_slice(children), parent_visits))
            .map(|i| i as usize)
    }
}
