//! The Python module `trackbus`: the Rust reader ([`trackbus_client`]) for
//! Python renderers and experiment scripts (PsychoPy, Vizard-style loops).
//!
//! Everything a frame needs is one call that reads shared memory
//! (`Target.latest()`); the calls that block (`Bus.target` with a timeout,
//! `Target.wait_for_update`) release the GIL while they wait, so other
//! Python threads keep running.
//!
//! iceoryx2 ports are bound to the thread that made them, so `Bus`,
//! `Target` and `FrameReporter` are usable only from the thread that created
//! them (PyO3 raises if another thread tries); `Reading`, `Predicted` and
//! `Eyes` are plain values that any thread may keep and read.

use std::time::Duration;

use nalgebra::{Isometry3, Point3};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyTuple;
use trackbus_client::PoseReading;
use trackbus_schema::{BUS_ENV, Contributors, DEFAULT_BUS, Pose, PoseHeader, now_nanos};

mod errors;
mod frames;
mod predict;
mod thread;

use errors::{Timeout, to_py};
use predict::Predicted;
use thread::OnThread;

/// The longest wait: "forever" (`float("inf")`) in practice, and far from
/// any overflow of a monotonic deadline in nanoseconds.
const FOREVER_S: f64 = 1e9;

/// Seconds (float, as Python code gives them) to a `Duration`; refuses
/// negative and NaN values instead of panicking, and takes infinity (or
/// anything longer than ~31 years) as waiting for ever.
fn seconds(what: &str, s: f64) -> PyResult<Duration> {
    if s >= 0.0 {
        Ok(Duration::from_secs_f64(s.min(FOREVER_S)))
    } else {
        Err(PyValueError::new_err(format!(
            "{what} must be a number of seconds >= 0, got {s}"
        )))
    }
}

/// A bus-clock time in float seconds to nanoseconds.
fn bus_time_nanos(what: &str, t: f64) -> PyResult<u64> {
    if t.is_finite() && t >= 0.0 && t < u64::MAX as f64 / 1e9 {
        Ok((t * 1e9).round() as u64)
    } else {
        Err(PyValueError::new_err(format!(
            "{what} must be a bus-clock time in seconds (trackbus.now()), got {t}"
        )))
    }
}

/// Runs `f` with the GIL released. `f` touches objects that must stay on
/// this thread (iceoryx2 ports are neither `Send` nor `Sync`): `detach` runs
/// it right here, on the calling thread, and the caller holds the only
/// borrow of those objects for the whole call, so nothing else can touch
/// them meanwhile.
fn without_gil<T, F: FnOnce() -> T>(py: Python<'_>, f: F) -> T {
    struct OnThisThread<F>(F);
    // SAFETY: see above: the closure runs on the thread that built it, and
    // the `&mut`/`&` borrows it captures are held until it returns.
    unsafe impl<F> Send for OnThisThread<F> {}
    unsafe impl<F> Sync for OnThisThread<F> {}
    struct Out<T>(T);
    // SAFETY: the value is built and consumed on this same thread.
    unsafe impl<T> Send for Out<T> {}
    let job = OnThisThread(f);
    let out = py.detach(move || {
        let job = job;
        Out((job.0)())
    });
    out.0
}

/// The bus clock (CLOCK_MONOTONIC, the clock of every stamp) in seconds.
#[pyfunction]
fn now() -> f64 {
    now_nanos() as f64 / 1e9
}

/// The bus clock (CLOCK_MONOTONIC, the clock of every stamp) in nanoseconds.
#[pyfunction]
fn now_ns() -> u64 {
    now_nanos()
}

/// A connection to one bus.
#[derive(Debug)]
#[pyclass(module = "trackbus", frozen)]
pub struct Bus {
    inner: OnThread<trackbus_client::Bus>,
    name: String,
}

