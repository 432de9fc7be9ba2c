//! A V4L2 camera through the kernel's interface directly (ioctl, mmap,
//! poll from `libc`): no C library, no bindgen. Why not a crate: `v4l`
//! needs `v4l2-sys-mit`, which runs bindgen (libclang) at build time, or
//! links libv4l; `linuxvideo` is pure Rust but its stream does not hand
//! out the buffer's kernel timestamp, and the sample time of a frame is
//! the point of this driver. See `docs/blob.md`.
//!
//! Everything but the device itself is a pure function tested without a
//! camera: the structure layouts ([`sys`]), format negotiation, decoding
//! and time stamps ([`negotiate`]).

pub mod negotiate;
pub mod sys;

use std::ffi::CString;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::ffi::OsStrExt;
use std::time::{Duration, Instant};

use trackbus_schema::now_nanos;
use trackbus_support::lab::blob::V4l2Options;
use trackbus_support::{Backoff, Shutdown};

use self::negotiate::{Choice, IntervalOffer, Offers, SizeOffer, StampSource, Want};
use self::sys::*;
use crate::frame::GrayFrame;
use crate::source::{Captured, FrameSource, SourceError};

const BUFFERS: u32 = 4;

/// An open, streaming camera.
#[derive(Debug)]
pub struct Camera {
    fd: OwnedFd,
    maps: Vec<(*mut libc::c_void, usize)>,
    choice: Choice,
    stride: usize,
    offset_nanos: i64,
    /// Card name, for the log.
    pub card: String,
    /// Frames whose kernel stamp could not be used.
    pub read_stamped: u64,
    /// Frames the kernel flagged as corrupt (skipped).
    pub corrupt: u64,
    last_stamp: Option<StampSource>,
}

struct Enumerate(RawFd);

impl Offers for Enumerate {
    fn formats(&mut self) -> Vec<u32> {
        let mut out = Vec::new();
        for index in 0..64 {
            let mut d: FmtDesc = zeroed();
            d.index = index;
            d.type_ = BUF_TYPE_VIDEO_CAPTURE;
            // SAFETY: a FmtDesc for VIDIOC_ENUM_FMT.
            if unsafe { ioctl(self.0, VIDIOC_ENUM_FMT, &mut d) }.is_err() {
                break;
            }
            out.push(d.pixelformat);
        }
        out
    }

    fn sizes(&mut self, fourcc: u32) -> Vec<SizeOffer> {
        let mut out = Vec::new();
        for index in 0..256 {
            let mut s: FrmSizeEnum = zeroed();
            s.index = index;
            s.pixel_format = fourcc;
            // SAFETY: a FrmSizeEnum for VIDIOC_ENUM_FRAMESIZES.
            if unsafe { ioctl(self.0, VIDIOC_ENUM_FRAMESIZES, &mut s) }.is_err() {
                break;
            }
            match s.type_ {
                FRMSIZE_TYPE_DISCRETE => out.push(SizeOffer::Discrete(s.u[0], s.u[1])),
                FRMSIZE_TYPE_CONTINUOUS | FRMSIZE_TYPE_STEPWISE => {
                    out.push(SizeOffer::Stepwise {
                        min_w: s.u[0],
                        max_w: s.u[1],
                        step_w: if s.type_ == FRMSIZE_TYPE_CONTINUOUS {
                            1
                        } else {
                            s.u[2]
                        },
                        min_h: s.u[3],
                        max_h: s.u[4],
                        step_h: if s.type_ == FRMSIZE_TYPE_CONTINUOUS {
                            1
                        } else {
                            s.u[5]
                        },
                    });
                    break;
                }
                _ => break,
            }
        }
        out
    }

    fn intervals(&mut self, fourcc: u32, width: u32, height: u32) -> Vec<IntervalOffer> {
        let mut out = Vec::new();
        for index in 0..256 {
            let mut s: FrmIvalEnum = zeroed();
            s.index = index;
            s.pixel_format = fourcc;
            s.width = width;
            s.height = height;
            // SAFETY: a FrmIvalEnum for VIDIOC_ENUM_FRAMEINTERVALS.
            if unsafe { ioctl(self.0, VIDIOC_ENUM_FRAMEINTERVALS, &mut s) }.is_err() {
                break;
            }
            let f = |x: Fract| (x.numerator, x.denominator);
            match s.type_ {
                FRMIVAL_TYPE_DISCRETE => out.push(IntervalOffer::Discrete(
                    s.u[0].numerator,
                    s.u[0].denominator,
                )),
                FRMIVAL_TYPE_CONTINUOUS | FRMIVAL_TYPE_STEPWISE => {
                    out.push(IntervalOffer::Stepwise {
                        min: f(s.u[0]),
                        max: f(s.u[1]),
                    });
                    break;
                }
                _ => break,
            }
        }
        out
    }
}

