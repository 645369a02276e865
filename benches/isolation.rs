//! What `experiment.isolation = "process"` costs: the same experiment run with
//! its workers as threads and as child processes, alternating, and the wall
//! time per episode of each (medians over the repeats). The difference is the
//! child's start (loading the plugins once more) and one JSON line each way
//! per episode.
//!
//!     cargo bench --bench isolation                      # the toy experiment
//!     cargo bench --bench isolation -- configs/quickstart.toml --set 'experiment.init_states="0..2"'
//!
//! `VLAPS_BENCH_REPEATS` sets the repeats (default 5).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

fn main() {
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let config = match args.first() {
        Some(first) if !first.starts_with("--") => args.remove(0),
        _ => "configs/toy.toml".into(),
    };
    let repeats: usize = std::env::var("VLAPS_BENCH_REPEATS").ok().and_then(|r| r.parse().ok()).unwrap_or(5);
    let out = repo.join("target/bench-isolation");
    let mut seconds = [Vec::new(), Vec::new()];
    let mut episodes = 0;
    for _ in 0..repeats {
        for (i, isolation) in ["thread", "process"].iter().enumerate() {
            let _ = std::fs::remove_dir_all(&out);
            let start = Instant::now();
            let status = Command::new(env!("CARGO_BIN_EXE_vlaps-host"))
                .current_dir(&repo)
                .args(["--config", &config, "--out", out.to_str().unwrap(), "--quiet"])
                .args(&args)
                .args(["--set", &format!("experiment.isolation=\"{isolation}\"")])
                .stdout(std::process::Stdio::null())
                .status()
                .expect("vlaps-host runs");
            seconds[i].push(start.elapsed().as_secs_f64());
            assert!(status.success(), "vlaps-host --config {config} {args:?} with {isolation} isolation: {status}");
            episodes = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap().lines().count();
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (thread, process) = (median(&mut seconds[0]), median(&mut seconds[1]));
    let per = |s: f64| 1e3 * s / episodes as f64;
    println!("{config} {args:?}: {episodes} episodes, median of {repeats} runs each");
    println!("  thread isolation:  {thread:.3} s ({:.2} ms per episode)", per(thread));
    println!("  process isolation: {process:.3} s ({:.2} ms per episode)", per(process));
    println!(
        "  process costs {:+.2} ms per episode ({:+.1}% of the run)",
        per(process) - per(thread),
        100.0 * (process / thread - 1.0)
    );
}