#[pymethods]
impl Bus {
    /// Joins bus `name`; `None` means `TRACKBUS_BUS` or the default bus.
    #[new]
    #[pyo3(signature = (name = None, *, node_name = "python"))]
    fn new(py: Python<'_>, name: Option<String>, node_name: &str) -> PyResult<Self> {
        let name = name
            .unwrap_or_else(|| std::env::var(BUS_ENV).unwrap_or_else(|_| DEFAULT_BUS.to_owned()));
        let inner =
            without_gil(py, || trackbus_client::Bus::open_as(&name, node_name)).map_err(to_py)?;
        Ok(Self {
            name: inner.name().to_string(),
            inner: OnThread::new(inner, "Bus"),
        })
    }

    /// The bus name.
    #[getter]
    fn name(&self) -> &str {
        &self.name
    }

    /// Names of the targets published on the bus now.
    fn targets(&self) -> PyResult<Vec<String>> {
        Ok(self.inner.get()?.targets())
    }

    /// Opens the latest pose of `target`, waiting up to `timeout` seconds
    /// for it to appear (0: look once).
    #[pyo3(signature = (target, timeout = 2.0))]
    fn target(slf: Bound<'_, Self>, target: &str, timeout: f64) -> PyResult<Target> {
        let py = slf.py();
        let timeout = seconds("timeout", timeout)?;
        let inner = {
            let bus = slf.get().inner.get()?;
            without_gil(py, || bus.wait_for_target(target, timeout)).map_err(to_py)?
        };
        Ok(Target {
            inner: OnThread::new(inner, "Target"),
            name: target.to_owned(),
            _bus: slf.unbind(),
        })
    }

    /// A frame reporter for renderer `renderer` (shown by `trackbus latency`).
    fn frame_reporter(slf: Bound<'_, Self>, renderer: &str) -> PyResult<frames::FrameReporter> {
        let inner = slf
            .get()
            .inner
            .get()?
            .frame_reporter(renderer)
            .map_err(to_py)?;
        Ok(frames::FrameReporter::new(inner, renderer, slf.unbind()))
    }

    fn __repr__(&self) -> String {
        format!("trackbus.Bus({:?})", self.name)
    }
}

/// The latest pose of one target.
#[derive(Debug)]
#[pyclass(module = "trackbus")]
pub struct Target {
    // Declared before `_bus`: the reader's ports go before the node.
    inner: OnThread<trackbus_client::LatestPose>,
    name: String,
    _bus: Py<Bus>,
}

#[pymethods]
impl Target {
    /// The target name.
    #[getter]
    fn name(&self) -> &str {
        &self.name
    }

    /// The newest pose, read from shared memory (no system call); `None`
    /// until the first pose arrives.
    fn latest(&mut self) -> PyResult<Option<Reading>> {
        Ok(self.inner.get_mut()?.latest().map(|r| Reading { r }))
    }

    /// Blocks (GIL released) until a pose newer than the one the previous
    /// call returned arrives; raises `Timeout` after `timeout` seconds.
    #[pyo3(signature = (timeout = 1.0))]
    fn wait_for_update(&mut self, py: Python<'_>, timeout: f64) -> PyResult<Reading> {
        let d = seconds("timeout", timeout)?;
        let inner = self.inner.get_mut()?;
        match without_gil(py, || inner.wait_for_update(d)).map_err(to_py)? {
            Some(r) => Ok(Reading { r }),
            None => Err(Timeout::new_err(format!(
                "no new pose of target {:?} within {timeout} s",
                self.name
            ))),
        }
    }

    /// Eye positions of the newest pose (see `Reading.eyes`); `None` when
    /// there is no pose yet or the target is not a pair of glasses.
    #[pyo3(signature = (ipd = None))]
    fn eyes(&mut self, ipd: Option<f64>) -> PyResult<Option<Eyes>> {
        match self.inner.get_mut()?.latest() {
            Some(r) => eyes_of(&r.isometry(), r.pose.interocular_m, ipd),
            None => Ok(None),
        }
    }

    /// The newest pose predicted at bus time `t` seconds (`trackbus.now()`
    /// clock), e.g. the frame's expected flip time; see `Reading.predict`.
    #[pyo3(signature = (t, max_horizon = None))]
    fn predict(&mut self, t: f64, max_horizon: Option<f64>) -> PyResult<Predicted> {
        let t = bus_time_nanos("t", t)?;
        predict::predict_latest(self.inner.get_mut()?.latest(), t, max_horizon)
    }

