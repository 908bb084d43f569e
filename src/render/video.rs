//! Frames -> H.264 in fast-start MP4, through Debian's `ffmpeg` (libx264), plus a PNG poster.
//!
//! Why ffmpeg's x264 rather than a crate (docs/architecture.md has the long form): best quality
//! per byte measured here (PSNR 41.6 at 1.5 MB per 1000 frames, vs openh264's Constrained
//! Baseline at ~2.5x the size), ~200 fps, fast-start MP4 (index first, so one request starts
//! playback) from a muxer everyone uses, maintained by Debian; it runs as a separate process,
//! so its GPL licence does not reach pairlab's code, and it encodes while we render.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use super::RenderError;

/// A frame rate as a fraction (Humanoid's 1/0.015 s is 200/3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fps {
    pub num: u32,
    pub den: u32,
}

impl Fps {
    /// The real-time rate for steps of `dt` seconds: the smallest denominator that makes it whole.
    pub fn for_dt(dt: f64) -> Fps {
        let rate = 1.0 / dt;
        for den in 1..=1000u32 {
            let num = rate * den as f64;
            if (num - num.round()).abs() < 1e-6 * num {
                return Fps {
                    num: num.round() as u32,
                    den,
                };
            }
        }
        Fps {
            num: (rate * 1000.0).round() as u32,
            den: 1000,
        }
    }

    pub fn as_f64(self) -> f64 {
        self.num as f64 / self.den as f64
    }
}

/// Streams RGB frames into an ffmpeg process that writes an MP4 beside `path`; `finish` moves
/// it into place only once ffmpeg succeeded, so a failed or killed run leaves no broken video.
pub struct VideoEncoder {
    child: Child,
    stdin: Option<ChildStdin>,
    tmp: PathBuf,
    path: PathBuf,
    frame_bytes: usize,
    frames: usize,
}

impl VideoEncoder {
    pub fn start(path: &Path, width: u32, height: u32, fps: Fps) -> Result<Self, RenderError> {
        let name = path
            .file_name()
            .map_or_else(|| "video".into(), |n| n.to_string_lossy().into_owned());
        let tmp = path.with_file_name(format!(".{name}.{}.partial", std::process::id()));
        let gop = ((fps.as_f64()).round() as u32).max(1); // a keyframe every second: quick seeks
        let mut child = Command::new("ffmpeg")
            .args(["-hide_banner", "-loglevel", "error", "-nostdin", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}")])
            .args(["-framerate", &format!("{}/{}", fps.num, fps.den)])
            .args(["-i", "pipe:0"])
            .args(["-c:v", "libx264", "-preset", "veryfast", "-crf", "23"])
            .args(["-pix_fmt", "yuv420p", "-g", &gop.to_string()])
            .args(["-threads", "1", "-movflags", "+faststart", "-f", "mp4"])
            .arg(&tmp)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                RenderError::Encoder(format!(
                    "cannot start ffmpeg ({e}); install it with `make setup` (Debian package ffmpeg)"
                ))
            })?;
        let stdin = child.stdin.take();
        Ok(VideoEncoder {
            child,
            stdin,
            tmp,
            path: path.to_path_buf(),
            frame_bytes: width as usize * height as usize * 3,
            frames: 0,
        })
    }

    pub fn push(&mut self, rgb: &[u8]) -> Result<(), RenderError> {
        assert_eq!(rgb.len(), self.frame_bytes, "frame size");
        let stdin = self.stdin.as_mut().expect("open until finish");
        if let Err(e) = stdin.write_all(rgb) {
            return Err(RenderError::Encoder(format!(
                "ffmpeg stopped taking frames ({e}): {}",
                self.stderr_now()
            )));
        }
        self.frames += 1;
        Ok(())
    }

    fn stderr_now(&mut self) -> String {
        drop(self.stdin.take());
        match self.child.wait_with_output_ref() {
            Some(text) => text,
            None => "no message".into(),
        }
    }

    /// Closes the stream, waits for ffmpeg, and moves the video into place; returns the number
    /// of frames written.
    pub fn finish(mut self) -> Result<usize, RenderError> {
        drop(self.stdin.take());
        let status = self
            .child
            .wait()
            .map_err(|e| RenderError::Encoder(format!("waiting for ffmpeg: {e}")))?;
        if !status.success() {
            let msg = self.child.wait_with_output_ref().unwrap_or_default();
            return Err(RenderError::Encoder(format!(
                "ffmpeg failed ({status}): {msg}"
            )));
        }
        std::fs::rename(&self.tmp, &self.path).map_err(|source| RenderError::Io {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.frames)
    }
}

trait StderrText {
    fn wait_with_output_ref(&mut self) -> Option<String>;
}

impl StderrText for Child {
    /// What the child wrote to stderr (after it exited or closed it).
    fn wait_with_output_ref(&mut self) -> Option<String> {
        use std::io::Read;
        let mut s = String::new();
        self.stderr.as_mut()?.read_to_string(&mut s).ok()?;
        let _ = self.wait();
        Some(s.trim().to_string())
    }
}

impl Drop for VideoEncoder {
    fn drop(&mut self) {
        if self.stdin.is_some() {
            // Not finished: stop ffmpeg and leave nothing behind.
            drop(self.stdin.take());
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        let _ = std::fs::remove_file(&self.tmp);
    }
}

/// Writes an RGB frame as a PNG (the poster image), atomically.
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), RenderError> {
    let img = image::RgbImage::from_raw(width, height, rgb.to_vec()).ok_or_else(|| {
        RenderError::Encoder(format!(
            "a {width}x{height} RGB frame needs {} bytes, got {}",
            width as usize * height as usize * 3,
            rgb.len()
        ))
    })?;
    write_image(path, &img)
}

/// Writes `img` as a PNG at `path`, atomically (a temporary file beside it, renamed once whole).
pub fn write_image(path: &Path, img: &image::RgbImage) -> Result<(), RenderError> {
    let io = |source| RenderError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("png.partial");
    let write = || -> std::io::Result<()> {
        let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
        img.write_to(&mut w, image::ImageFormat::Png)
            .map_err(std::io::Error::other)?;
        std::io::Write::flush(&mut w)?;
        Ok(())
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    std::fs::rename(&tmp, path).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_time_rates() {
        assert_eq!(Fps::for_dt(0.05), Fps { num: 20, den: 1 });
        assert_eq!(Fps::for_dt(0.003 * 5.0), Fps { num: 200, den: 3 });
        assert_eq!(Fps::for_dt(0.02), Fps { num: 50, den: 1 });
    }
}
