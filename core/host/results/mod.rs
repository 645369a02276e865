//! The output directory of a run and everything in it: the lock, run.json,
//! episodes.jsonl with each episode's action, tree and video files, and
//! summary.json with table.txt. Runs, shards, merge and check all go through
//! [`OutputDir`].

mod record;
mod run_info;
mod summary;

use std::collections::{HashMap, HashSet};
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::json;

pub use record::EpisodeRecord;
pub use run_info::{check_resumable, describe_run};
pub use summary::{render, seconds, summarize, table, Summary};

/// The lock file a running host holds in its output directory.
pub const LOCK_FILE: &str = ".vlaps-host.lock";

/// Whether this process holds the directory.
pub enum Claim {
    /// Held until the file is dropped; the OS lets go however the process ends.
    Held(#[allow(dead_code)] File),
    /// The file system has no locks (some network ones): the run goes on unguarded.
    Unguarded,
    /// Another host holds it: who, as its lock file says.
    Busy(String),
}

/// What an episodes.jsonl holds, read without changing it.
#[derive(Debug)]
pub struct Finished {
    /// The last record of each key (a retried episode is appended again).
    pub records: Vec<EpisodeRecord>,
    /// An unreadable last line (being written, or torn): the bytes before it and why.
    pub torn: Option<(u64, String)>,
    /// The last record is whole but its newline is missing.
    pub unterminated: bool,
}

pub struct OutputDir {
    dir: PathBuf,
}

impl OutputDir {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        OutputDir { dir: dir.into() }
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// A file of the run, by its path relative to the directory (as records name them).
    pub fn file(&self, relative: &str) -> PathBuf {
        self.dir.join(relative)
    }

    pub fn episodes_path(&self) -> PathBuf {
        self.dir.join("episodes.jsonl")
    }

    pub fn create(&self) -> Result<()> {
        fs::create_dir_all(&self.dir).with_context(|| format!("creating {}", self.dir.display()))
    }

    /// Refuses a directory whose run files are symbolic links: writing through
    /// them would truncate or create files elsewhere.
    pub fn check_no_links(&self) -> Result<()> {
        for name in [LOCK_FILE, "run.json", "episodes.jsonl", "summary.json", "table.txt"] {
            let path = self.dir.join(name);
            if fs::symlink_metadata(&path).is_ok_and(|m| m.file_type().is_symlink()) {
                bail!(
                    "{} is a symbolic link: a run writes its files in its own directory only; replace it with the \
                     file itself, or use another --out directory",
                    path.display()
                );
            }
        }
        Ok(())
    }