    /// Benchmark helper: nanoseconds that `n` calls of the Rust client's
    /// own `latest()` take on this target, timed inside Rust (the baseline
    /// the cost of `latest()` from Python is compared with).
    #[pyo3(signature = (n = 1))]
    fn _rust_latest_ns(&mut self, n: u32) -> PyResult<u64> {
        let inner = self.inner.get_mut()?;
        let t0 = now_nanos();
        for _ in 0..n {
            std::hint::black_box(inner.latest());
        }
        Ok(now_nanos().saturating_sub(t0))
    }

    fn __repr__(&self) -> String {
        format!("trackbus.Target({:?})", self.name)
    }
}

/// Eyes for a head pose: with `ipd` given (metres) that distance, else the
/// registration's; `None` when neither is there.
fn eyes_of(h: &Isometry3<f64>, registered: f32, ipd: Option<f64>) -> PyResult<Option<Eyes>> {
    let d = match ipd {
        Some(d) if d.is_finite() && d > 0.0 && d < 1.0 => d,
        Some(d) => {
            return Err(PyValueError::new_err(format!(
                "ipd must be an interocular distance in metres (0 < ipd < 1), got {d}"
            )));
        }
        None if registered > 0.0 => f64::from(registered),
        None => return Ok(None),
    };
    let e = trackbus_client::eyes(h, d);
    Ok(Some(Eyes {
        left: point(&e.left),
        right: point(&e.right),
        ipd: d,
    }))
}

fn point(p: &Point3<f64>) -> (f64, f64, f64) {
    (p.x, p.y, p.z)
}

fn triple(v: [f64; 3]) -> (f64, f64, f64) {
    (v[0], v[1], v[2])
}

fn contributor_names(bits: u32) -> Vec<&'static str> {
    const NAMES: [(u32, &str); 7] = [
        (Contributors::TRACKER_6DOF, "6dof"),
        (Contributors::POSITION, "position"),
        (Contributors::ORIENTATION, "orientation"),
        (Contributors::OPTICAL, "optical"),
        (Contributors::INERTIAL, "inertial"),
        (Contributors::MAGNETIC, "magnetic"),
        (Contributors::LIGHTHOUSE, "lighthouse"),
    ];
    NAMES
        .iter()
        .filter(|(bit, _)| bits & bit != 0)
        .map(|(_, n)| *n)
        .collect()
}

/// The 4×4 matrix display ← target, row-major, as nested tuples.
fn matrix<'py>(py: Python<'py>, iso: &Isometry3<f64>) -> PyResult<Bound<'py, PyTuple>> {
    let m = iso.to_homogeneous();
    let rows: Vec<Bound<'py, PyTuple>> = (0..4)
        .map(|r| PyTuple::new(py, (0..4).map(|c| m[(r, c)])))
        .collect::<PyResult<_>>()?;
    PyTuple::new(py, rows)
}

