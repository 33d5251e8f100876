//! Frames of a video through the system's `ffmpeg` and `ffprobe` (subprocesses: the size,
//! rate and frame times from `ffprobe`, the pixels as raw RGB piped out of `ffmpeg`), or of a
//! folder of images sorted by name. A subprocess rather than a decoding crate: the Rust
//! bindings (`ffmpeg-next`) link the same libraries and need their headers to build, which
//! would make every build of the CLI depend on them.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};

use smirk::error::{Result, SmirkError};
use smirk::io::{fs, image as image_io};

/// One decoded frame: RGB8 (video) or RGBA8 (images) pixels and its time.
pub struct Frame {
    pub time_s: f64,
    pub data: Vec<u8>,
    pub width: usize,
    pub height: usize,
    /// The image's file name (frames from a folder).
    pub name: Option<String>,
}

/// What `ffprobe` says of a video's first video stream.
#[derive(Debug, Clone)]
pub struct Probe {
    pub width: usize,
    pub height: usize,
    pub fps: f64,
    /// Presentation times of its frames, from the packets (no decoding), sorted, from 0.
    pub times: Vec<f64>,
}

fn io_err(path: &Path, source: std::io::Error) -> SmirkError {
    SmirkError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Run a tool, mapping "not installed" to the message that says what to do.
fn spawn(cmd: &mut Command, tool: &str) -> Result<Child> {
    cmd.spawn().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            SmirkError::Invalid(format!(
                "{tool} not found: install ffmpeg (apt-get install ffmpeg) or pass --frames DIR"
            ))
        } else {
            io_err(Path::new(tool), e)
        }
    })
}

