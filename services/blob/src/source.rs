//! Where frames come from: the simulated camera and image sequences here,
//! the V4L2 camera in [`crate::v4l2`]. Every source fills the driver's one
//! frame buffer and says when the frame was taken.

use std::path::{Path, PathBuf};

use trackbus_schema::now_nanos;
use trackbus_support::lab::blob::{BlobSimOptions, FilesOptions};
use trackbus_support::motion::TimeBase;
use trackbus_support::{Pacer, Shutdown};

use crate::frame::GrayFrame;
use crate::image::{self, ImageError};
use crate::sim::{SimCamera, SimTruth};

/// One frame's stamps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Captured {
    /// When the frame was exposed (the sample time).
    pub t_sample_nanos: u64,
    /// When it reached the driver.
    pub t_read_nanos: u64,
    /// The device's own clock for the frame, ns (0 if none).
    pub t_device_nanos: u64,
    /// The simulated camera's ground truth.
    pub truth: Option<SimTruth>,
}

/// Why a source gives no frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// An image of the sequence cannot be used (the source goes on with the
    /// next one).
    #[error("skipping a frame")]
    BadFrame(#[source] ImageError),
    /// No frame can be read at all.
    #[error("{0}")]
    Fatal(String),
    /// The camera failed (it is reopened).
    #[error("camera error: {0}")]
    Device(String),
}

/// A frame source.
pub trait FrameSource {
    /// Waits for the next frame and writes it into `frame`; `Ok(None)` at
    /// the end of a sequence or when `shutdown` is triggered.
    fn next(
        &mut self,
        frame: &mut GrayFrame,
        shutdown: &Shutdown,
    ) -> Result<Option<Captured>, SourceError>;

    /// Nominal frame period, ns (0 when unknown).
    fn period_nanos(&self) -> u64;

    /// One line describing the source, for the log.
    fn describe(&self) -> String;
}

/// The simulated camera, paced at its frame rate.
#[derive(Debug)]
pub struct SimSource {
    camera: SimCamera,
    pacer: Pacer,
    options: BlobSimOptions,
    start_nanos: u64,
    latency_nanos: u64,
}

impl SimSource {
    /// The simulated camera at `rate_hz`.
    pub fn new(camera: SimCamera, options: &BlobSimOptions, rate_hz: f64) -> Self {
        Self {
            camera,
            pacer: Pacer::new(rate_hz),
            options: options.clone(),
            start_nanos: now_nanos(),
            latency_nanos: (options.latency_ms * 1e6) as u64,
        }
    }

    /// Motion time of a frame exposed at `t_nanos`.
    pub fn motion_time_s(&self, t_nanos: u64) -> f64 {
        self.options
            .time_base
            .motion_time_s(t_nanos, self.start_nanos, self.options.epoch_s)
    }
}

impl FrameSource for SimSource {
    fn next(
        &mut self,
        frame: &mut GrayFrame,
        shutdown: &Shutdown,
    ) -> Result<Option<Captured>, SourceError> {
        if !self.pacer.wait(shutdown) {
            return Ok(None);
        }
        let t_read = now_nanos();
        let t_sample = match self.options.time_base {
            TimeBase::Start => t_read
                .saturating_sub(self.latency_nanos)
                .max(self.start_nanos),
            TimeBase::Monotonic => t_read.saturating_sub(self.latency_nanos),
        };
        let truth = self.camera.render(self.motion_time_s(t_sample), frame);
        Ok(Some(Captured {
            t_sample_nanos: t_sample,
            t_read_nanos: t_read,
            t_device_nanos: 0,
            truth: Some(truth),
        }))
    }

    fn period_nanos(&self) -> u64 {
        self.pacer.period_nanos()
    }

    fn describe(&self) -> String {
        let (w, h) = self.camera.size();
        format!(
            "simulated camera {w}×{h}, f = {}/{} px, {} LEDs, time base {}",
            self.options.fx_px,
            self.options.fy_px,
            self.options.leds_m.len(),
            self.options.time_base.as_str()
        )
    }
}

/// An image sequence on disk, paced at a frame rate. Frames are stamped
/// when they are delivered.
#[derive(Debug)]
pub struct FilesSource {
    files: Vec<PathBuf>,
    next: usize,
    repeat: bool,
    pacer: Pacer,
    size: Option<(u32, u32)>,
    bad_in_a_row: usize,
    /// Files that could not be used.
    pub bad_files: u64,
}

