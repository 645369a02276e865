//! Episode videos: frames encoded as MP4 (H.264) by ffmpeg, which `tools/setup
//! report` installs from Debian. ffmpeg runs as a child process fed raw RGB,
//! so the host links no codec.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};
use vlaps_plugin_api::Image;

/// Fails with what to do when ffmpeg is missing.
pub fn check_encoder() -> Result<()> {
    match Command::new("ffmpeg").arg("-version").stdout(Stdio::null()).stderr(Stdio::null()).status() {
        Ok(status) if status.success() => Ok(()),
        _ => {
            bail!("videos need ffmpeg on the PATH: `tools/setup report` installs Debian's (or apt-get install ffmpeg)")
        }
    }
}

/// Writes `frames` (all of one size) to `path` as H.264 in MP4 at `fps`.
pub fn write_mp4(path: &Path, frames: &[Image], fps: u32) -> Result<()> {
    let Some(first) = frames.first() else { bail!("{}: no frames to encode", path.display()) };
    let (width, height) = (first.width, first.height);
    if let Some(odd) = frames.iter().find(|f| (f.width, f.height) != (width, height) || !f.is_whole()) {
        bail!(
            "{}: frames of camera \"{}\" change size ({}x{}, then {}x{} with {} bytes)",
            path.display(),
            odd.name,
            width,
            height,
            odd.width,
            odd.height,
            odd.pixels.len()
        );
    }
    std::fs::create_dir_all(path.parent().expect("a video path has a parent"))?;
    let partial = path.with_extension("partial.mp4");
    // yuv420p wants even sizes: pad by one row or column where needed.
    let mut child = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", &format!("{width}x{height}")])
        .args(["-r", &fps.to_string(), "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"])
        .args(["-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "20", "-movflags", "+faststart"])
        .arg(&partial)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("cannot start ffmpeg")?;
    let mut stdin = child.stdin.take().expect("stdin is piped");
    let fed = frames.iter().try_for_each(|f| stdin.write_all(&f.pixels));
    drop(stdin);
    let output = child.wait_with_output().context("ffmpeg")?;
    if !output.status.success() || fed.is_err() {
        let _ = std::fs::remove_file(&partial);
        bail!(
            "{}: ffmpeg failed ({}): {}",
            path.display(),
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        );
    }
    std::fs::rename(&partial, path).with_context(|| format!("{}: cannot move the encoded video there", path.display()))
}
