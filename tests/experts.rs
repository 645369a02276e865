//! The goal-reading expert's skills on LIBERO's exported scenes, through the
//! host (configs/libero-expert.toml): each task needs one skill, or two
//! chained, and the expert must solve it on the first initial states.

mod common;
use common::{records, repo, scratch};

fn solved(name: &str, task: &str) -> Vec<bool> {
    let out = scratch(name);
    let config = repo().join("configs/libero-expert.toml");
    let result = common::run(
        config.to_str().unwrap(),
        &out,
        &["--quiet"],
        &[&format!("world.config.libero=\"{task}\""), "experiment.init_states=\"0..3\""],
    );
    assert_eq!(result.code, 0, "{task}: {}", result.stderr);
    let mut episodes: Vec<(u64, bool)> =
        records(&out).iter().map(|r| (r["init_state"].as_u64().unwrap(), r["success"].as_bool().unwrap())).collect();
    episodes.sort();
    episodes.into_iter().map(|(_, success)| success).collect()
}

#[test]
#[ignore = "needs LIBERO's export: tools/libero/setup libero_goal/0"]
fn the_expert_pulls_a_drawer_open_by_its_handle() {
    assert_eq!(solved("expert-drawer", "libero_goal/0"), [true; 3], "open the middle drawer of the cabinet");
}

#[test]
#[ignore = "needs LIBERO's export: tools/libero/setup libero_goal/7"]
fn the_expert_turns_a_knob() {
    assert_eq!(solved("expert-knob", "libero_goal/7"), [true; 3], "turn on the stove");
}

#[test]
#[ignore = "needs LIBERO's export: tools/libero/setup libero_goal/2"]
fn the_expert_places_onto_a_raised_surface() {
    assert_eq!(solved("expert-raised", "libero_goal/2"), [true; 3], "put the wine bottle on top of the cabinet");
}

#[test]
#[ignore = "needs LIBERO's export: tools/libero/setup libero_10/0"]
fn the_expert_chains_the_subgoals_of_a_two_part_goal() {
    assert_eq!(solved("expert-two-part", "libero_10/0"), [true; 3], "both the alphabet soup and the tomato sauce");
}

#[test]
#[ignore = "needs LIBERO's export: tools/libero/setup libero_10/5"]
fn the_expert_turns_a_held_object_to_fit_a_narrow_region() {
    assert_eq!(solved("expert-narrow-region", "libero_10/5"), [true; 3], "the book into the caddy's back compartment");
}
