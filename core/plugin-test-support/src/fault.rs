//! Fault injection for test fixtures: where a fixture plugin fails on purpose.

use serde::Deserialize;

/// Where an injected fault of a test fixture strikes: one episode (task and
/// initial state) and a step (worlds) or call (VLAs) counted from its start.
/// Written in a fixture's config as `{ task = "corridor", init_state = 3, at = 2 }`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fault {
    pub task: String,
    pub init_state: u32,
    pub at: u32,
}

impl Fault {
    /// Whether the fault strikes at count `at` of episode (`task`, `init_state`).
    pub fn strikes(fault: &Option<Fault>, task: &str, init_state: u32, at: u32) -> bool {
        fault.as_ref().is_some_and(|f| f.task == task && f.init_state == init_state && f.at == at)
    }
}
