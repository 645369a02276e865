//! The `vlaps-library` command on small inputs.

use std::path::{Path, PathBuf};
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vlaps-library")).args(args).output().unwrap();
    let (stdout, stderr) =
        (String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned());
    assert!(!stderr.contains("panicked"), "{stderr}");
    (out.status.code().unwrap_or(-1), stdout, stderr)
}

/// Two recorded "episodes" in the layout vlaps-host writes with save_actions:
/// one successful, one failed.
fn episodes(dir: &Path) {
    std::fs::create_dir_all(dir.join("actions")).unwrap();
    let lines = [
        r#"{"key":"a","success":true,"actions_file":"actions/a.npy"}"#,
        r#"{"key":"b","success":false,"actions_file":"actions/b.npy"}"#,
    ];
    std::fs::write(dir.join("episodes.jsonl"), lines.join("\n") + "\n").unwrap();
    // 30 steps of 2-D actions: a ramp, then a plateau.
    let a: Vec<f64> = (0..30).flat_map(|t| [t.min(15) as f64 / 15.0, -1.0]).collect();
    vlaps_npy::write(&dir.join("actions/a.npy"), &[30, 2], &a, vlaps_npy::Dtype::F32).unwrap();
    vlaps_npy::write(&dir.join("actions/b.npy"), &[10, 2], &[5.0; 20], vlaps_npy::Dtype::F64).unwrap();
}

#[test]
fn builds_from_recorded_episodes_and_the_host_can_load_it() {
    let dir = scratch("episodes");
    episodes(&dir.join("run"));
    let lib = dir.join("lib.npy");
    let (code, stdout, stderr) = run(&[
        "build",
        "--episodes",
        dir.join("run").to_str().unwrap(),
        "--chunk-len",
        "4",
        "--k",
        "5",
        "--out",
        lib.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("5 prototypes"), "{stdout}");
    // 27 windows of the successful episode only (the failed one is left out).
    assert!(stderr.contains("clustering 27 chunks of 4 x 2"), "{stderr}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("lib.meta.json")).unwrap()).unwrap();
    assert!(meta["space"].as_str().unwrap().starts_with("normalized"));
    assert!(meta["mean_loss"].as_f64().unwrap() <= meta["random_mean_loss"].as_f64().unwrap());
    let library = vlaps_search::ChunkLibrary::load(&lib, None).unwrap();
    assert_eq!(library.len(), 5);
    // Normalized within [-1, 1] here (no outliers beyond the 1st/99th percentile
    // in this data), and de-normalized back into the recorded range.
    assert!(library.normalized().iter().all(|x| (-1.01..=1.01).contains(x)));
    for i in 0..5 {
        for (t, v) in library.actions(i).chunks(2).enumerate() {
            assert!((0.0..=1.0001).contains(&v[0]) && (v[1] + 1.0).abs() < 1e-5, "chunk {i} step {t}: {v:?}");
        }
    }

    let (code, _, stderr) = run(&[
        "build",
        "--episodes",
        dir.join("run").to_str().unwrap(),
        "--include-failures",
        "--chunk-len",
        "4",
        "--k",
        "5",
        "--out",
        dir.join("all.npy").to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stderr.contains("clustering 34 chunks"), "{stderr}");
}

#[test]
fn reads_chunks_another_tool_wrote_and_inspects_them() {
    let dir = scratch("external");
    let chunks: Vec<f64> = (0..40).flat_map(|i| [(i % 4) as f64, (i / 4) as f64 * 0.1, 0.5].repeat(3)).collect();
    vlaps_npy::write(&dir.join("chunks.npy"), &[40, 3, 3], &chunks, vlaps_npy::Dtype::F64).unwrap();
    // Into a folder that does not exist yet: build makes it.
    let lib = dir.join("new/folder/lib.npy");
    let (code, _, stderr) = run(&[
        "build",
        "--actions",
        dir.join("chunks.npy").to_str().unwrap(),
        "--chunk-len",
        "3",
        "--k",
        "4",
        "--normalize",
        "z_score",
        "--metric",
        "dtw",
        "--band",
        "1",
        "--method",
        "alternating",
        "--out",
        lib.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(lib.is_file());
    let png = dir.join("lib.png");
    let (code, stdout, stderr) = run(&[
        "inspect",
        lib.to_str().unwrap(),
        "--actions",
        dir.join("chunks.npy").to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("4 chunks of 3 steps x 3 action dims"), "{stdout}");
    assert!(stdout.contains("z_score"), "{stdout}");
    assert!(stdout.contains("mean distance of 40 data chunks"), "{stdout}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = scratch("errors");
    let chunks = vec![0.0; 4 * 2 * 2];
    vlaps_npy::write(&dir.join("c.npy"), &[4, 2, 2], &chunks, vlaps_npy::Dtype::F32).unwrap();
    let c = dir.join("c.npy");
    let out = dir.join("l.npy");
    for (args, needle) in [
        (
            vec![
                "build",
                "--actions",
                c.to_str().unwrap(),
                "--chunk-len",
                "2",
                "--k",
                "9",
                "--out",
                out.to_str().unwrap(),
            ],
            "k = 9",
        ),
        (
            vec![
                "build",
                "--actions",
                c.to_str().unwrap(),
                "--chunk-len",
                "3",
                "--k",
                "2",
                "--out",
                out.to_str().unwrap(),
            ],
            "chunks of 2 steps, but --chunk-len is 3",
        ),
        (vec!["build", "--actions", c.to_str().unwrap(), "--chunk-len", "2"], "--out LIB.npy is required"),
        (vec!["build", "--actions", "nope.npy", "--chunk-len", "2", "--out", out.to_str().unwrap()], "nope.npy"),
        (
            vec!["build", "--episodes", dir.to_str().unwrap(), "--chunk-len", "2", "--out", out.to_str().unwrap()],
            "episodes.jsonl",
        ),
        (vec!["build", "--metric", "cosine", "--chunk-len", "2", "--out", out.to_str().unwrap()], "euclidean or dtw"),
        (vec!["frobnicate"], "unknown command"),
    ] {
        let (code, _, stderr) = run(&args);
        assert_eq!(code, 2, "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: missing {needle:?} in {stderr}");
    }
}

#[test]
fn the_reference_sampler_draws_more_near_the_vla_chunk_than_the_mixture() {
    let library = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/libero/library.npy");
    let (code, stdout, stderr) = run(&["proposals", library.to_str().unwrap(), "--trials", "300"]);
    assert_eq!(code, 0, "{stderr}");
    let line = stdout.lines().find(|l| l.starts_with("mean draws among the 20 nearest")).expect(&stdout);
    let mean = |name: &str| -> f64 {
        line.split(&format!("{name} ")).nth(1).unwrap().split(',').next().unwrap().parse().unwrap()
    };
    let (mixture, reference) = (mean("mixture"), mean("reference"));
    // Of 9 draws, the reference lands ~0.9 x 9 near the VLA chunk (every tails
    // draw, alpha 10 being sharp); successive sampling of the mixture far fewer.
    assert!(reference > 6.5 && reference <= 9.0, "{line}");
    assert!(mixture < reference - 2.0, "{line}");
    let (code, _, stderr) = run(&["proposals", library.to_str().unwrap(), "--alpha", "ten"]);
    assert_eq!(code, 2);
    assert!(stderr.contains("--alpha"), "{stderr}");
}