    /// Locks the directory for this process: a second host on it would run the
    /// same remaining episodes and append them twice. The file is left in place
    /// (deleting it would let a third host lock a fresh one beside a holder).
    pub fn claim(&self) -> Result<Claim> {
        let path = self.dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                return Ok(Claim::Busy(fs::read_to_string(&path).unwrap_or_default().trim().to_string()))
            }
            Err(fs::TryLockError::Error(e)) => {
                eprintln!(
                    "warning: cannot lock {} ({e}); nothing stops a second host on this directory",
                    path.display()
                );
                return Ok(Claim::Unguarded);
            }
        }
        let holder = format!("pid {} on {}", std::process::id(), hostname());
        let written = file.set_len(0).and_then(|()| file.write_all(holder.as_bytes()));
        written.with_context(|| format!("writing {}", path.display()))?;
        Ok(Claim::Held(file))
    }

    /// Who holds the directory's lock, if a host is running on it now.
    pub fn running_host(&self) -> Option<String> {
        let path = self.dir.join(LOCK_FILE);
        let file = File::open(&path).ok()?;
        match file.try_lock_shared() {
            Err(fs::TryLockError::WouldBlock) => Some(fs::read_to_string(&path).unwrap_or_default().trim().to_string()),
            _ => None,
        }
    }

    /// run.json as written when the run started; `None` when there is none.
    pub fn run_info(&self) -> Result<Option<serde_json::Value>> {
        let path = self.dir.join("run.json");
        let text = match fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => bail!("{}: cannot read it: {e}", path.display()),
        };
        serde_json::from_str(&text).map(Some).with_context(|| format!("{} is not valid JSON", path.display()))
    }

    pub fn write_run_info(&self, info: &impl serde::Serialize) -> Result<()> {
        let text = serde_json::to_string_pretty(info)? + "\n";
        write_whole(&self.dir.join("run.json"), text.as_bytes())
    }

    /// Appends through a fresh handle each time, so that a record still lands
    /// in the file if something replaced it during the run (a `git checkout` or
    /// `git stash` of committed results does): a handle kept open would go on
    /// writing to the replaced file, which nothing can read any more.
    pub fn append(&self, record: &EpisodeRecord) -> Result<()> {
        let line = serde_json::to_string(record)? + "\n";
        let path = self.episodes_path();
        open_for_append(&path)?.write_all(line.as_bytes()).with_context(|| format!("appending to {}", path.display()))
    }

    /// Fails now, before any episode runs, if records cannot be appended.
    pub fn check_appendable(&self) -> Result<()> {
        open_for_append(&self.episodes_path()).map(drop)
    }

    /// Writes all of episodes.jsonl at once (merge).
    pub fn write_episodes<'a>(&self, records: impl IntoIterator<Item = &'a EpisodeRecord>) -> Result<()> {
        let mut lines = String::new();
        for r in records {
            lines += &(serde_json::to_string(r)? + "\n");
        }
        write_whole(&self.episodes_path(), lines.as_bytes())
    }

    /// Finished episodes of an earlier, interrupted run. A torn last line (the
    /// process died mid-write) is cut off, and a whole last record without
    /// its newline gets one, so appending continues cleanly.
    pub fn read_finished(&self) -> Result<Vec<EpisodeRecord>> {
        let finished = self.parse_finished()?;
        let path = self.episodes_path();
        if let Some((good_bytes, error)) = finished.torn {
            eprintln!("warning: {}: dropping an incomplete last line ({error})", path.display());
            OpenOptions::new().write(true).open(&path)?.set_len(good_bytes)?;
        } else if finished.unterminated {
            open_for_append(&path)?.write_all(b"\n").with_context(|| format!("appending to {}", path.display()))?;
        }
        Ok(finished.records)
    }

    pub fn parse_finished(&self) -> Result<Finished> {
        let path = self.episodes_path();
        let bytes = match fs::read(&path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => bail!("reading {}: {e}", path.display()),
        };
        let mut records = Vec::new();
        let mut good_bytes = 0u64;
        let mut torn = None;
        let mut unterminated = false;
        let lines: Vec<&[u8]> = bytes.split(|&b| b == b'\n').collect();
        for (i, line) in lines.iter().enumerate() {
            let last = i + 1 == lines.len();
            if last && line.is_empty() {
                break; // the file ended with its newline
            }
            let text = std::str::from_utf8(line).map_err(|e| e.to_string());
            if text.as_ref().is_ok_and(|t| t.trim().is_empty()) {
                good_bytes += line.len() as u64 + 1;
                continue;
            }
            match text.and_then(|t| serde_json::from_str::<EpisodeRecord>(t).map_err(|e| e.to_string())) {
                Ok(record) => {
                    records.push(record);
                    good_bytes += line.len() as u64 + 1;
                    unterminated = last;
                }
                // Only the last line can be one being written, or torn (in a multi-byte character too).
                Err(e) if last => {
                    torn = Some((good_bytes, e));
                    break;
                }
                Err(e) => bail!("{}: line {} is not an episode record: {e}", path.display(), i + 1),
            }
        }
        let mut last: HashMap<String, usize> = HashMap::new();
        for (i, r) in records.iter().enumerate() {
            last.insert(r.key.clone(), i);
        }
        let records = records.into_iter().enumerate().filter(|(i, r)| last[&r.key] == *i).map(|(_, r)| r).collect();
        Ok(Finished { records, torn, unterminated })
    }

    /// Removes the finished records of `keys` from episodes.jsonl (errors stay:
    /// they are no results).
    pub fn drop_records(&self, keys: &HashSet<String>) -> Result<()> {
        let path = self.episodes_path();
        let mut text = String::new();
        for line in fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?.lines() {
            let keep = serde_json::from_str::<EpisodeRecord>(line)
                .map_or(true, |r| !keys.contains(&r.key) || r.error.is_some());
            if keep {
                text.push_str(line);
                text.push('\n');
            }
        }
        write_whole(&path, text.as_bytes())
    }

    /// Writes an episode's executed actions where its record says.
    pub fn save_actions(&self, record: &EpisodeRecord, action_dim: usize) -> Result<()> {
        let Some(file) = &record.actions_file else { return Ok(()) };
        let path = self.file(file);
        if path.exists() {
            return Ok(());
        }
        fs::create_dir_all(path.parent().expect("actions/ has a parent"))?;
        let values: Vec<f64> = record.outcome.actions.iter().map(|&x| x as f64).collect();
        vlaps_npy::write(&path, &[values.len() / action_dim, action_dim], &values, vlaps_npy::Dtype::F32)?;
        Ok(())
    }

    /// Writes an episode's dumped trees where its record says.
    pub fn save_trees(&self, record: &EpisodeRecord) -> Result<()> {
        for (file, tree) in record.tree_files.iter().zip(&record.outcome.trees) {
            let path = self.file(file);
            if path.exists() {
                continue;
            }
            fs::create_dir_all(path.parent().expect("trees/ has a parent"))?;
            let dump = json!({"episode": &record.key, "fingerprint": &record.fingerprint, "decision": tree.decision, "step": tree.step, "tree": &tree.tree});
            fs::write(&path, serde_json::to_string(&dump)?)
                .with_context(|| format!("{}: cannot write it", path.display()))?;
        }
        Ok(())
    }

    /// Copies a record's action, tree and video files from another run's directory (merge).
    pub fn copy_files_of(&self, record: &EpisodeRecord, from: &OutputDir) -> Result<()> {
        for file in record.actions_file.iter().chain(&record.tree_files).chain(&record.video_file) {
            let (source, target) = (from.file(file), self.file(file));
            fs::create_dir_all(target.parent().expect("a result file has a parent"))?;
            fs::copy(&source, &target)
                .with_context(|| format!("copying {} to {}", source.display(), target.display()))?;
        }
        Ok(())
    }

    /// summary.json and table.txt.
    pub fn write_summary(&self, summary: &Summary) -> Result<()> {
        let text = serde_json::to_string_pretty(summary)? + "\n";
        write_whole(&self.dir.join("summary.json"), text.as_bytes())?;
        write_whole(&self.dir.join("table.txt"), table(summary).as_bytes())
    }
}

