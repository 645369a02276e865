//! Behaviour of the MuJoCo world on the shipped Panda scene and small test models.

use super::*;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The shipped pick-and-place task, with `extra` TOML appended to its config.
fn panda(extra: &str) -> MujocoWorld {
    panda_with("", extra)
}

/// The same with `top` TOML (top-level keys) before the task.
fn panda_with(top: &str, extra: &str) -> MujocoWorld {
    let text = format!(
        r#"{top}
[[tasks]]
name = "pick-place"
scene = "configs/panda/scene.xml"
keyframe = "home"
instruction = "put the red cube on the green plate"
goal = [{{ predicate = "on", object = "cube", target = "plate" }}]
{extra}
"#
    );
    let config: Config = parse_plugin_config(&text).unwrap();
    MujocoWorld::new(config, repo()).unwrap()
}

fn eef(world: &mut MujocoWorld) -> [f64; 3] {
    let obs = world.observation(&[]).unwrap();
    let p = obs.vector("eef_pos").unwrap();
    [p[0] as f64, p[1] as f64, p[2] as f64]
}

fn eef_rotation(world: &mut MujocoWorld) -> [f64; 9] {
    world.ensure_derived();
    let site = world.active.controller.site().unwrap();
    world.active.data.site_xmat()[site]
}

/// The axis-angle vector of `target * current^T` (world frame).
fn rotation_error(target: &[f64; 9], current: &[f64; 9]) -> [f64; 3] {
    let mut r = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            r[i * 3 + j] = (0..3).map(|k| target[i * 3 + k] * current[j * 3 + k]).sum();
        }
    }
    let angle = ((r[0] + r[4] + r[8] - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    if angle < 1e-9 {
        return [0.0; 3];
    }
    let k = angle / (2.0 * angle.sin());
    [(r[7] - r[5]) * k, (r[2] - r[6]) * k, (r[3] - r[1]) * k]
}

fn step(world: &mut MujocoWorld, action: &[f32]) -> StepOutcome {
    world.step(action).unwrap()
}

#[test]
fn osc_reaches_a_target_pose_within_a_centimetre_and_holds_it() {
    let mut world = panda("");
    let start = eef(&mut world);
    let target = [start[0] + 0.12, start[1] - 0.08, start[2] - 0.1];
    let start_rotation = eef_rotation(&mut world);
    // The target orientation: 30 degrees about the world z axis from the start.
    let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
    let rz = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0];
    let mut target_rotation = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            target_rotation[i * 3 + j] = (0..3).map(|k| rz[i * 3 + k] * start_rotation[k * 3 + j]).sum();
        }
    }
    let mut distance = f64::INFINITY;
    let mut angle = f64::INFINITY;
    for t in 0..120 {
        let p = eef(&mut world);
        let e = rotation_error(&target_rotation, &eef_rotation(&mut world));
        let mut action = [0f32; 7];
        if t < 80 {
            for k in 0..3 {
                action[k] = ((target[k] - p[k]) / 0.05 * 0.5).clamp(-1.0, 1.0) as f32;
                action[k + 3] = (e[k] / 0.5 * 0.5).clamp(-1.0, 1.0) as f32;
            }
        }
        action[6] = -1.0;
        assert!(!step(&mut world, &action).terminal);
        if t == 79 || t == 119 {
            let p = eef(&mut world);
            distance = (0..3).map(|k| (p[k] - target[k]).powi(2)).sum::<f64>().sqrt();
            let e = rotation_error(&target_rotation, &eef_rotation(&mut world));
            angle = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt().to_degrees();
            assert!(
                distance < 0.01,
                "after {} steps the end effector is {:.1} mm from the target",
                t + 1,
                distance * 1000.0
            );
            assert!(angle < 2.0, "after {} steps the orientation is {angle:.2} degrees off", t + 1);
        }
    }
    let end = eef(&mut world);
    eprintln!("start {start:?} end {end:?} target {target:?}; held: {:.3} mm, {angle:.4} deg", distance * 1000.0);
}

fn random_actions(seed: u64, steps: usize) -> Vec<f32> {
    // A small LCG is enough to make varied but repeatable actions here.
    let mut state = seed;
    (0..steps * 7)
        .map(|i| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let x = ((state >> 33) as f64 / (1u64 << 31) as f64) * 2.0 - 1.0;
            if i % 7 == 6 {
                x.signum() as f32
            } else {
                (x * 0.6) as f32
            }
        })
        .collect()
}

fn qpos_bits(world: &MujocoWorld) -> Vec<u64> {
    world.active.data.qpos().iter().map(|q| q.to_bits()).collect()
}

#[test]
fn restore_and_replay_is_bit_identical_over_200_control_steps() {
    let mut world = panda("");
    step(&mut world, &random_actions(1, 30));
    let saved = world.save();
    let actions = random_actions(2, 200);
    let mut first = Vec::new();
    for action in actions.chunks(7) {
        step(&mut world, action);
        first.push(qpos_bits(&world));
    }
    // Again in this world, after a detour, and in a fork made from the saved state.
    step(&mut world, &random_actions(3, 20));
    world.restore(&saved).unwrap();
    let mut fork = match world.fork() {
        Ok(f) => f,
        Err(e) => panic!("{e}"),
    };
    for (i, action) in actions.chunks(7).enumerate() {
        step(&mut world, action);
        assert_eq!(qpos_bits(&world), first[i], "qpos differs at control step {i}");
    }
    fork.restore_state(&saved).unwrap();
    fork.step(&actions).unwrap();
    let forked = fork.save_state().unwrap();
    assert_eq!(forked.as_slice(), world.save().as_slice(), "the fork ends in another state");
    // A state is bytes, not a copy of mjData.
    assert!(saved.len() < 1024, "{} bytes", saved.len());
}

