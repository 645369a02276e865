//! Episodes that execute in one world while the search runs in another
//! (`[real_world]`): toy worlds whose step sizes differ (a wrong model), a
//! misbehaving child behind the libero-env plugin, and LIBERO's own env
//! against the exported MuJoCo scene (ignored: needs tools/libero/setup).

mod common;

use common::{records, repo, scratch, summary};

fn toy_run(name: &str, extra: &[String]) -> (common::Output, std::path::PathBuf) {
    let out = scratch(name);
    let mut sets = vec!["experiment.tasks=[\"corridor\"]", "experiment.init_states=\"0..4\"", "search.iterations=30"];
    sets.extend(extra.iter().map(String::as_str));
    (common::toy_run(&out, &[], &sets), out)
}

#[test]
fn a_real_world_decides_success_and_the_models_verdicts_are_recorded_beside() {
    // The same world as its own real world: the model is right about everything.
    let (same, out) = toy_run("real-world-same", &["real_world.plugin=\"toy-world\"".into()]);
    assert_eq!(same.code, 0, "{}", same.stderr);
    let alone = toy_run("real-world-none", &[]).1;
    for (with, without) in records(&out).iter().zip(records(&alone)) {
        assert_eq!(with["success"], without["success"], "a synced copy of the same world changes nothing");
        assert_eq!(with["steps"], without["steps"]);
        assert_eq!(with["model_success"], with["success"]);
        assert!(with.get("model_disagreements").is_none());
        assert!(without.get("model_success").is_none());
    }
    // A real world whose steps are 30% longer than the model's: the model's
    // verdicts on what was executed now differ from what happened.
    let (wrong, out) = toy_run(
        "real-world-wrong",
        &["real_world.plugin=\"toy-world\"".into(), "real_world.config.step_size=0.039".into()],
    );
    assert_eq!(wrong.code, 0, "{}", wrong.stderr);
    let rows = records(&out);
    let disagreements: u64 = rows.iter().map(|r| r["model_disagreements"].as_u64().unwrap_or(0)).sum();
    assert!(disagreements > 0, "{rows:?}");
    let vlaps = &summary(&out)["modes"]["vlaps"];
    let model = &vlaps["model"];
    let (held, claimed) = (model["transferred"].as_u64().unwrap(), model["successes"].as_u64().unwrap());
    let real: u64 =
        rows.iter().filter(|r| r["mode"] == "vlaps" && r["success"] == true && r["model_success"] == true).count()
            as u64;
    assert_eq!(held, real);
    assert!(claimed >= held);
    let table = std::fs::read_to_string(out.join("table.txt")).unwrap();
    assert!(table.contains("The real world against the search world's verdicts"), "{table}");
}

#[test]
fn a_real_world_must_have_the_tasks_and_cameras_the_run_needs() {
    let (run, _) =
        toy_run("real-world-tasks", &["real_world.plugin=\"toy-world\"".into(), "world.config.tasks=[\"pit\"]".into()]);
    assert_eq!(run.code, 2, "{}", run.stderr);
    assert!(run.stderr.contains("the search world [world] must have every task it runs"), "{}", run.stderr);
    assert!(run.stderr.contains("the world has no task \"corridor\""), "{}", run.stderr);
}

#[test]
fn a_dying_libero_child_loses_its_episode_only() {
    let python = repo().join(".deps/torch-venv/bin/python");
    let server = repo().join("tests/servers/misbehaving_world.py");
    let (run, out) = toy_run(
        "real-world-child-dies",
        &[
            "real_world.plugin=\"libero-env\"".into(),
            "real_world.config.libero=\"die\"".into(),
            format!("real_world.config.python=\"{}\"", python.display()),
            format!("real_world.config.server=\"{}\"", server.display()),
            "experiment.on_episode_error=\"continue\"".into(),
            "experiment.modes=[\"vla_only\"]".into(),
            "episode.wait_steps=0".into(),
        ],
    );
    assert_eq!(run.code, 1, "{}", run.stderr);
    let rows = records(&out);
    let errored: Vec<u64> =
        rows.iter().filter(|r| r["error"].is_string()).map(|r| r["init_state"].as_u64().unwrap()).collect();
    assert_eq!(errored, vec![1], "{rows:?}");
    let error = rows.iter().find(|r| r["error"].is_string()).unwrap()["error"].as_str().unwrap().to_string();
    assert!(error.contains("exit status: 3") && error.contains("dying on purpose"), "{error}");
    let finished: Vec<u64> =
        rows.iter().filter(|r| r["error"].is_null()).map(|r| r["init_state"].as_u64().unwrap()).collect();
    assert_eq!(finished.len(), 3, "the other episodes finish, on a new child: {rows:?}");
}