/// The image files of `path`: the `.pgm`/`.png` files of a directory in
/// name order, or the one file.
pub fn list_images(path: &Path) -> Result<Vec<PathBuf>, SourceError> {
    let meta = std::fs::metadata(path)
        .map_err(|e| SourceError::Fatal(format!("cannot read {}: {e}", path.display())))?;
    if meta.is_file() {
        return Ok(vec![path.to_owned()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| SourceError::Fatal(format!("cannot list {}: {e}", path.display())))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| e.eq_ignore_ascii_case("pgm") || e.eq_ignore_ascii_case("png"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(SourceError::Fatal(format!(
            "{} holds no .pgm or .png files",
            path.display()
        )));
    }
    Ok(files)
}

impl FilesSource {
    /// The sequence of `options` (paths relative to `base_dir`) at `rate_hz`.
    pub fn new(options: &FilesOptions, base_dir: &Path, rate_hz: f64) -> Result<Self, SourceError> {
        let path = if options.path.is_absolute() {
            options.path.clone()
        } else {
            base_dir.join(&options.path)
        };
        Ok(Self {
            files: list_images(&path)?,
            next: 0,
            repeat: options.repeat,
            pacer: Pacer::new(rate_hz),
            size: None,
            bad_in_a_row: 0,
            bad_files: 0,
        })
    }

    /// Frames in the sequence.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// True when the sequence is empty (never: `new` refuses that).
    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }
}

impl FrameSource for FilesSource {
    fn next(
        &mut self,
        frame: &mut GrayFrame,
        shutdown: &Shutdown,
    ) -> Result<Option<Captured>, SourceError> {
        if self.next >= self.files.len() {
            if !self.repeat {
                return Ok(None);
            }
            self.next = 0;
        }
        if self.bad_in_a_row >= self.files.len() {
            return Err(SourceError::Fatal(format!(
                "none of the {} image files can be used",
                self.files.len()
            )));
        }
        let path = self.files[self.next].clone();
        self.next += 1;
        if !self.pacer.wait(shutdown) {
            return Ok(None);
        }
        match image::read(&path, frame) {
            Ok(()) => {}
            Err(e) => {
                self.bad_files += 1;
                self.bad_in_a_row += 1;
                return Err(SourceError::BadFrame(e));
            }
        }
        let size = (frame.width(), frame.height());
        match self.size {
            None => self.size = Some(size),
            Some(s) if s != size => {
                self.bad_files += 1;
                self.bad_in_a_row += 1;
                return Err(SourceError::BadFrame(ImageError::In {
                    path,
                    source: Box::new(ImageError::Size {
                        width: u64::from(size.0),
                        height: u64::from(size.1),
                    }),
                }));
            }
            Some(_) => {}
        }
        self.bad_in_a_row = 0;
        let t = now_nanos();
        Ok(Some(Captured {
            t_sample_nanos: t,
            t_read_nanos: t,
            t_device_nanos: 0,
            truth: None,
        }))
    }

    fn period_nanos(&self) -> u64 {
        self.pacer.period_nanos()
    }

    fn describe(&self) -> String {
        format!(
            "{} image files from {}{}",
            self.files.len(),
            self.files
                .first()
                .and_then(|p| p.parent())
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            if self.repeat { ", looping" } else { "" }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::{encode_pgm, encode_png};

    struct Dir(PathBuf);
    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn dir(tag: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("blob-src-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }

    fn frame(v: u8) -> GrayFrame {
        let mut f = GrayFrame::new(16, 8);
        f.data_mut().fill(v);
        f
    }

    #[test]
    fn sequence_in_name_order_skips_bad_files_and_ends() {
        let d = dir("seq");
        std::fs::write(d.0.join("f_002.png"), encode_png(&frame(2)).unwrap()).unwrap();
        std::fs::write(d.0.join("f_001.pgm"), encode_pgm(&frame(1))).unwrap();
        std::fs::write(d.0.join("f_003.pgm"), b"P5 16 8 255\nshort").unwrap();
        std::fs::write(d.0.join("f_004.pgm"), encode_pgm(&GrayFrame::new(4, 4))).unwrap();
        std::fs::write(d.0.join("f_005.pgm"), encode_pgm(&frame(5))).unwrap();
        std::fs::write(d.0.join("notes.txt"), b"not a frame").unwrap();
        let o = FilesOptions {
            path: d.0.clone(),
            repeat: false,
        };
        let mut s = FilesSource::new(&o, Path::new("/"), 1000.0).unwrap();
        assert_eq!(s.len(), 5);
        let stop = Shutdown::manual();
        let mut f = GrayFrame::default();
        let mut got = Vec::new();
        let mut errors = Vec::new();
        loop {
            match s.next(&mut f, &stop) {
                Ok(Some(_)) => got.push(f.data()[0]),
                Ok(None) => break,
                Err(e) => errors.push(format!("{e}: {}", std::error::Error::source(&e).unwrap())),
            }
        }
        assert_eq!(got, vec![1, 2, 5]);
        assert_eq!(s.bad_files, 2);
        assert!(errors[0].contains("f_003.pgm"), "{errors:?}");
        assert!(errors[1].contains("f_004.pgm"), "{errors:?}");
    }

    #[test]
    fn all_bad_is_fatal_and_looping_repeats() {
        let d = dir("bad");
        std::fs::write(d.0.join("a.png"), b"\x89PNG broken").unwrap();
        let o = FilesOptions {
            path: d.0.clone(),
            repeat: true,
        };
        let mut s = FilesSource::new(&o, Path::new("/"), 1000.0).unwrap();
        let stop = Shutdown::manual();
        let mut f = GrayFrame::default();
        assert!(matches!(
            s.next(&mut f, &stop),
            Err(SourceError::BadFrame(_))
        ));
        assert!(matches!(s.next(&mut f, &stop), Err(SourceError::Fatal(_))));

        let d2 = dir("loop");
        std::fs::write(d2.0.join("one.pgm"), encode_pgm(&frame(7))).unwrap();
        let o = FilesOptions {
            path: d2.0.join("one.pgm"),
            repeat: true,
        };
        let mut s = FilesSource::new(&o, Path::new("/"), 1000.0).unwrap();
        for _ in 0..3 {
            assert!(s.next(&mut f, &stop).unwrap().is_some());
        }
        let empty = dir("empty");
        let o = FilesOptions {
            path: empty.0.clone(),
            repeat: false,
        };
        let e = FilesSource::new(&o, Path::new("/"), 10.0).unwrap_err();
        assert!(e.to_string().contains("no .pgm or .png"), "{e}");
    }
}
