//! `vlaps-library`: build, inspect and benchmark the chunk libraries VLAPS draws
//! candidates from.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use vlaps_search::ChunkLibrary;

use vlaps_library::chunks::{self, Source};
use vlaps_library::cluster::{self, Method, Metric, Scheme, Settings};
use vlaps_library::{plot, sidecar, BuildRequest};

const USAGE: &str = "\
vlaps-library: action-chunk libraries for VLAPS

USAGE:
    vlaps-library build SOURCES --chunk-len H --out LIB.npy [OPTIONS]
    vlaps-library inspect LIB.npy [SOURCES] [--png OUT.png]
    vlaps-library bench [--sizes 10000,100000] [--k 2000] [--chunk-len 4] [--dim 7] [--sample 8000]
    vlaps-library proposals LIB.npy [--alpha 10] [--epsilon 0.1] [--draws 9] [--near 20] [--noise 0]
                           [--trials 2000] [--seed 0]
        how many of the k - 1 library draws land among the chunks nearest the
        VLA's, for each search.proposal_sampling (the VLA chunk: a random library
        chunk plus Gaussian noise of --noise, in the normalized space)

SOURCES (repeatable):
    --episodes DIR         a vlaps-host output run with experiment.save_actions = true
                           (successful episodes; add --include-failures for all)
    --actions FILE.npy     (T, A) actions of one episode, or (N, H, A) chunks
    --synthetic N          N random-walk chunks (for benchmarks; --dim sets A, default 7)
    --bounds LOW:HIGH,...  a first library without demonstrations: --bounds-chunks chunks (default
                           20000) inside the action box, one LOW:HIGH per action dimension; half
                           hold one action, half move in a straight line (docs/libraries.md)