/// Smooth pseudo-random 7-D actions, the gripper toggling now and then.
fn random_actions(seed: u64, steps: usize) -> Vec<f32> {
    let mut state = seed;
    let mut next = move || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 33) as f64 / (1u64 << 31) as f64 * 2.0 - 1.0
    };
    let (mut velocity, mut gripper) = ([0.0f64; 6], -1.0f32);
    let mut actions = Vec::with_capacity(steps * 7);
    for _ in 0..steps {
        for v in &mut velocity {
            *v = 0.8 * *v + 0.3 * next();
        }
        if next() > 0.9 {
            gripper = -gripper;
        }
        actions.extend(velocity.iter().map(|&v| v.clamp(-1.0, 1.0) as f32));
        actions.push(gripper);
    }
    actions
}

fn largest_difference(a: &vlaps_plugin_api::PortableState, b: &vlaps_plugin_api::PortableState, field: &str) -> f64 {
    let (x, y) = (a.get(field).unwrap(), b.get(field).unwrap());
    assert_eq!(x.len(), y.len(), "{field}");
    x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max)
}

/// A world-model plugin's library beside the host binary, as the host loads it.
struct Loaded(vlaps_plugin_api::abi::AbiWorldModelBox);

impl Loaded {
    fn new(plugin: &str, config_toml: &str) -> Loaded {
        use vlaps_plugin_api::abi::{AbiContext, PluginInstance, VlapsPluginRef};
        let library = std::path::Path::new(env!("CARGO_BIN_EXE_vlaps-host"))
            .with_file_name(format!("libvlaps_plugin_{plugin}.so"));
        let header = abi_stable::library::lib_header_from_path(&library)
            .unwrap_or_else(|e| panic!("{}: {e}", library.display()));
        let module = header.init_root_module::<VlapsPluginRef>().unwrap();
        let context = AbiContext {
            config_toml: config_toml.into(),
            base_dir: repo().join("configs").display().to_string().into(),
        };
        match module.create()(vlaps_plugin_api::PluginKind::WorldModel, &context).into_result() {
            Ok(PluginInstance::WorldModel(world)) => Loaded(world),
            Ok(_) => panic!("{plugin} is not a world-model plugin"),
            Err(e) => panic!("{plugin}: {e}"),
        }
    }
    fn reset(&mut self, task: u32, init_state: u32) {
        self.0.reset(task, init_state).unwrap();
    }
    fn step(&mut self, actions: &[f32]) -> bool {
        self.0.step(abi_stable::std_types::RSlice::from_slice(actions)).unwrap().success
    }
    fn export(&self) -> vlaps_plugin_api::PortableState {
        (&self.0.export_state().unwrap()).into()
    }
    fn import(&mut self, state: &vlaps_plugin_api::PortableState) {
        self.0.import_state(&state.into()).unwrap();
    }
    fn observe(&mut self) -> vlaps_plugin_api::Observation {
        (&self.0.observe(abi_stable::std_types::RSlice::from_slice(&[])).unwrap()).into()
    }
}