fn io(what: &str, e: std::io::Error) -> SourceError {
    SourceError::Device(format!("{what}: {e}"))
}

impl Camera {
    /// Opens the camera of `o`, negotiates the format for `fps`, sets the
    /// controls and starts streaming.
    pub fn open(o: &V4l2Options, fps: f64) -> Result<Self, SourceError> {
        let path = CString::new(o.device.as_os_str().as_bytes())
            .map_err(|_| SourceError::Fatal("the device path holds a NUL byte".into()))?;
        // SAFETY: a valid C string; the result is checked.
        let raw = unsafe {
            libc::open(
                path.as_ptr(),
                libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(io(
                &format!("cannot open {}", o.device.display()),
                std::io::Error::last_os_error(),
            ));
        }
        // SAFETY: a descriptor we just opened and now own.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let r = fd.as_raw_fd();
        let mut cap: Capability = zeroed();
        // SAFETY: a Capability for VIDIOC_QUERYCAP.
        unsafe { ioctl(r, VIDIOC_QUERYCAP, &mut cap) }
            .map_err(|e| io(&format!("{} is not a V4L2 device", o.device.display()), e))?;
        let caps = if cap.capabilities & CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        if caps & CAP_VIDEO_CAPTURE == 0 || caps & CAP_STREAMING == 0 {
            return Err(SourceError::Fatal(format!(
                "{} ({}) cannot capture video by streaming (capabilities {caps:#x}); a UVC camera has several /dev/video nodes, try the next one",
                o.device.display(),
                c_str(&cap.card)
            )));
        }
        let want = Want {
            width: o.width,
            height: o.height,
            fps,
            format: o.format,
        };
        let choice = negotiate::negotiate(&mut Enumerate(r), &want)
            .map_err(|e| SourceError::Fatal(e.to_string()))?;
        let mut fmt: Format = zeroed();
        fmt.type_ = BUF_TYPE_VIDEO_CAPTURE;
        fmt.fmt.pix.width = choice.width;
        fmt.fmt.pix.height = choice.height;
        fmt.fmt.pix.pixelformat = choice.fourcc;
        fmt.fmt.pix.field = FIELD_NONE;
        // SAFETY: a Format for VIDIOC_S_FMT.
        unsafe { ioctl(r, VIDIOC_S_FMT, &mut fmt) }.map_err(|e| io("cannot set the format", e))?;
        // SAFETY: the driver filled the pix member for a capture format.
        let pix = unsafe { fmt.fmt.pix };
        if pix.pixelformat != choice.fourcc {
            return Err(SourceError::Fatal(format!(
                "asked for {} but the camera set {}",
                fourcc_str(choice.fourcc),
                fourcc_str(pix.pixelformat)
            )));
        }
        let mut choice = Choice {
            width: pix.width,
            height: pix.height,
            ..choice
        };
        if let Some((n, d)) = choice.interval {
            let mut parm: StreamParm = zeroed();
            parm.type_ = BUF_TYPE_VIDEO_CAPTURE;
            parm.parm.capture.timeperframe = Fract {
                numerator: n,
                denominator: d,
            };
            // SAFETY: a StreamParm for VIDIOC_S_PARM; failure only means
            // the camera keeps its rate.
            if unsafe { ioctl(r, VIDIOC_S_PARM, &mut parm) }.is_ok() {
                // SAFETY: the driver filled the capture member.
                let tpf = unsafe { parm.parm.capture.timeperframe };
                choice.interval = Some((tpf.numerator, tpf.denominator));
            } else {
                tracing::warn!("the camera does not take a frame interval; it keeps its own rate");
            }
        }
        for c in &o.controls {
            let Some(id) = control_id(&c.name) else {
                return Err(SourceError::Fatal(format!(
                    "unknown camera control {:?}; use one of {} or a number",
                    c.name,
                    CONTROLS.map(|(n, _)| n).join(", ")
                )));
            };
            let mut ctl = Control { id, value: c.value };
            // SAFETY: a Control for VIDIOC_S_CTRL.
            if let Err(e) = unsafe { ioctl(r, VIDIOC_S_CTRL, &mut ctl) } {
                tracing::warn!(control = %c.name, value = c.value, "the camera refused the control: {e}");
            }
        }
        let mut cam = Self {
            fd,
            maps: Vec::new(),
            stride: pix.bytesperline as usize,
            choice,
            offset_nanos: (o.timestamp_offset_ms * 1e6) as i64,
            card: c_str(&cap.card),
            read_stamped: 0,
            corrupt: 0,
            last_stamp: None,
        };
        cam.start()?;
        Ok(cam)
    }

    fn start(&mut self) -> Result<(), SourceError> {
        let r = self.fd.as_raw_fd();
        let mut req = RequestBuffers {
            count: BUFFERS,
            type_: BUF_TYPE_VIDEO_CAPTURE,
            memory: MEMORY_MMAP,
            capabilities: 0,
            flags: 0,
            reserved: [0; 3],
        };
        // SAFETY: a RequestBuffers for VIDIOC_REQBUFS.
        unsafe { ioctl(r, VIDIOC_REQBUFS, &mut req) }
            .map_err(|e| io("cannot get capture buffers", e))?;
        if req.count == 0 {
            return Err(SourceError::Device(
                "the camera gave no capture buffers".into(),
            ));
        }
        for index in 0..req.count {
            let mut b: Buffer = zeroed();
            b.index = index;
            b.type_ = BUF_TYPE_VIDEO_CAPTURE;
            b.memory = MEMORY_MMAP;
            // SAFETY: a Buffer for VIDIOC_QUERYBUF.
            unsafe { ioctl(r, VIDIOC_QUERYBUF, &mut b) }
                .map_err(|e| io("cannot query a buffer", e))?;
            // SAFETY: mapping the buffer the driver described, read only.
            let p = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    b.length as usize,
                    libc::PROT_READ,
                    libc::MAP_SHARED,
                    r,
                    b.m as libc::off_t,
                )
            };
            if p == libc::MAP_FAILED {
                return Err(io("cannot map a buffer", std::io::Error::last_os_error()));
            }
            self.maps.push((p, b.length as usize));
            // SAFETY: a Buffer for VIDIOC_QBUF.
            unsafe { ioctl(r, VIDIOC_QBUF, &mut b) }.map_err(|e| io("cannot queue a buffer", e))?;
        }
        let mut t = BUF_TYPE_VIDEO_CAPTURE as i32;
        // SAFETY: an int for VIDIOC_STREAMON.
        unsafe { ioctl(r, VIDIOC_STREAMON, &mut t) }
            .map_err(|e| io("cannot start streaming", e))?;
        Ok(())
    }

    /// Format, size and interval in use.
    pub fn choice(&self) -> Choice {
        self.choice
    }

    /// Waits up to `timeout` for a frame (checking `shutdown` every 100 ms).
    pub fn next(
        &mut self,
        frame: &mut GrayFrame,
        shutdown: &Shutdown,
        timeout: Duration,
    ) -> Result<Option<Captured>, SourceError> {
        let r = self.fd.as_raw_fd();
        let deadline = Instant::now() + timeout;
        loop {
            if shutdown.requested() {
                return Ok(None);
            }
            let mut pfd = libc::pollfd {
                fd: r,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd.
            let n = unsafe { libc::poll(&mut pfd, 1, 100) };
            if n < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(io("poll", e));
            }
            if pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0 {
                return Err(SourceError::Device("the camera went away".into()));
            }
            if n == 0 {
                if Instant::now() > deadline {
                    return Err(SourceError::Device(format!(
                        "no frame for {} ms",
                        timeout.as_millis()
                    )));
                }
                continue;
            }
            let mut b: Buffer = zeroed();
            b.type_ = BUF_TYPE_VIDEO_CAPTURE;
            b.memory = MEMORY_MMAP;
            // SAFETY: a Buffer for VIDIOC_DQBUF.
            match unsafe { ioctl(r, VIDIOC_DQBUF, &mut b) } {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(e) => return Err(io("cannot take a frame", e)),
            }
            let t_read = now_nanos();
            let result = self.take(&b, frame, t_read);
            // SAFETY: giving the same buffer back with VIDIOC_QBUF.
            unsafe { ioctl(r, VIDIOC_QBUF, &mut b) }
                .map_err(|e| io("cannot requeue a buffer", e))?;
            match result {
                Some(c) => return Ok(Some(c)),
                None => continue,
            }
        }
    }

    fn take(&mut self, b: &Buffer, frame: &mut GrayFrame, t_read: u64) -> Option<Captured> {
        let Some(&(p, len)) = self.maps.get(b.index as usize) else {
            self.corrupt += 1;
            return None;
        };
        if b.flags & BUF_FLAG_ERROR != 0 {
            self.corrupt += 1;
            return None;
        }
        let used = (b.bytesused as usize).min(len);
        // SAFETY: the mapping is `len` bytes long and stays mapped while
        // the camera lives; the kernel does not write a dequeued buffer.
        let data = unsafe { std::slice::from_raw_parts(p as *const u8, used) };
        if let Err(e) = negotiate::decode(
            self.choice.fourcc,
            data,
            self.choice.width,
            self.choice.height,
            self.stride,
            frame,
        ) {
            tracing::debug!("frame skipped: {e}");
            self.corrupt += 1;
            return None;
        }
        let (t_sample, src) = negotiate::sample_time(
            b.flags,
            b.timestamp.tv_sec,
            b.timestamp.tv_usec,
            t_read,
            self.offset_nanos,
        );
        if src == StampSource::Read {
            self.read_stamped += 1;
        }
        if self.last_stamp != Some(src) {
            tracing::info!(stamps = ?src, "frame time stamps");
            self.last_stamp = Some(src);
        }
        Some(Captured {
            t_sample_nanos: t_sample,
            t_read_nanos: t_read,
            t_device_nanos: 0,
            truth: None,
        })
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        let mut t = BUF_TYPE_VIDEO_CAPTURE as i32;
        // SAFETY: an int for VIDIOC_STREAMOFF; errors are moot on close.
        let _ = unsafe { ioctl(self.fd.as_raw_fd(), VIDIOC_STREAMOFF, &mut t) };
        for (p, len) in self.maps.drain(..) {
            // SAFETY: unmapping what `start` mapped.
            unsafe {
                libc::munmap(p, len);
            }
        }
    }
}