/// Getters shared by `Reading` and `Predicted`: both are a pose with its
/// stamps (`self.pose()`, `self.header()`).
macro_rules! pose_class {
    ($ty:ident, { $($extra:tt)* }) => {
        #[::pyo3::pymethods]
        impl $ty {
            /// The target name.
            #[getter]
            fn target(&self) -> String {
                self.pose().target.to_string()
            }
            /// Position in the display frame (x right, y up, z out of the
            /// screen), metres.
            #[getter]
            fn position(&self) -> (f64, f64, f64) {
                $crate::triple(self.pose().pos_m)
            }
            /// Orientation display ← target as a unit quaternion `(w, x, y, z)`.
            #[getter]
            fn quaternion(&self) -> (f64, f64, f64, f64) {
                let q = self.pose().wxyz;
                (q[0], q[1], q[2], q[3])
            }
            /// Linear velocity in the display frame, m/s.
            #[getter]
            fn linear_velocity(&self) -> (f64, f64, f64) {
                $crate::triple(self.pose().lin_vel_m_s)
            }
            /// Angular velocity in the display frame, rad/s.
            #[getter]
            fn angular_velocity(&self) -> (f64, f64, f64) {
                $crate::triple(self.pose().ang_vel_rad_s)
            }
            /// Which kinds of measurement contributed ("6dof", "optical",
            /// "inertial", ...).
            #[getter]
            fn contributors(&self) -> Vec<&'static str> {
                $crate::contributor_names(self.pose().contributors)
            }
            /// The same as bit flags (trackbus_schema::Contributors).
            #[getter]
            fn contributor_bits(&self) -> u32 {
                self.pose().contributors
            }
            /// Quality in 0..=1 (1: fresh from a healthy source).
            #[getter]
            fn quality(&self) -> f32 {
                self.pose().quality
            }
            /// Interocular distance from the registration, metres (0: not
            /// glasses).
            #[getter]
            fn interocular(&self) -> f32 {
                self.pose().interocular_m
            }
            /// Per-target sequence number within one fusion session.
            #[getter]
            fn seq(&self) -> u64 {
                self.header().seq
            }
            /// Changes every time the fusion service starts.
            #[getter]
            fn fusion_session(&self) -> u64 {
                self.header().fusion_session
            }
            /// Physical measurement time of the newest source sample, bus
            /// clock, ns.
            #[getter]
            fn t_sample_ns(&self) -> u64 {
                self.header().t_sample_nanos
            }
            /// `t_sample_ns` in seconds (the `trackbus.now()` clock).
            #[getter]
            fn t_sample(&self) -> f64 {
                self.header().t_sample_nanos as f64 / 1e9
            }
            /// When the sample's bytes arrived at the driver, ns.
            #[getter]
            fn t_driver_read_ns(&self) -> u64 {
                self.header().t_read_nanos
            }
            /// When the driver published the sample, ns.
            #[getter]
            fn t_publish_ns(&self) -> u64 {
                self.header().t_publish_nanos
            }
            /// When the fusion service took the sample off the bus, ns.
            #[getter]
            fn t_fusion_in_ns(&self) -> u64 {
                self.header().t_fusion_in_nanos
            }
            /// When the fusion service published this pose, ns.
            #[getter]
            fn t_fusion_out_ns(&self) -> u64 {
                self.header().t_fusion_out_nanos
            }
            /// Every stamp by name, ns (bus clock).
            #[getter]
            fn stamps(&self) -> Vec<(&'static str, u64)> {
                let h = self.header();
                let mut v = vec![
                    ("sample", h.t_sample_nanos),
                    ("driver_read", h.t_read_nanos),
                    ("publish", h.t_publish_nanos),
                    ("fusion_in", h.t_fusion_in_nanos),
                    ("fusion_out", h.t_fusion_out_nanos),
                ];
                // A pose that came over the network: the hop is a stage.
                if h.is_bridged() {
                    v.push(("bridge_out", h.t_bridge_out_nanos));
                    v.push(("bridge_in", h.t_bridge_in_nanos));
                }
                v
            }
            /// True when the pose came over the network through a bridge
            /// (its stamps converted from the origin host's clock).
            #[getter]
            fn bridged(&self) -> bool {
                self.header().is_bridged()
            }
            /// The pose as a 4×4 matrix display ← target, row-major (nested
            /// tuples; `numpy.array(m)` gives the array).
            fn matrix<'py>(&self, py: ::pyo3::Python<'py>) -> ::pyo3::PyResult<::pyo3::Bound<'py, ::pyo3::types::PyTuple>> {
                $crate::matrix(py, &self.pose().isometry())
            }
            /// Eye positions in display coordinates, `H·(∓d/2, 0, 0)`, with
            /// `d = ipd` (metres) or, without it, the registration's
            /// interocular distance; `None` when neither is known.
            #[pyo3(signature = (ipd = None))]
            fn eyes(&self, ipd: Option<f64>) -> ::pyo3::PyResult<Option<$crate::Eyes>> {
                $crate::eyes_of(&self.pose().isometry(), self.pose().interocular_m, ipd)
            }
            $($extra)*
        }
    };
}
pub(crate) use pose_class;

/// A pose as a reader got it: a value, cheap to keep.
#[derive(Debug)]
#[pyclass(module = "trackbus", frozen)]
pub struct Reading {
    pub(crate) r: PoseReading,
}