#[test]
fn bad_states_and_actions_are_errors() {
    let mut world = panda("");
    assert!(world.restore(&[1, 2, 3]).unwrap_err().contains("not a state"));
    let mut wrong = world.save();
    wrong.truncate(wrong.len() - 8);
    assert!(world.restore(&wrong).unwrap_err().contains("does not fit"));
    // The magic and nothing else: an error, not a slice past the end.
    let header = world.save();
    assert!(world.restore(&header[..6]).unwrap_err().contains("shorter than its 12-byte header"));
    let mut ragged = world.save();
    ragged.push(0);
    assert!(world.restore(&ragged).unwrap_err().contains("does not fit"));
    let err = world.step(&[0.0; 5]).unwrap_err().to_string();
    assert!(err.contains("5 values") && err.contains("7-D"), "{err}");
    let err = world.step(&[f32::NAN, 0., 0., 0., 0., 0., 0.]).unwrap_err().to_string();
    assert!(err.contains("not finite"), "{err}");
    assert!(world.reset_to(0, 1).unwrap_err().contains("out of range"));
}

#[test]
fn missing_and_malformed_scenes_are_clear_errors() {
    let dir = std::env::temp_dir().join(format!("vlaps-mujoco-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("broken.xml"), "<mujoco><worldbody><body><geom type='sphere'/></worldbody>").unwrap();
    for (scene, needle) in [("nowhere.xml", "scene file not found"), ("broken.xml", "MuJoCo cannot load this scene")] {
        let text = format!(
            "[[tasks]]\nname = \"t\"\nscene = \"{scene}\"\ninstruction = \"\"\ngoal = [{{ predicate = \"up\", object = \"b\" }}]\n[controller]\ntype = \"ctrl\"\n"
        );
        let err = MujocoWorld::new(parse_plugin_config(&text).unwrap(), dir.clone()).err().unwrap();
        assert!(err.contains(needle) && err.contains(scene), "{err}");
    }
    let err = parse_plugin_config::<Config>("[[tasks]]\nname = \"t\"\nscene = \"s\"\ninstruction = \"\"\ngoal = [{ predicate = \"beside\", object = \"b\" }]\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("beside"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

const UNSTABLE: &str = r#"
<mujoco>
  <option timestep="0.05"/>
  <worldbody>
    <body name="b" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0" stiffness="1e12"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.01" mass="1e-6"/>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" ctrlrange="-1e9 1e9"/></actuator>
</mujoco>
"#;

#[test]
fn an_unstable_simulation_is_reported_as_a_failed_step() {
    let dir = std::env::temp_dir().join(format!("vlaps-unstable-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("unstable.xml"), UNSTABLE).unwrap();
    let text = "[[tasks]]\nname = \"t\"\nscene = \"unstable.xml\"\ninstruction = \"\"\ngoal = [{ predicate = \"up\", object = \"b\", height = 5.0 }]\n[controller]\ntype = \"ctrl\"\n";
    let mut world = MujocoWorld::new(parse_plugin_config(text).unwrap(), dir.clone()).unwrap();
    let outcome = step(&mut world, &[1e9, -1e9, 1e9, -1e9]);
    assert!(outcome.terminal && !outcome.success, "{outcome:?}");
    let reason = outcome.failure.unwrap();
    assert!(reason.contains("unstable"), "{reason}");
    // The world is still usable.
    world.reset_to(0, 0).unwrap();
    assert!(!step(&mut world, &[0.0]).terminal);
    std::fs::remove_dir_all(&dir).unwrap();
}

const PREDICATE_SCENE: &str = r#"
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <body name="cabinet" pos="1 0 0">
      <geom type="box" size="0.2 0.2 0.1" pos="0 0 0.1"/>
      <site name="cabinet_top" pos="0 0 0.2" size="0.1 0.1 0.01" type="box"/>
      <body name="door" pos="0.2 0 0.1">
        <joint name="door_hinge" type="hinge" axis="0 0 1" range="-2 0"/>
        <geom type="box" size="0.01 0.1 0.1" pos="0 0.1 0"/>
      </body>
    </body>
    <site name="basket" pos="-1 0 0.1" size="0.1 0.1 0.1" type="box"/>
    <body name="block" pos="0 0 0.5">
      <freejoint name="block_joint"/>
      <geom type="box" size="0.02 0.02 0.02"/>
    </body>
    <body name="tray" pos="0 1 0.01">
      <freejoint/>
      <geom type="box" size="0.1 0.1 0.01"/>
    </body>
  </worldbody>
</mujoco>
"#;

struct PredicateWorld {
    data: Data,
}

impl PredicateWorld {
    fn new(dir: &std::path::Path) -> Self {
        std::fs::write(dir.join("predicates.xml"), PREDICATE_SCENE).unwrap();
        let model = Arc::new(MjModel::from_xml(dir.join("predicates.xml")).unwrap());
        PredicateWorld { data: MjData::new(model) }
    }

    fn holds(&mut self, spec: &str) -> bool {
        let text = format!("goal = [{spec}]");
        #[derive(serde::Deserialize)]
        struct Specs {
            goal: Vec<config::PredicateConfig>,
        }
        let specs: Specs = parse_plugin_config(&text).unwrap();
        let goal = predicates::Goal::compile(self.data.model(), &specs.goal).unwrap();
        self.data.forward();
        goal.holds(&self.data)
    }

    fn qpos_address(&self, joint: &str) -> usize {
        let model: &MjModel = self.data.model();
        model.jnt_qposadr()[model.name_to_id(MjtObjBase::mjOBJ_JOINT, joint).unwrap()] as usize
    }

    fn place(&mut self, x: f64, y: f64, z: f64) {
        let at = self.qpos_address("block_joint");
        self.data.qpos_mut()[at..at + 7].copy_from_slice(&[x, y, z, 1.0, 0.0, 0.0, 0.0]);
    }
}

#[test]
fn each_predicate_true_and_false_on_constructed_states() {
    let dir = std::env::temp_dir().join(format!("vlaps-predicates-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut w = PredicateWorld::new(&dir);

    // On an object: above it, touching it, centred within 3 cm.
    let on_tray = r#"{ predicate = "on", object = "block", target = "tray" }"#;
    w.place(0.01, 1.0, 0.0399);
    assert!(w.holds(on_tray));
    w.place(0.05, 1.0, 0.0399);
    assert!(!w.holds(on_tray), "4-5 cm off centre");
    w.place(0.0, 1.0, 0.06);
    assert!(!w.holds(on_tray), "hovering without contact");

    // On a region site of a fixture: within the site, just above it, touching the fixture.
    let on_top = r#"{ predicate = "on", object = "block", target = "cabinet_top", support = "cabinet" }"#;
    w.place(1.0, 0.0, 0.2199);
    assert!(w.holds(on_top));
    w.place(1.0, 0.15, 0.2199);
    assert!(!w.holds(on_top), "outside the region");
    w.place(1.0, 0.0, 0.25);
    assert!(!w.holds(on_top), "no contact with the cabinet");

    // In a region: strictly inside its box (lowered by 1 cm).
    let in_basket = r#"{ predicate = "in", object = "block", region = "basket" }"#;
    w.place(-1.0, 0.05, 0.005);
    assert!(w.holds(in_basket));
    w.place(-1.0, 0.05, -0.015);
    assert!(!w.holds(in_basket));
    w.place(-0.85, 0.0, 0.1);
    assert!(!w.holds(in_basket));

    // Joints: open below -1.3, closed above -0.005; turned on at >= 0.5, off below 0.
    let hinge = w.qpos_address("door_hinge");
    for (q, open, close, on, off) in
        [(-1.5, true, false, false, true), (0.0, false, true, false, false), (-0.004, false, true, false, true)]
    {
        w.data.qpos_mut()[hinge] = q;
        assert_eq!(w.holds(r#"{ predicate = "open", joints = ["door_hinge"], below = -1.3 }"#), open, "open at {q}");
        assert_eq!(
            w.holds(r#"{ predicate = "close", joints = ["door_hinge"], above = -0.005 }"#),
            close,
            "close at {q}"
        );
        assert_eq!(w.holds(r#"{ predicate = "turn_on", joints = ["door_hinge"] }"#), on, "on at {q}");
        assert_eq!(w.holds(r#"{ predicate = "turn_off", joints = ["door_hinge"] }"#), off, "off at {q}");
    }
    w.data.qpos_mut()[hinge] = 0.5;
    assert!(w.holds(r#"{ predicate = "turn_on", joints = ["door_hinge"] }"#));

    // Up: at least 1 m high by default; And of several predicates.
    w.place(0.0, 0.0, 1.2);
    assert!(w.holds(r#"{ predicate = "up", object = "block" }"#));
    assert!(!w
        .holds(r#"{ predicate = "up", object = "block" }, { predicate = "in", object = "block", region = "basket" }"#));
    w.place(0.0, 0.0, 0.9);
    assert!(!w.holds(r#"{ predicate = "up", object = "block" }"#));

    // Names that do not exist are errors at compile time.
    let specs: Vec<config::PredicateConfig> =
        vec![config::PredicateConfig::On { object: "block".into(), target: "shelf".into(), size: None, support: None }];
    let err = predicates::Goal::compile(w.data.model(), &specs).unwrap_err();
    assert!(err.contains("'shelf'"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn renders_the_requested_cameras_only() {
    let mut world = panda(
        "[observation]\ncameras = { agentview = [64, 64], robot0_eye_in_hand = [32, 48] }\nobjects = [\"cube\"]\n",
    );
    let none = world.observation(&[]).unwrap();
    assert!(none.images.is_empty());
    assert_eq!(none.vector("object_pos/cube").unwrap().len(), 3);
    assert_eq!(none.vector("gripper_qpos").unwrap().len(), 2);
    let obs = world.observation(&["agentview".into(), "robot0_eye_in_hand".into()]).unwrap();
    let (front, wrist) = (&obs.images[0], &obs.images[1]);
    assert_eq!((front.height, front.width, front.pixels.len()), (64, 64, 64 * 64 * 3));
    assert_eq!((wrist.height, wrist.width, wrist.pixels.len()), (32, 48, 32 * 48 * 3));
    let distinct: std::collections::HashSet<&[u8]> = front.pixels.chunks(3).collect();
    assert!(distinct.len() > 20, "a flat image: {} colours", distinct.len());
    // The red cube is visible from the front camera.
    assert!(front.pixels.chunks(3).any(|p| p[0] > 150 && p[1] < 80 && p[2] < 80), "no red pixel");
    let err = world.observation(&["overhead".into()]).unwrap_err();
    assert!(err.contains("'overhead'") && err.contains("agentview"), "{err}");
}

/// A LIBERO-style bundle made by hand: two tasks of one suite on the Panda scene.
fn bundle(name: &str) -> PathBuf {
    let root = std::env::temp_dir().join(format!("vlaps-bundle-{name}-{}", std::process::id()));
    let scene = repo().join("configs/panda/scene.xml");
    std::fs::create_dir_all(&root).unwrap();
    std::fs::write(
        root.join("world.toml"),
        "[controller]\ntype = \"osc_pose\"\n[observation]\ncameras = { agentview = [32, 32] }\n",
    )
    .unwrap();
    for index in 0..2 {
        let dir = root.join(format!("suite_a/{index}"));
        std::fs::create_dir_all(&dir).unwrap();
        let task = format!(
            "name = \"suite_a/{index}\"\nscene = \"{}\"\nkeyframe = \"home\"\ninstruction = \"task {index}\"\n\
             max_steps = {}\nwait_steps = 10\nwait_action = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]\n\
             goal = [{{ predicate = \"on\", object = \"cube\", target = \"plate\" }}]\n",
            scene.display(),
            100 + index
        );
        std::fs::write(dir.join("task.toml"), task).unwrap();
    }
    std::fs::create_dir_all(root.join("suite_a/7")).unwrap(); // no task.toml: an interrupted export
    root
}

fn libero_world(root: &std::path::Path, selection: &str) -> Result<MujocoWorld, String> {
    let text = format!("libero = {selection}\nlibero_dir = \"{}\"\n", root.display());
    MujocoWorld::new(parse_plugin_config(&text).map_err(|e| e.to_string())?, repo())
}

#[test]
fn libero_tasks_are_selected_by_name_or_suite_with_their_episode_defaults() {
    let root = bundle("select");
    let world = libero_world(&root, "\"suite_a/*\"").unwrap();
    let info = world.info().unwrap();
    let names: Vec<&str> = info.tasks.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, ["suite_a/0", "suite_a/1"], "the unfinished suite_a/7 is not a task");
    assert_eq!(info.tasks[1].defaults.max_steps, Some(101));
    assert_eq!(info.tasks[1].defaults.wait_steps, Some(10));
    assert_eq!(info.tasks[1].defaults.wait_action.clone().unwrap().as_slice(), &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
    assert_eq!(world.shared.config.observation.cameras.len(), 1, "cameras come from the bundle's world.toml");

    let one = libero_world(&root, "[\"suite_a/1\", \"suite_a/1\"]").unwrap();
    assert_eq!(one.info().unwrap().tasks.len(), 1, "a task named twice is loaded once");

    // Each task has a digest of what it is made of: stable, and different for different tasks.
    let digest = |info: &WorldInfo, i: usize| info.tasks[i].digest.to_string();
    assert!(digest(&info, 0).starts_with("fnv1a64:"));
    assert_ne!(digest(&info, 0), digest(&info, 1));
    assert_eq!(digest(&one.info().unwrap(), 0), digest(&info, 1));
    let task = root.join("suite_a/1/task.toml");
    let text = std::fs::read_to_string(&task).unwrap();
    std::fs::write(&task, text.replace("max_steps = 101", "max_steps = 102")).unwrap();
    let changed = libero_world(&root, "\"suite_a/1\"").unwrap();
    assert_ne!(digest(&changed.info().unwrap(), 0), digest(&info, 1), "a re-exported task is a different task");

    let errors = [
        ("\"suite_b/0\"", vec!["suite 'suite_b' is not exported", "suite_a"]),
        ("\"suite_a/7\"", vec!["task 7 of suite_a is not exported"]),
        ("\"suite_a/x\"", vec!["'x' is neither a task index nor *"]),
        ("\"suite_a\"", vec!["expected \"suite/index\""]),
    ];
    for (selection, needles) in errors {
        let err = libero_world(&root, selection).err().unwrap();
        assert!(needles.iter().all(|n| err.contains(n)), "{selection}: {err}");
    }
    let err = libero_world(&root.join("nowhere"), "\"suite_a/0\"").err().unwrap();
    assert!(err.contains("no exported LIBERO bundles") && err.contains("tools/libero/setup"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn robosuite_reset_cache_sets_the_first_goal_from_the_rest_pose() {
    // A rest pose away from the keyframe the episode starts in.
    let rest = "rest_qpos = [0.3, 0.19634954, 0.0, -2.61799388, 0.0, 2.94159265, 0.78539816]";
    let moved = |cache: bool| {
        let mut world = panda(&format!(
            "[controller]\ntype = \"osc_pose\"\n{rest}\nrobosuite_reset_cache = {cache}\n[controller.gripper]\n"
        ));
        let before = eef(&mut world);
        step(&mut world, &[0.0; 7]);
        let after = eef(&mut world);
        (0..3).map(|k| (after[k] - before[k]).powi(2)).sum::<f64>().sqrt()
    };
    let (stale, fresh) = (moved(true), moved(false));
    assert!(fresh < 1e-3, "without the cache a zero action holds the pose: moved {fresh} m");
    assert!(stale > 5e-3, "with the cache the first goal is the rest pose's: moved {stale} m");
}

#[test]
fn robosuites_clock_takes_liberos_observations_one_substep_early_and_restores_with_the_state() {
    let cameras = "[observation]\nrobosuite_sampling = true\ncameras = { agentview = [24, 32] }";
    let mut world = panda(cameras);
    let vector = |world: &mut MujocoWorld, name: &str| world.observation(&[]).unwrap().vector(name).unwrap().to_vec();
    // At a reset the sample is the fresh state.
    assert_eq!(vector(&mut world, "robot0_eef_pos"), vector(&mut world, "eef_pos"));
    for _ in 0..3 {
        step(&mut world, &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
    }
    // Moving, the sample (one substep before the end) lags the state.
    let (sampled, now) = (vector(&mut world, "robot0_eef_pos"), vector(&mut world, "eef_pos"));
    assert!(sampled[0] < now[0] && now[0] - sampled[0] < 1e-3, "{sampled:?} {now:?}");
    // The sample is part of the saved state.
    let saved = world.save_state().unwrap();
    let before = world.observation(&["agentview".into()]).unwrap();
    step(&mut world, &[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    world.restore_state(&saved).unwrap();
    let after = world.observation(&["agentview".into(), "agentview_image".into()]).unwrap();
    // (The world's own vectors are recomputed after a restore; LIBERO's come with the state.)
    let libero =
        |o: &Observation| o.vectors.iter().filter(|v| v.name.starts_with("robot0_")).cloned().collect::<Vec<_>>();
    assert_eq!(libero(&before).len(), 3);
    assert_eq!(libero(&before), libero(&after));
    assert_eq!(before.images[0], after.images[0]);
    // LIBERO's own image key: the same picture, bottom row first.
    let (image, libero) = (&after.images[0], &after.images[1]);
    let rows: Vec<&[u8]> = image.pixels.chunks(32 * 3).rev().collect();
    assert_eq!(rows.concat(), libero.pixels);
    assert!(world.info().unwrap().cameras.iter().any(|c| c.name == "agentview_image"));
    // Without the clock, no such camera.
    assert!(panda("").info().unwrap().cameras.iter().all(|c| !c.name.ends_with("_image")));
}

#[test]
fn an_imported_state_continues_as_the_exporting_world_does_bit_for_bit() {
    let cameras = "[observation]\nrobosuite_sampling = true\ncameras = { agentview = [24, 32] }";
    let mut real = panda(cameras);
    step(&mut real, &random_actions(4, 25));
    let exported = real.export_state().unwrap();
    assert_eq!(exported.get("controller/goal_pos").map(<[f64]>::len), Some(3));
    // Another world, reset elsewhere, takes the state over.
    let mut search = panda(cameras);
    step(&mut search, &random_actions(5, 3));
    search.import_state(&exported).unwrap();
    // What a LIBERO policy reads: robosuite's sampled vectors and the images.
    let libero = |w: &mut MujocoWorld| {
        let o = w.observation(&["agentview_image".into()]).unwrap();
        (o.images, o.vectors.into_iter().filter(|v| v.name.starts_with("robot0_")).collect::<Vec<_>>())
    };
    let seen = libero(&mut real);
    assert_eq!(seen.1.len(), 3);
    assert!(libero(&mut search) == seen, "the imported world observes otherwise");
    let actions = random_actions(6, 60);
    for (i, action) in actions.chunks(7).enumerate() {
        assert_eq!(step(&mut real, action), step(&mut search, action));
        assert_eq!(qpos_bits(&search), qpos_bits(&real), "qpos differs at control step {i}");
    }
    assert_eq!(search.save(), real.save());
    // A state that does not fit says which field.
    let mut short = exported.clone();
    short.set("qvel", vec![0.0; 2]);
    let error = search.import_state(&short).unwrap_err().to_string();
    assert!(error.contains("'qvel' holds 2 values"), "{error}");
    let mut missing = exported;
    missing.fields.retain(|f| f.name != "controller/gripper");
    assert!(search.import_state(&missing).unwrap_err().to_string().contains("no field 'controller/gripper'"));
}

#[test]
fn perturbations_are_seeded_and_as_large_as_asked() {
    let mut world = panda("");
    step(&mut world, &random_actions(7, 5));
    let saved = world.save();
    let qpos = |w: &MujocoWorld| w.active.data.qpos().to_vec();
    let before = qpos(&world);
    let jitter = Perturbation { qpos: 1e-3, ..Perturbation::default() };
    world.perturb(&jitter, 11).unwrap();
    let once = qpos(&world);
    let deltas: Vec<f64> = once.iter().zip(&before).map(|(a, b)| a - b).collect();
    let rms = (deltas.iter().map(|d| d * d).sum::<f64>() / deltas.len() as f64).sqrt();
    assert!(rms > 2e-4 && rms < 3e-3, "rms {rms}");
    world.restore(&saved).unwrap();
    world.perturb(&jitter, 11).unwrap();
    assert_eq!(qpos(&world), once, "the same seed perturbs the same way");
    world.restore(&saved).unwrap();
    world.perturb(&jitter, 12).unwrap();
    assert_ne!(qpos(&world), once);
    // Physics: masses move within the half-width, the shared scene does not.
    world.restore(&saved).unwrap();
    let masses = |w: &MujocoWorld| w.active.scene.model.body_mass().to_vec();
    let nominal = masses(&world);
    world.perturb(&Perturbation { mass: 0.2, ..Perturbation::default() }, 3).unwrap();
    let ratios: Vec<f64> =
        masses(&world).iter().zip(&nominal).skip(1).filter(|(_, n)| **n > 0.0).map(|(m, n)| m / n).collect();
    assert!(
        ratios.iter().all(|r| (0.8..=1.2).contains(r)) && ratios.iter().any(|r| (r - 1.0).abs() > 0.01),
        "{ratios:?}"
    );
    assert_eq!(
        qpos(&world),
        qpos(&{
            let mut w = panda("");
            w.restore(&saved).unwrap();
            w
        }),
        "physics alone leave the state"
    );
    assert_eq!(masses(&panda("")), nominal);
}

#[test]
fn physics_scale_makes_a_deliberately_wrong_model() {
    let nominal = panda("").active.scene.model.body_mass().to_vec();
    let text = std::fs::read_to_string(repo().join("configs/panda.toml")).unwrap();
    let table: toml::Table = text.parse().unwrap();
    let mut world = table["world"]["config"].as_table().unwrap().clone();
    world.insert(
        "physics_scale".into(),
        toml::Value::Table([("mass".to_string(), toml::Value::Float(1.2))].into_iter().collect()),
    );
    let config: Config = parse_plugin_config(&toml::to_string(&world).unwrap()).unwrap();
    let heavy = MujocoWorld::new(config, repo().join("configs")).unwrap().active.scene.model.body_mass().to_vec();
    for (h, n) in heavy.iter().zip(&nominal).skip(1) {
        assert!((h - 1.2 * n).abs() <= 1e-12 * n.max(1.0), "{h} vs {n}");
    }
    let text = "physics_scale = { mass = -1 }\n[[tasks]]\nname = \"t\"\nscene = \"configs/panda/scene.xml\"\ninstruction = \"\"\ngoal = []";
    let error = match MujocoWorld::new(parse_plugin_config(text).unwrap(), repo()) {
        Ok(mut world) => world.reset(0, 0).unwrap_err().to_string(),
        Err(error) => error,
    };
    assert!(error.contains("physics_scale: factors must be positive"), "{error}");
}

#[test]
fn the_goal_observation_gives_the_placed_object_and_its_target_with_their_boxes() {
    let mut world = panda("[observation]\ngoal = true\nobjects = [\"cube\", \"plate\"]");
    world.reset(0, 0).unwrap();
    let obs = world.observation(&[]).unwrap();
    let get = |name: &str| obs.vector(name).unwrap_or_else(|| panic!("no {name}")).to_vec();
    assert_eq!(get("goal/object_pos"), obs.vector("object_pos/cube").unwrap());
    assert_eq!(get("goal/target_pos"), obs.vector("object_pos/plate").unwrap());
    assert_eq!(get("goal/object_quat"), obs.vector("object_quat/cube").unwrap());
    // The cube's box geom is 2 cm each way; the plate's collision cylinder is
    // 7 cm by 5 mm (its rim is drawn, not collided with, so not counted).
    let close = |a: &[f32], b: &[f64]| a.iter().zip(b).all(|(x, y)| (*x as f64 - y).abs() < 1e-6);
    assert!(close(&get("goal/object_box"), &[0.0, 0.0, 0.0, 0.02, 0.02, 0.02]), "{:?}", get("goal/object_box"));
    assert!(close(&get("goal/target_box"), &[0.0, 0.0, 0.0, 0.07, 0.07, 0.005]), "{:?}", get("goal/target_box"));
    assert_eq!(get("goal/target_inside"), [0.0]);
    // The boxes are the bodies' own: moving the cube moves its position only.
    world.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]).unwrap();
    let later = world.observation(&[]).unwrap();
    assert_eq!(later.vector("goal/object_box").unwrap(), get("goal/object_box"));
}

#[test]
fn the_progress_reward_is_the_distance_a_step_covers() {
    let objects = "[observation]\nobjects = [\"cube\", \"plate\"]";
    let mut world = panda_with("reward = \"progress\"", objects);
    let mut plain = panda(objects);
    let remaining = |world: &mut MujocoWorld| {
        let obs = world.observation(&[]).unwrap();
        let get = |name: &str| obs.vector(name).unwrap().iter().map(|&x| x as f64).collect::<Vec<_>>();
        let distance = |a: Vec<f64>, b: Vec<f64>| a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        distance(get("eef_pos"), get("object_pos/cube")) + distance(get("object_pos/cube"), get("object_pos/plate"))
    };
    world.reset(0, 0).unwrap();
    plain.reset(0, 0).unwrap();
    let cube = world.observation(&[]).unwrap().vector("object_pos/cube").unwrap().to_vec();
    let mut total = 0.0;
    let start = remaining(&mut world);
    for sign in [1.0, 1.0, -1.0] {
        // Two chunks towards the cube, then one away from it.
        let eef = eef(&mut world);
        let towards: Vec<f32> = (0..3).map(|k| (sign * (cube[k] as f64 - eef[k])).clamp(-1.0, 1.0) as f32).collect();
        let chunk: Vec<f32> = (0..4).flat_map(|_| [&towards[..], &[0.0, 0.0, 0.0, -1.0]].concat()).collect();
        let before = remaining(&mut world);
        let outcome = step(&mut world, &chunk);
        let covered = before - remaining(&mut world);
        assert!((outcome.reward - covered).abs() < 1e-5, "{} against {covered}", outcome.reward);
        assert_eq!(covered > 0.0, sign > 0.0, "towards the cube gains, away loses: {covered}");
        total += outcome.reward;
        // The physics is the same; only the reward differs.
        let plain_outcome = step(&mut plain, &chunk);
        assert_eq!((plain_outcome.reward, plain_outcome.steps_executed), (0.0, 4));
        assert_eq!(plain.save(), world.save());
    }
    assert!((total - (start - remaining(&mut world))).abs() < 1e-5, "the rewards telescope");

    // A success earns 1 besides: the cube set down 1 mm above the plate.
    let plate = world.observation(&[]).unwrap().vector("object_pos/plate").unwrap().to_vec();
    let model = world.active.scene.model.clone();
    let at = model.jnt_qposadr()[model.name_to_id(MjtObjBase::mjOBJ_JOINT, "cube_joint").unwrap()] as usize;
    let pose = [plate[0] as f64, plate[1] as f64, plate[2] as f64 + 0.026, 1.0, 0.0, 0.0, 0.0];
    world.active.data.qpos_mut()[at..at + 7].copy_from_slice(&pose);
    world.active.derived_current = false;
    let before = remaining(&mut world);
    let outcome = step(&mut world, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0].repeat(4));
    assert!(outcome.success, "{outcome:?}");
    let covered = before - remaining(&mut world);
    assert!((outcome.reward - 1.0 - covered).abs() < 1e-5, "{} against 1 + {covered}", outcome.reward);
}

#[test]
fn a_goal_observation_needs_a_goal_it_can_observe() {
    let text = r#"
[[tasks]]
name = "lift"
scene = "configs/panda/scene.xml"
keyframe = "home"
instruction = "lift the cube"
goal = [{ predicate = "up", object = "cube", height = 1.0 }]
[observation]
goal = true
"#;
    let config: Config = parse_plugin_config(text).unwrap();
    let Err(err) = MujocoWorld::new(config, repo()) else { panic!("a lift goal has nothing to observe as goal/*") };
    let err = err.to_string();
    assert!(err.contains("task 'lift'") && err.contains("observation.goal") && err.contains("only `up`"), "{err}");
}

#[test]
fn the_goal_observation_measures_the_room_around_the_object_and_what_it_stands_on() {
    let mut world = panda("[observation]\ngoal = true");
    world.reset(0, 0).unwrap();
    let obs = world.observation(&[]).unwrap();
    let clearance = obs.vector("goal/object_clearance").unwrap();
    let support = obs.vector("goal/object_support").unwrap()[0] as f64;
    assert_eq!(clearance.len(), placement::CLEARANCE_DIRECTIONS);
    let cube = obs.vector("goal/object_pos").unwrap();
    let plate = obs.vector("goal/target_pos").unwrap();
    // Towards the plate (+y, direction 4 of 16): the ray meets its 7 cm cylinder.
    let expected = (plate[1] - cube[1]) as f64 - 0.07;
    assert!((clearance[4] as f64 - expected).abs() < 2e-3, "{} against {expected}", clearance[4]);
    // Away from it (-y) nothing but the robot, which does not count, within the cap.
    assert!((clearance[12] as f64 - placement::CLEARANCE_CAP).abs() < 1e-6, "{clearance:?}");
    // The cube stands on the table: its top is the support, 2 cm below the cube's centre.
    assert!((support - (cube[2] as f64 - 0.02)).abs() < 2e-3, "support {support}, cube at {}", cube[2]);
}

const ARTICULATED_SCENE: &str = r#"
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <body name="cabinet" pos="0.5 0 0">
      <geom type="box" size="0.1 0.1 0.1" pos="0 0 0.1"/>
      <body name="drawer" pos="0 0 0.1">
        <joint name="drawer_slide" type="slide" axis="0 1 0" range="-0.2 0.01"/>
        <geom name="drawer_box" type="box" size="0.08 0.08 0.04"/>
        <geom name="drawer_handle" type="box" size="0.03 0.005 0.005" pos="0 -0.1 0"/>
        <site name="drawer_region" pos="0 0 0" size="0.05 0.05 0.05" type="box"/>
      </body>
    </body>
    <body name="stove" pos="-0.5 0 0">
      <geom type="box" size="0.1 0.1 0.01" pos="0 0 0.01"/>
      <body name="knob" pos="0 0 0.02">
        <joint name="knob_hinge" type="hinge" axis="0 0 1" range="-0.01 2"/>
        <geom name="knob_disc" type="cylinder" size="0.03 0.005"/>
        <geom name="knob_ridge" type="box" size="0.03 0.006 0.015" pos="0 0 0.01"/>
      </body>
    </body>
    <body name="block" pos="0 0.5 0.02">
      <freejoint name="block_joint"/>
      <geom type="box" size="0.02 0.02 0.02"/>
    </body>
  </worldbody>
</mujoco>
"#;

/// The goal observation of a drawer to open first, a knob to turn on, a
/// block to put in the drawer and the drawer to close after.
struct Articulated {
    data: Data,
    goal: predicates::Goal,
    observation: goal::GoalObservation,
}

impl Articulated {
    fn new() -> Self {
        let dir = std::env::temp_dir().join(format!("vlaps-articulated-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("articulated.xml"), ARTICULATED_SCENE).unwrap();
        let model = Arc::new(MjModel::from_xml(dir.join("articulated.xml")).unwrap());
        #[derive(serde::Deserialize)]
        struct Specs {
            goal: Vec<config::PredicateConfig>,
            preconditions: Vec<config::PredicateConfig>,
        }
        let specs: Specs = parse_plugin_config(
            r#"
            goal = [
                { predicate = "close", joints = ["drawer_slide"], above = -0.005 },
                { predicate = "in", object = "block", region = "drawer_region" },
                { predicate = "turn_on", joints = ["knob_hinge"], threshold = 0.5 },
            ]
            preconditions = [{ predicate = "open", joints = ["drawer_slide"], below = -0.1 }]
            "#,
        )
        .unwrap();
        let goal = predicates::Goal::compile(&model, &specs.goal).unwrap();
        let before = predicates::Goal::compile_conditions(&model, &specs.preconditions).unwrap();
        let observation = goal::GoalObservation::new(&model, &goal, before).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        Articulated { data: MjData::new(model), goal, observation }
    }

    fn set(&mut self, joint: &str, q: f64) {
        let model: &MjModel = self.data.model();
        let at = model.jnt_qposadr()[model.name_to_id(MjtObjBase::mjOBJ_JOINT, joint).unwrap()] as usize;
        self.data.qpos_mut()[at] = q;
    }

    fn put_block(&mut self, p: [f64; 3]) {
        let model: &MjModel = self.data.model();
        let at = model.jnt_qposadr()[model.name_to_id(MjtObjBase::mjOBJ_JOINT, "block_joint").unwrap()] as usize;
        self.data.qpos_mut()[at..at + 7].copy_from_slice(&[p[0], p[1], p[2], 1.0, 0.0, 0.0, 0.0]);
    }

    fn vectors(&mut self) -> std::collections::BTreeMap<&'static str, Vec<f64>> {
        self.data.forward();
        self.observation.vectors(&self.goal, &self.data).into_iter().collect()
    }

    /// The current subgoal's kind (`goal/subgoal`'s hot index) and how many are left.
    fn current(&mut self) -> (usize, f64) {
        let v = self.vectors();
        let hot: Vec<usize> = (0..6).filter(|&i| v["goal/subgoal"][i] == 1.0).collect();
        assert_eq!(hot.len(), 1, "one-hot: {:?}", v["goal/subgoal"]);
        (hot[0], v["goal/subgoals_left"][0])
    }
}

const ON: usize = 0;
const IN: usize = 1;
const OPEN: usize = 2;
const CLOSE: usize = 3;
const TURN_ON: usize = 4;

#[test]
fn the_goal_observation_keeps_one_layout_for_every_subgoal() {
    let mut w = Articulated::new();
    let layout = |v: &std::collections::BTreeMap<&'static str, Vec<f64>>| {
        v.iter().map(|(k, x)| (k.to_string(), x.len())).collect::<Vec<_>>()
    };
    let joint_subgoal = w.vectors();
    w.set("drawer_slide", -0.15);
    w.set("knob_hinge", 1.0);
    let placement_subgoal = w.vectors();
    assert_eq!(layout(&joint_subgoal), layout(&placement_subgoal));
    assert_eq!(joint_subgoal.len(), 2 + placement::VECTORS.len() + articulation::VECTORS.len());
    // The other kind's vectors are zeros.
    assert!(joint_subgoal["goal/object_pos"].iter().all(|&x| x == 0.0));
    assert!(placement_subgoal["goal/handle_pos"].iter().all(|&x| x == 0.0));
    assert!(placement_subgoal["goal/object_pos"].iter().any(|&x| x != 0.0));
}

#[test]
fn subgoals_come_in_a_persons_order_open_then_place_then_close() {
    let mut w = Articulated::new();
    // The drawer is shut (so `close` holds), the knob off, the block outside.
    assert_eq!(w.current(), (OPEN, 3.0), "the drawer opens first: the placement needs it");
    w.set("drawer_slide", -0.15);
    assert_eq!(w.current(), (TURN_ON, 3.0), "open: then what switches; close no longer holds");
    w.set("knob_hinge", 0.6);
    assert_eq!(w.current(), (IN, 2.0), "then the placement");
    // In the drawer's region (the drawer at y = -0.15).
    w.put_block([0.5, -0.15, 0.1]);
    assert_eq!(w.current(), (CLOSE, 1.0), "then the drawer closes");
    // A precondition stops counting once what it serves holds: the drawer half
    // shut with the block inside asks to close it, not to open it.
    w.set("drawer_slide", -0.05);
    w.put_block([0.5, -0.05, 0.1]);
    assert_eq!(w.current(), (CLOSE, 1.0));
    w.set("drawer_slide", 0.0);
    w.put_block([0.5, 0.0, 0.1]);
    assert_eq!(w.current(), (CLOSE, 0.0), "all hold: the last subgoal, none left");
    assert_ne!(ON, CLOSE);
}

#[test]
fn the_articulated_fields_follow_the_joint() {
    let mut w = Articulated::new();
    let shut = w.vectors();
    assert_eq!(shut["goal/joint_hinge"], [0.0]);
    assert_eq!(shut["goal/joint_goal"], [-0.1], "the precondition's threshold");
    assert_eq!(shut["goal/joint_sense"], [-1.0], "open: q must fall");
    assert_eq!(shut["goal/joint_axis"], [0.0, 1.0, 0.0]);
    // The handle is the geom farthest out in the opening direction (-y).
    assert!((shut["goal/handle_pos"][1] + 0.1).abs() < 1e-9, "{:?}", shut["goal/handle_pos"]);
    assert_eq!(shut["goal/handle_box"][3..], [0.03, 0.005, 0.005]);
    w.set("drawer_slide", -0.07);
    let out = w.vectors();
    assert_eq!(out["goal/joint_pos"], [-0.07]);
    assert!((out["goal/handle_pos"][1] - (shut["goal/handle_pos"][1] - 0.07)).abs() < 1e-9, "the handle moves with q");

    w.set("drawer_slide", -0.15);
    let knob = w.vectors();
    assert_eq!(knob["goal/joint_hinge"], [1.0]);
    assert_eq!(knob["goal/joint_sense"], [1.0]);
    assert_eq!(knob["goal/joint_goal"], [0.5]);
    // A knob's handle is its highest geom: the ridge.
    assert_eq!(knob["goal/handle_box"][3..], [0.03, 0.006, 0.015]);
    assert!((knob["goal/joint_anchor"][0] + 0.5).abs() < 1e-9);
    // Turned, short of on (which would make the placement current).
    w.set("knob_hinge", 0.3);
    let turned = w.vectors();
    assert_eq!(turned["goal/joint_pos"], [0.3]);
    let yaw = |q: &[f64]| 2.0 * q[2].atan2(q[3]);
    let turn = yaw(&turned["goal/handle_quat"]) - yaw(&knob["goal/handle_quat"]);
    assert!((turn - 0.3).abs() < 1e-9, "the ridge turns with q: {turn}");
}

#[test]
fn a_world_that_goes_through_many_tasks_keeps_only_the_last_scenes_and_recompiles_the_same() {
    let task = |i: usize| {
        format!(
            "[[tasks]]\nname = \"t{i}\"\nscene = \"configs/panda/scene.xml\"\nkeyframe = \"home\"\ninstruction = \"\"\n\
             goal = [{{ predicate = \"on\", object = \"cube\", target = \"plate\" }}]\n"
        )
    };
    let text: String = (0..SCENES_KEPT + 2).map(task).collect();
    let mut world = MujocoWorld::new(parse_plugin_config(&text).unwrap(), repo()).unwrap();
    let actions = random_actions(3, 20);
    let mut first = Vec::new();
    for t in 0..SCENES_KEPT + 2 {
        world.reset(t as u32, 0).unwrap();
        for action in actions.chunks(7) {
            step(&mut world, action);
        }
        if t == 0 {
            first = qpos_bits(&world);
        }
        assert!(world.shared.scenes.lock().unwrap().len() <= SCENES_KEPT);
    }
    let kept: Vec<usize> = world.shared.scenes.lock().unwrap().iter().map(|(t, _)| *t).collect();
    assert_eq!(kept, (2..SCENES_KEPT + 2).collect::<Vec<_>>(), "the most recently used, oldest first");
    // Task 0's scene was dropped; compiled again, it simulates bit for bit as before.
    world.reset(0, 0).unwrap();
    for action in actions.chunks(7) {
        step(&mut world, action);
    }
    assert_eq!(qpos_bits(&world), first);
}