#[test]
#[ignore = "needs LIBERO and its export: tools/libero/setup libero_object/0"]
fn libero_and_the_exported_scene_agree_after_a_sync_either_way() {
    let objects = ["alphabet_soup_1_main", "basket_1_main"];
    let mut libero = Loaded::new("libero_env", &format!("libero = \"libero_object/0\"\nobjects = {objects:?}"));
    let mut model =
        Loaded::new("mujoco", &format!("libero = \"libero_object/0\"\n[observation]\nobjects = {objects:?}"));
    libero.reset(0, 1);
    model.reset(0, 1);
    let waits: Vec<f32> = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0].repeat(10);
    libero.step(&waits);
    libero.step(&random_actions(1, 30));
    // LIBERO -> model: what a decision does. LIBERO's observations agree at
    // once (the world's own `eef_pos` and `object_pos/*` are recomputed after
    // an import, as after any restore: see docs/libero.md)...
    model.import(&libero.export());
    let (seen, modelled) = (libero.observe(), model.observe());
    for name in [
        "robot0_eef_pos",
        "robot0_eef_quat",
        "robot0_joint_pos",
        "robot0_gripper_qpos",
        "alphabet_soup_1_pos",
        "basket_1_quat",
    ] {
        let (a, b) = (seen.vector(name).unwrap(), modelled.vector(name).unwrap());
        let gap = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(gap <= 1e-6, "{name}: {a:?} vs {b:?}");
    }
    // ...and 40 more steps keep them together to the fidelity figures (docs/libero.md).
    let actions = random_actions(2, 40);
    assert_eq!(libero.step(&actions), model.step(&actions));
    let (a, b) = (libero.export(), model.export());
    eprintln!("LIBERO -> model, 40 steps on: qpos within {:.1e}", largest_difference(&a, &b, "qpos"));
    assert!(largest_difference(&a, &b, "qpos") < 1e-6, "qpos differs by {}", largest_difference(&a, &b, "qpos"));
    // Model -> LIBERO: the other way round, as a search inside LIBERO's env would.
    libero.import(&b);
    let actions = random_actions(3, 40);
    libero.step(&actions);
    model.step(&actions);
    let (a, b) = (libero.export(), model.export());
    eprintln!("model -> LIBERO, 40 steps on: qpos within {:.1e}", largest_difference(&a, &b, "qpos"));
    assert!(largest_difference(&a, &b, "qpos") < 1e-6, "qpos differs by {}", largest_difference(&a, &b, "qpos"));
    assert!(largest_difference(&a, &b, "observation/robot0_eef_pos") < 1e-6);
}

#[test]
#[ignore = "needs LIBERO and its export: tools/libero/setup libero_object/0 libero_spatial/0 libero_goal/0 libero_10/0"]
fn libero_observes_the_goal_as_the_exported_scene_does() {
    // A region inside a basket (Object), a plate's body (Spatial), a drawer to
    // open (Goal: the handle and joint fields) and two placements (LIBERO-10).
    for (task, inside) in
        [("libero_object/0", 1.0), ("libero_spatial/0", 0.0), ("libero_goal/0", 0.0), ("libero_10/0", 1.0)]
    {
        let mut libero = Loaded::new("libero_env", &format!("libero = \"{task}\"\ngoal = true"));
        let mut model = Loaded::new("mujoco", &format!("libero = \"{task}\"\n[observation]\ngoal = true"));
        libero.reset(0, 2);
        model.reset(0, 2);
        libero.step(&random_actions(4, 30));
        model.import(&libero.export());
        // Both worlds' bodies are where the last substep began (an import
        // recomputes them), so they are compared a few steps after the sync.
        let actions = random_actions(5, 10);
        assert_eq!(libero.step(&actions), model.step(&actions));
        let (seen, modelled) = (libero.observe(), model.observe());
        let names = [
            "goal/object_pos",
            "goal/object_quat",
            "goal/target_pos",
            "goal/target_quat",
            "goal/target_inside",
            "goal/subgoal",
            "goal/subgoals_left",
            "goal/handle_pos",
            "goal/handle_quat",
            "goal/handle_box",
            "goal/joint_anchor",
            "goal/joint_axis",
            "goal/joint_hinge",
            "goal/joint_pos",
            "goal/joint_goal",
            "goal/joint_sense",
        ];
        for name in names {
            let (a, b) =
                (seen.vector(name).unwrap_or_else(|| panic!("{task}: no {name}")), modelled.vector(name).unwrap());
            let gap = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(gap <= 1e-6, "{task} {name}: {a:?} vs {b:?}");
        }
        assert_eq!(seen.vector("goal/target_inside").unwrap(), [inside]);
    }
}