impl Reading {
    fn pose(&self) -> &Pose {
        &self.r.pose
    }
    fn header(&self) -> &PoseHeader {
        &self.r.header
    }
}

pose_class!(Reading, {
    /// The state as a reader should treat it: "ok", "predicted", "stale",
    /// "lost" or "none" (turns "stale" once older than the fusion service
    /// said, even when no stale pose came).
    #[getter]
    fn state(&self) -> &'static str {
        self.r.state().as_str()
    }
    /// Seconds since the physical measurement, at the moment of reading.
    #[getter]
    fn age(&self) -> f64 {
        self.r.age().as_secs_f64()
    }
    /// `age` in nanoseconds.
    #[getter]
    fn age_ns(&self) -> u64 {
        self.r
            .t_read_nanos
            .saturating_sub(self.r.header.t_sample_nanos)
    }
    /// When this reader read the pose, bus clock, ns.
    #[getter]
    fn t_read_ns(&self) -> u64 {
        self.r.t_read_nanos
    }
    /// The pose predicted at bus time `t` seconds (`trackbus.now()` clock),
    /// typically the frame's expected flip time: constant linear and angular
    /// velocity from the sample time. Raises `BeyondHorizon` when `t` is
    /// more than `max_horizon` seconds (default `DEFAULT_MAX_HORIZON`) from
    /// the sample, `NotFresh` for a stale or lost pose.
    #[pyo3(signature = (t, max_horizon = None))]
    fn predict(&self, t: f64, max_horizon: Option<f64>) -> PyResult<Predicted> {
        let t = bus_time_nanos("t", t)?;
        predict::predict(&self.r, t, max_horizon)
    }
    /// `predict` with `t_ns` in nanoseconds.
    #[pyo3(signature = (t_ns, max_horizon = None))]
    fn predict_ns(&self, t_ns: u64, max_horizon: Option<f64>) -> PyResult<Predicted> {
        predict::predict(&self.r, t_ns, max_horizon)
    }
    fn __repr__(&self) -> String {
        let p = self.r.pose.pos_m;
        let q = self.r.pose.wxyz;
        format!(
            "trackbus.Reading(target={:?}, state={:?}, position=({:.4}, {:.4}, {:.4}), quaternion=({:.4}, {:.4}, {:.4}, {:.4}), age={:.6}, seq={})",
            self.r.pose.target.to_string(),
            self.r.state().as_str(),
            p[0],
            p[1],
            p[2],
            q[0],
            q[1],
            q[2],
            q[3],
            self.r.age().as_secs_f64(),
            self.r.header.seq,
        )
    }
});

/// Left and right eye positions in display coordinates, metres.
#[derive(Debug)]
#[pyclass(module = "trackbus", frozen, get_all)]
pub struct Eyes {
    /// Left eye `(x, y, z)`.
    left: (f64, f64, f64),
    /// Right eye `(x, y, z)`.
    right: (f64, f64, f64),
    /// The interocular distance used, metres.
    ipd: f64,
}

#[pymethods]
impl Eyes {
    fn __repr__(&self) -> String {
        format!(
            "trackbus.Eyes(left={:?}, right={:?}, ipd={})",
            self.left, self.right, self.ipd
        )
    }
}

/// Read trackbus 6-DOF poses from shared memory.
#[pymodule]
#[pyo3(name = "trackbus")]
fn trackbus_py(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(now, m)?)?;
    m.add_function(wrap_pyfunction!(now_ns, m)?)?;
    m.add_class::<Bus>()?;
    m.add_class::<Target>()?;
    m.add_class::<Reading>()?;
    m.add_class::<Predicted>()?;
    m.add_class::<Eyes>()?;
    m.add_class::<frames::FrameReporter>()?;
    errors::add(m)?;
    m.add(
        "DEFAULT_MAX_HORIZON",
        trackbus_client::DEFAULT_MAX_HORIZON.as_secs_f64(),
    )?;
    m.add("DEFAULT_BUS", DEFAULT_BUS)?;
    m.add("BUS_ENV", BUS_ENV)?;
    m.add("LAYOUT_VERSION", trackbus_schema::LAYOUT_VERSION)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