/// Writes a file whole or not at all: into a file beside it, renamed over it.
fn write_whole(path: &Path, bytes: &[u8]) -> Result<()> {
    let partial =
        path.with_extension(format!("{}.partial", path.extension().and_then(|e| e.to_str()).unwrap_or_default()));
    fs::write(&partial, bytes)
        .and_then(|()| fs::rename(&partial, path))
        .with_context(|| format!("writing {}", path.display()))
}

fn open_for_append(path: &Path) -> Result<File> {
    OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("opening {}", path.display()))
}

fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname").map_or_else(|_| "this machine".into(), |h| h.trim().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(key: &str) -> String {
        serde_json::to_string(&EpisodeRecord::for_test(key, "", "vla_only", Default::default())).unwrap()
    }

    fn dir_with(name: &str, episodes: &[u8]) -> OutputDir {
        let dir = std::env::temp_dir().join(format!("vlaps-results-{name}-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join("episodes.jsonl"), episodes).unwrap();
        OutputDir::new(dir)
    }

    #[test]
    fn a_last_record_without_its_newline_gets_one_before_the_next_append() {
        let out = dir_with("unterminated", format!("{}\n{}", record("a"), record("b")).as_bytes());
        assert_eq!(out.read_finished().unwrap().len(), 2);
        out.append(&serde_json::from_str(&record("c")).unwrap()).unwrap();
        let keys: Vec<String> = out.read_finished().unwrap().into_iter().map(|r| r.key).collect();
        assert_eq!(keys, ["a", "b", "c"]);
    }

    #[test]
    fn a_line_torn_inside_a_multibyte_character_is_dropped() {
        let mut bytes = format!("{}\n", record("a")).into_bytes();
        let whole = bytes.len() as u64;
        bytes.extend_from_slice(&"{\"key\":\"é".as_bytes()[..9]); // cut inside the two bytes of é
        let out = dir_with("torn", &bytes);
        assert_eq!(out.read_finished().unwrap().len(), 1);
        assert_eq!(fs::metadata(out.episodes_path()).unwrap().len(), whole);
    }

    #[test]
    fn run_files_that_are_symbolic_links_are_refused() {
        let out = dir_with("symlinks", b"");
        let elsewhere = out.path().join("elsewhere.jsonl");
        fs::remove_file(out.episodes_path()).unwrap();
        std::os::unix::fs::symlink(&elsewhere, out.episodes_path()).unwrap();
        let error = out.check_no_links().unwrap_err().to_string();
        assert!(error.contains("episodes.jsonl is a symbolic link"), "{error}");
        assert!(!elsewhere.exists(), "nothing was written through the link");
    }

    #[test]
    fn a_bad_line_before_the_last_is_an_error_naming_it() {
        let out = dir_with("bad", format!("{}\nnot json\n{}\n", record("a"), record("b")).as_bytes());
        let error = out.parse_finished().unwrap_err().to_string();
        assert!(error.contains("line 2 is not an episode record"), "{error}");
    }
}