BUILD OPTIONS:
    --k K                  prototypes (default 2000, the paper's); at most about a tenth of the
                           chunks, or the prototypes are little more than the chunks themselves
    --stride S             actions between consecutive windows of an episode (default 1)
    --normalize SCHEME     percentile (1st/99th to [-1, 1], default), z_score or none
    --metric NAME          euclidean (default) or dtw [--band W]
    --method NAME          fasterpam (default) or alternating
    --sample N             chunks per CLARA subset (default 8000); all chunks when fewer
    --repeats R            CLARA subsets to try (default 3)
    --max-iter I           iterations of the k-medoids method (default 100)
    --seed S               (default 0)

OUTPUT (build): LIB.npy (K x H x A float32, in the NORMALIZED space), LIB.norm.json
(the normalization, which vlaps-host reads beside the library), LIB.meta.json
(sources, settings, losses, time, peak memory).";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("build") => build(&args[1..]),
        Some("inspect") => inspect(&args[1..]),
        Some("bench") => bench(&args[1..]),
        Some("proposals") => proposals(&args[1..]),
        Some("-h" | "--help") | None => {
            println!("{USAGE}");
            Ok(())
        }
        Some(other) => Err(anyhow::anyhow!("unknown command `{other}`\n\n{USAGE}")),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// Flags as `--name value` pairs, plus bare flags.
struct Flags {
    pairs: Vec<(String, String)>,
    switches: Vec<String>,
    positional: Vec<String>,
}

const SWITCHES: [&str; 1] = ["--include-failures"];

impl Flags {
    fn parse(args: &[String], known: &[&str]) -> Result<Self> {
        let mut flags = Flags { pairs: Vec::new(), switches: Vec::new(), positional: Vec::new() };
        let mut iter = args.iter();
        while let Some(arg) = iter.next() {
            if SWITCHES.contains(&arg.as_str()) {
                flags.switches.push(arg.clone());
            } else if arg.starts_with("--") {
                if !known.contains(&arg.as_str()) {
                    bail!("unknown option `{arg}`\n\n{USAGE}");
                }
                let value = iter.next().with_context(|| format!("{arg} needs a value"))?;
                flags.pairs.push((arg.clone(), value.clone()));
            } else {
                flags.positional.push(arg.clone());
            }
        }
        Ok(flags)
    }

    fn get(&self, name: &str) -> Option<&str> {
        self.pairs.iter().rev().find(|(n, _)| n == name).map(|(_, v)| v.as_str())
    }

    fn number<T: std::str::FromStr>(&self, name: &str, default: T) -> Result<T> {
        match self.get(name) {
            None => Ok(default),
            Some(v) => v.parse().map_err(|_| anyhow::anyhow!("{name} expects a number, found `{v}`")),
        }
    }

    fn sources(&self) -> Result<Vec<Source>> {
        let include_failures = self.switches.iter().any(|s| s == "--include-failures");
        let seed = self.number("--seed", 0u64)?;
        self.pairs
            .iter()
            .filter_map(|(name, value)| match name.as_str() {
                "--episodes" => Some(Ok(Source::Episodes { dir: PathBuf::from(value), include_failures })),
                "--actions" => Some(Ok(Source::Array(PathBuf::from(value)))),
                "--synthetic" => Some(
                    value
                        .parse()
                        .map(|count| Source::Synthetic { count, seed })
                        .map_err(|_| anyhow::anyhow!("--synthetic expects a count, found `{value}`")),
                ),
                "--bounds" => Some(self.number("--bounds-chunks", 20000usize).and_then(|count| {
                    let (low, high) = parse_bounds(value)?;
                    Ok(Source::Bounds { low, high, count, seed })
                })),
                _ => None,
            })
            .collect()
    }

    fn metric(&self) -> Result<Metric> {
        let band = self
            .get("--band")
            .map(|b| b.parse())
            .transpose()
            .map_err(|_| anyhow::anyhow!("--band expects a number of steps"))?;
        match self.get("--metric").unwrap_or("euclidean") {
            "euclidean" => Ok(Metric::Euclidean),
            "dtw" => Ok(Metric::Dtw { band }),
            other => bail!("--metric must be euclidean or dtw, found `{other}`"),
        }
    }
}

const SOURCE_FLAGS: [&str; 7] =
    ["--episodes", "--actions", "--synthetic", "--bounds", "--bounds-chunks", "--dim", "--seed"];

fn build(args: &[String]) -> Result<()> {
    let known: Vec<&str> = SOURCE_FLAGS
        .iter()
        .copied()
        .chain([
            "--chunk-len",
            "--out",
            "--k",
            "--stride",
            "--normalize",
            "--metric",
            "--band",
            "--method",
            "--sample",
            "--repeats",
            "--max-iter",
        ])
        .collect();
    let flags = Flags::parse(args, &known)?;
    if let Some(extra) = flags.positional.first() {
        bail!("unexpected argument `{extra}`\n\n{USAGE}");
    }
    let out = PathBuf::from(flags.get("--out").context("--out LIB.npy is required")?);
    // Before the clustering, so that a folder that cannot be made costs nothing.
    if let Some(folder) = out.parent().filter(|f| !f.as_os_str().is_empty()) {
        std::fs::create_dir_all(folder)
            .with_context(|| format!("--out {}: cannot create its folder", out.display()))?;
    }
    let steps: usize = flags.number("--chunk-len", 0)?;
    if steps == 0 {
        bail!("--chunk-len H is required (the VLA's chunk length)");
    }
    let scheme = match flags.get("--normalize").unwrap_or("percentile") {
        "percentile" => Scheme::Percentile,
        "z_score" => Scheme::ZScore,
        "none" => Scheme::None,
        other => bail!("--normalize must be percentile, z_score or none, found `{other}`"),
    };
    let method = match flags.get("--method").unwrap_or("fasterpam") {
        "fasterpam" => Method::FasterPam,
        "alternating" => Method::Alternating,
        other => bail!("--method must be fasterpam or alternating, found `{other}`"),
    };
    let settings = Settings {
        k: flags.number("--k", 2000)?,
        metric: flags.metric()?,
        method,
        sample: flags.number("--sample", 8000)?,
        repeats: flags.number("--repeats", 3)?,
        max_iter: flags.number("--max-iter", 100)?,
        seed: flags.number("--seed", 0)?,
    };
    let request = BuildRequest {
        sources: flags.sources()?,
        chunk_len: steps,
        stride: flags.number("--stride", 1)?,
        synthetic_dim: flags.number("--dim", 7)?,
        scheme,
        settings,
        out,
    };
    let report = vlaps_library::build(&request)?;
    println!(
        "{}: {} prototypes; mean distance to the nearest prototype {:.4} (K random chunks: {:.4}); {:.1} s, peak memory {:.0} MiB",
        request.out.display(),
        request.settings.k,
        report.clustering.mean_loss,
        report.clustering.random_mean_loss,
        report.clustering.seconds,
        report.peak_memory_mib.unwrap_or(f64::NAN)
    );
    Ok(())
}

fn proposals(args: &[String]) -> Result<()> {
    use vlaps_search::rng::Rng;
    use vlaps_search::sampling;
    let flags = Flags::parse(args, &["--alpha", "--epsilon", "--draws", "--near", "--noise", "--trials", "--seed"])?;
    let [path] = &flags.positional[..] else { bail!("proposals takes one library file\n\n{USAGE}") };
    let library = ChunkLibrary::load(Path::new(path), None).map_err(anyhow::Error::msg)?;
    let (alpha, epsilon, noise) =
        (flags.number("--alpha", 10.0)?, flags.number("--epsilon", 0.1)?, flags.number("--noise", 0.0)?);
    let (draws, near, trials) =
        (flags.number("--draws", 9usize)?, flags.number("--near", 20usize)?, flags.number("--trials", 2000usize)?);
    let mut rng = Rng::new(flags.number("--seed", 0u64)?);
    let (mut mixture, mut reference) = (0usize, 0usize);
    for _ in 0..trials {
        let vla: Vec<f32> = library
            .normalized_chunk(rng.below(library.len()))
            .iter()
            .map(|&x| x + (noise * rng.normal()) as f32)
            .collect();
        let distances: Vec<f64> =
            (0..library.len()).map(|i| vlaps_distances::euclidean(&vla, library.normalized_chunk(i))).collect();
        let mut order: Vec<usize> = (0..library.len()).collect();
        order.sort_by(|&x, &y| distances[x].total_cmp(&distances[y]));
        let mut nearest = vec![false; library.len()];
        order.iter().take(near).for_each(|&i| nearest[i] = true);
        let log_beta = sampling::log_epsilon_softmax(&distances, alpha, epsilon);
        mixture +=
            sampling::sample_without_replacement(&log_beta, draws, &mut rng).iter().filter(|&&i| nearest[i]).count();
        reference += sampling::sample_coin_then_softmax(&distances, alpha, epsilon, draws, &mut rng)
            .iter()
            .filter(|&&i| nearest[i])
            .count();
    }
    println!("{path}: {} chunks; alpha {alpha}, epsilon {epsilon}, {draws} draws, VLA chunk = a library chunk + noise {noise}, {trials} trials", library.len());
    println!(
        "mean draws among the {near} nearest chunks: mixture {:.2}, reference {:.2}",
        mixture as f64 / trials as f64,
        reference as f64 / trials as f64
    );
    Ok(())
}

fn inspect(args: &[String]) -> Result<()> {
    let known: Vec<&str> = SOURCE_FLAGS.iter().copied().chain(["--png", "--metric", "--band", "--stride"]).collect();
    let flags = Flags::parse(args, &known)?;
    let [path] = &flags.positional[..] else { bail!("inspect takes one library file\n\n{USAGE}") };
    let path = PathBuf::from(path);
    let library = ChunkLibrary::load(&path, None).map_err(anyhow::Error::msg)?;
    let (h, a) = (library.shape.chunk_len as usize, library.shape.action_dim as usize);
    println!("{}: {} chunks of {h} steps x {a} action dims", path.display(), library.len());
    println!("normalization: {}", serde_json::to_string(&library.normalization)?);
    let meta: Option<serde_json::Value> =
        std::fs::read_to_string(sidecar(&path, "meta.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    if let Some(meta) = &meta {
        println!(
            "built from {} chunks; mean loss {:.4} (K random chunks {:.4})",
            meta["chunks"],
            meta["mean_loss"].as_f64().unwrap_or(f64::NAN),
            meta["random_mean_loss"].as_f64().unwrap_or(f64::NAN)
        );
    }
    println!("{:>4}  {:>22}  {:>22}", "dim", "normalized [min, max]", "actions [min, max]");
    let actions: Vec<f32> = (0..library.len()).flat_map(|i| library.actions(i).to_vec()).collect();
    for d in 0..a {
        let range = |v: &[f32]| {
            v.iter().skip(d).step_by(a).fold((f32::INFINITY, f32::NEG_INFINITY), |(l, u), &x| (l.min(x), u.max(x)))
        };
        let (nl, nu) = range(library.normalized());
        let (al, au) = range(&actions);
        println!("{d:>4}  [{nl:>9.3}, {nu:>9.3}]  [{al:>9.3}, {au:>9.3}]");
    }

    let sources = flags.sources()?;
    let data = if sources.is_empty() {
        None
    } else {
        let chunks = chunks::collect(&sources, h, flags.number("--stride", 1)?, a)?;
        Some(cluster::normalize(&chunks, &library.normalization))
    };
    if let Some(data) = &data {
        // The metric the library was built with, unless --metric says otherwise.
        let built_with =
            meta.as_ref().and_then(|m| serde_json::from_value::<Metric>(m["settings"]["metric"].clone()).ok());
        let metric = match (flags.get("--metric"), built_with) {
            (None, Some(metric)) => metric,
            _ => flags.metric()?,
        };
        let prototypes: Vec<&[f32]> = (0..library.len()).map(|i| library.normalized_chunk(i)).collect();
        let loss = cluster::mean_nearest_distance(data, &prototypes, metric);
        println!("mean distance of {} data chunks to the nearest prototype ({metric:?}): {loss:.4}", data.len());
    }
    if let Some(png) = flags.get("--png") {
        let empty = Vec::new();
        let points = data.as_ref().map_or(&empty, |d| &d.data);
        plot::write(
            Path::new(png),
            if points.is_empty() { library.normalized() } else { points },
            library.normalized(),
            h * a,
            a,
        )?;
        println!(
            "{png}: histograms of each normalized action dimension (data grey, prototypes red), then data (grey) and \
             prototypes (red) on the data's first two principal components"
        );
    }
    Ok(())
}

fn bench(args: &[String]) -> Result<()> {
    let flags = Flags::parse(args, &["--sizes", "--k", "--chunk-len", "--dim", "--sample", "--metric"])?;
    let sizes: Vec<usize> = flags
        .get("--sizes")
        .unwrap_or("10000,100000")
        .split(',')
        .map(|s| s.trim().parse().map_err(|_| anyhow::anyhow!("--sizes expects numbers, found `{s}`")))
        .collect::<Result<_>>()?;
    let dir = std::env::temp_dir().join(format!("vlaps-library-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let exe = std::env::current_exe()?;
    println!(
        "{:>8}  {:>6}  {:>8}  {:>10}  {:>10}  {:>12}",
        "chunks", "k", "subset", "seconds", "peak MiB", "loss/random"
    );
    for n in sizes {
        let out = dir.join(format!("lib_{n}.npy"));
        let k = flags.get("--k").unwrap_or("2000");
        let status = std::process::Command::new(&exe)
            .args(["build", "--synthetic", &n.to_string(), "--k", k, "--out"])
            .arg(&out)
            .args(["--chunk-len", flags.get("--chunk-len").unwrap_or("4"), "--dim", flags.get("--dim").unwrap_or("7")])
            .args([
                "--sample",
                flags.get("--sample").unwrap_or("8000"),
                "--metric",
                flags.get("--metric").unwrap_or("euclidean"),
            ])
            .stdout(std::process::Stdio::null())
            .status()?;
        if !status.success() {
            bail!("building the {n}-chunk library failed");
        }
        let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(sidecar(&out, "meta.json"))?)?;
        println!(
            "{n:>8}  {k:>6}  {:>8}  {:>10.1}  {:>10.0}  {:>12.3}",
            meta["clara_subset_size"],
            meta["seconds"].as_f64().unwrap_or(f64::NAN),
            meta["peak_memory_mib"].as_f64().unwrap_or(f64::NAN),
            meta["mean_loss"].as_f64().unwrap_or(f64::NAN) / meta["random_mean_loss"].as_f64().unwrap_or(f64::NAN)
        );
    }
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

/// `--bounds -1:1,0:0.5`: one `LOW:HIGH` per action dimension.
fn parse_bounds(text: &str) -> Result<(Vec<f32>, Vec<f32>)> {
    let mut bounds = (Vec::new(), Vec::new());
    for (i, pair) in text.split(',').enumerate() {
        let parsed = pair
            .split_once(':')
            .and_then(|(l, h)| Some((l.trim().parse::<f32>().ok()?, h.trim().parse::<f32>().ok()?)));
        match parsed {
            Some((low, high)) if low.is_finite() && high.is_finite() && low <= high => {
                bounds.0.push(low);
                bounds.1.push(high);
            }
            _ => bail!("--bounds: dimension {i} is `{pair}`, expected LOW:HIGH with LOW <= HIGH (as in -1:1,0:0.5)"),
        }
    }
    Ok(bounds)
}