/// The camera as a frame source: opened on first use, reopened with
/// backoff when it fails or is unplugged.
#[derive(Debug)]
pub struct V4l2Source {
    options: V4l2Options,
    fps: f64,
    camera: Option<Camera>,
    backoff: Backoff,
    /// Times the camera was (re)opened.
    pub opens: u64,
}

impl V4l2Source {
    /// The source for `options` at `fps`.
    pub fn new(options: &V4l2Options, fps: f64) -> Self {
        Self {
            options: options.clone(),
            fps,
            camera: None,
            backoff: Backoff::new(Duration::from_millis(200), Duration::from_secs(5)),
            opens: 0,
        }
    }
}

impl FrameSource for V4l2Source {
    fn next(
        &mut self,
        frame: &mut GrayFrame,
        shutdown: &Shutdown,
    ) -> Result<Option<Captured>, SourceError> {
        loop {
            if shutdown.requested() {
                return Ok(None);
            }
            if self.camera.is_none() {
                match Camera::open(&self.options, self.fps) {
                    Ok(c) => {
                        let ch = c.choice();
                        tracing::info!(
                            device = %self.options.device.display(),
                            card = %c.card,
                            format = %fourcc_str(ch.fourcc),
                            width = ch.width,
                            height = ch.height,
                            fps = ch.fps().map(|f| format!("{f:.1}")).unwrap_or_else(|| "?".into()),
                            "camera streaming"
                        );
                        self.opens += 1;
                        self.backoff.reset();
                        self.camera = Some(c);
                    }
                    // A wrong setting will not fix itself.
                    Err(e @ SourceError::Fatal(_)) => return Err(e),
                    Err(e) => {
                        let wait = self.backoff.next_wait();
                        tracing::warn!("{e}; trying again in {} ms", wait.as_millis());
                        if !shutdown.sleep(wait) {
                            return Ok(None);
                        }
                        continue;
                    }
                }
            }
            let timeout = Duration::from_millis(self.options.frame_timeout_ms);
            let Some(cam) = self.camera.as_mut() else {
                continue;
            };
            match cam.next(frame, shutdown, timeout) {
                Ok(c) => return Ok(c),
                Err(e) => {
                    tracing::warn!("{e}; reopening the camera");
                    self.camera = None;
                }
            }
        }
    }

    fn period_nanos(&self) -> u64 {
        self.camera
            .as_ref()
            .and_then(|c| c.choice().fps())
            .map(|f| (1e9 / f) as u64)
            .unwrap_or((1e9 / self.fps.max(1.0)) as u64)
    }

    fn describe(&self) -> String {
        format!(
            "V4L2 camera {} ({}×{} asked)",
            self.options.device.display(),
            self.options.width,
            self.options.height
        )
    }
}