fn ffprobe(path: &Path, args: &[&str]) -> Result<String> {
    let child = spawn(
        Command::new("ffprobe")
            .args(["-v", "error", "-select_streams", "v:0"])
            .args(args)
            .arg(path)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
        "ffprobe",
    )?;
    let out = child.wait_with_output().map_err(|e| io_err(path, e))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(SmirkError::format(
            path.display().to_string(),
            format!("not a video ffprobe can read: {}", err.trim()),
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// A rate such as `30000/1001`.
fn parse_rate(s: &str) -> Option<f64> {
    let (n, d) = s.split_once('/').unwrap_or((s, "1"));
    let (n, d) = (n.trim().parse::<f64>().ok()?, d.trim().parse::<f64>().ok()?);
    (n > 0.0 && d > 0.0).then_some(n / d)
}

/// The size, rate and frame times of `path`'s first video stream.
pub fn probe(path: &Path) -> Result<Probe> {
    let len = std::fs::metadata(path).map_err(|e| io_err(path, e))?.len();
    if len == 0 {
        return Err(SmirkError::format(
            path.display().to_string(),
            "empty file (0 bytes), not a video",
        ));
    }
    let csv = ffprobe(
        path,
        &[
            "-show_entries",
            "stream=width,height,avg_frame_rate,r_frame_rate",
            "-of",
            "csv=p=0",
        ],
    )?;
    let line = csv
        .lines()
        .find(|l| !l.trim().is_empty())
        .ok_or_else(|| SmirkError::format(path.display().to_string(), "no video stream"))?;
    let f: Vec<&str> = line.split(',').map(str::trim).collect();
    let bad = || SmirkError::format(path.display().to_string(), format!("ffprobe said {line:?}"));
    let (width, height) = match (f.first(), f.get(1)) {
        (Some(w), Some(h)) => (w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?),
        _ => return Err(bad()),
    };
    let fps = f
        .get(3)
        .and_then(|r| parse_rate(r))
        .or_else(|| f.get(2).and_then(|r| parse_rate(r)))
        .ok_or_else(bad)?;
    let packets = ffprobe(
        path,
        &["-show_entries", "packet=pts_time", "-of", "csv=p=0"],
    )?;
    let mut times: Vec<f64> = packets
        .lines()
        .filter_map(|l| l.trim().trim_end_matches(',').parse::<f64>().ok())
        .collect();
    times.sort_by(f64::total_cmp);
    if let Some(&t0) = times.first() {
        times.iter_mut().for_each(|t| *t -= t0);
    }
    Ok(Probe {
        width,
        height,
        fps,
        times,
    })
}

/// A video's frames, decoded by `ffmpeg` as they are read.
pub struct VideoFrames {
    path: PathBuf,
    child: Child,
    stdout: ChildStdout,
    stderr: Option<std::thread::JoinHandle<String>>,
    pub probe: Probe,
    index: usize,
}

impl VideoFrames {
    pub fn open(path: &Path) -> Result<Self> {
        let probe = probe(path)?;
        let mut child = spawn(
            Command::new("ffmpeg")
                .args(["-v", "error", "-nostdin", "-noautorotate", "-i"])
                .arg(path)
                .args(["-map", "0:v:0", "-vsync", "passthrough", "-f", "rawvideo"])
                .args(["-pix_fmt", "rgb24", "-"])
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped()),
            "ffmpeg",
        )?;
        let stdout = child.stdout.take().expect("piped");
        let mut err = child.stderr.take().expect("piped");
        // Read on the side, so a chatty decoder never blocks on a full pipe.
        let stderr = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = err.read_to_string(&mut s);
            s
        });
        Ok(VideoFrames {
            path: path.to_path_buf(),
            child,
            stdout,
            stderr: Some(stderr),
            probe,
            index: 0,
        })
    }

    /// The next frame, or `None` at the end; an error where ffmpeg failed.
    pub fn next_frame(&mut self) -> Result<Option<Frame>> {
        let (w, h) = (self.probe.width, self.probe.height);
        let mut data = vec![0u8; w * h * 3];
        let mut filled = 0;
        while filled < data.len() {
            match self.stdout.read(&mut data[filled..]) {
                Ok(0) => break,
                Ok(n) => filled += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(io_err(&self.path, e)),
            }
        }
        if filled < data.len() {
            let status = self.child.wait().map_err(|e| io_err(&self.path, e))?;
            let err = self.stderr.take().map(|t| t.join().unwrap_or_default());
            if !status.success() {
                return Err(SmirkError::format(
                    self.path.display().to_string(),
                    format!("ffmpeg failed: {}", err.unwrap_or_default().trim()),
                ));
            }
            return Ok(None);
        }
        let i = self.index;
        self.index += 1;
        let time_s = match self.probe.times.get(i) {
            Some(&t) if i == 0 || t > self.probe.times[i - 1] => t,
            _ => i as f64 / self.probe.fps,
        };
        Ok(Some(Frame {
            time_s,
            data,
            width: w,
            height: h,
            name: None,
        }))
    }
}

impl Drop for VideoFrames {
    fn drop(&mut self) {
        // Stopped early (--max-frames, an error): ffmpeg need not decode the rest.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The images of a folder (png, jpg, jpeg, bmp, webp), sorted by name.
pub fn list_frames(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| io_err(dir, e))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                ["png", "jpg", "jpeg", "bmp", "webp"].contains(&e.to_ascii_lowercase().as_str())
            })
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(SmirkError::Invalid(format!(
            "{}: no images (png, jpg, bmp, webp) in the folder",
            dir.display()
        )));
    }
    Ok(files)
}

/// Frame `i` of a folder, at `i / fps` seconds.
pub fn read_image_frame(path: &Path, i: usize, fps: f64) -> Result<Frame> {
    let (data, width, height) = image_io::decode_rgba8(&fs::read(path)?)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))?;
    Ok(Frame {
        time_s: i as f64 / fps,
        data,
        width,
        height,
        name: path.file_name().map(|n| n.to_string_lossy().into_owned()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_parse_as_fractions() {
        assert_eq!(parse_rate("30/1"), Some(30.0));
        assert!((parse_rate("30000/1001").unwrap() - 29.97).abs() < 1e-2);
        assert_eq!(parse_rate("0/0"), None);
        assert_eq!(parse_rate("25"), Some(25.0));
    }
}
