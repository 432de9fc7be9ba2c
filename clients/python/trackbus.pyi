"""Read trackbus 6-DOF poses from shared memory.

A Python binding of the Rust reader (`trackbus_client`): the newest pose of a
target is one read of shared memory (no system call), never torn, with its
age, state and every stage's stamp; it can be predicted to the frame's
display time; frames can be reported for `trackbus latency`.

    import trackbus
    bus = trackbus.Bus()                      # TRACKBUS_BUS or "trackbus"
    head = bus.target("head", timeout=5.0)    # waits for the fusion service
    frames = bus.frame_reporter("psychopy")
    while True:
        t_flip = ...                          # when this frame will be shown
        r = head.latest()                     # late in the frame
        if r is not None:
            p = r.predict(t_flip)             # raises PredictionError if stale
            left, right = p.eyes().left, p.eyes().right
            ...draw, flip...
            frames.report(p, trackbus.now(), measured=True)

Times are seconds (float) or nanoseconds (int, the `_ns` names) of the bus
clock, CLOCK_MONOTONIC: the clock of `trackbus.now()`, `time.monotonic()`
and every stamp. Positions are metres in the display frame (right-handed:
x right, y up, z out of the screen, origin at the screen centre);
quaternions are `(w, x, y, z)`, Hamilton.

Threads: `Bus`, `Target` and `FrameReporter` belong to the thread that
created them (iceoryx2 ports are bound to their thread); using one from
another thread raises WrongThread. Create them in the thread that renders
(one released last on another thread is leaked, not closed, until the
process ends).
`Reading`, `Predicted` and `Eyes` are immutable values any thread may use.
Blocking calls (`Bus.target` with a timeout, `Target.wait_for_update`)
release the GIL while they wait.
"""

from typing import Final, Optional, Tuple, Union

Vec3 = Tuple[float, float, float]
Quat = Tuple[float, float, float, float]
Matrix4 = Tuple[
    Tuple[float, float, float, float],
    Tuple[float, float, float, float],
    Tuple[float, float, float, float],
    Tuple[float, float, float, float],
]

__version__: Final[str]
DEFAULT_MAX_HORIZON: Final[float]
"""The prediction horizon beyond which `predict` refuses, seconds (0.05)."""
DEFAULT_BUS: Final[str]
"""The bus joined when neither a name nor TRACKBUS_BUS is given."""
BUS_ENV: Final[str]
"""The environment variable naming the bus: "TRACKBUS_BUS"."""
LAYOUT_VERSION: Final[str]
"""The shared-memory layout version in every service name ("v1")."""

def now() -> float:
    """The bus clock (CLOCK_MONOTONIC) in seconds: the clock of every stamp,
    of `predict` and of `FrameReporter.report`. Same as `time.monotonic()`."""

def now_ns() -> int:
    """The bus clock (CLOCK_MONOTONIC) in nanoseconds."""

class TrackbusError(Exception):
    """Base class of every error trackbus raises. The message is the Rust
    error's, with its causes joined by ": "."""

class InvalidName(TrackbusError):
    """A bus, target or renderer name trackbus refuses (letters, digits, `_`
    and `-`, at most 32 characters)."""

class JoinError(TrackbusError):
    """The process cannot join the bus (all processes of a bus must run as
    one user)."""

class TargetNotFound(TrackbusError):
    """Nothing publishes the target on the bus, even after the timeout. The
    message names the targets that are published."""

class OpenError(TrackbusError):
    """A service exists but cannot be opened (another layout version), or has
    no room for another reader (raise [fusion] max_readers in lab.toml)."""

class WaitError(TrackbusError):
    """Waiting for an update failed."""

class Timeout(TrackbusError):
    """`Target.wait_for_update`: no new pose within the timeout."""

class WrongThread(TrackbusError):
    """A Bus, Target or FrameReporter used from another thread than the one
    that created it."""

class PredictionError(TrackbusError):
    """The reader refused to predict."""

class BeyondHorizon(PredictionError):
    """The time asked for is further from the pose's sample time than the
    maximum horizon."""

class NoPose(PredictionError):
    """There is no pose to predict from yet."""

class NotFresh(PredictionError):
    """The pose is stale or lost: extrapolating it would invent motion."""

class Bus:
    """A connection to one bus. Open targets and frame reporters from it; it
    stays alive as long as any of them does."""

    def __init__(self, name: Optional[str] = None, *, node_name: str = "python") -> None:
        """Joins bus `name`; `None` means the TRACKBUS_BUS environment
        variable, or "trackbus". `node_name` is what `trackbus status`
        shows. Raises InvalidName or JoinError."""

    @property
    def name(self) -> str:
        """The bus name."""

    def targets(self) -> list[str]:
        """Names of the targets published on the bus now, sorted."""

    def target(self, target: str, timeout: float = 2.0) -> "Target":
        """Opens the latest pose of `target`, waiting up to `timeout` seconds
        (GIL released) for the fusion service to publish it; 0 looks once.
        Raises TargetNotFound after the timeout, InvalidName, OpenError."""

    def frame_reporter(self, renderer: str) -> "FrameReporter":
        """A reporter of this renderer's frames on `<bus>/v1/frames/<renderer>`
        (a name like a target's). One per renderer; a renderer restarted
        under the same name continues the same queue."""

class Target:
    """The latest pose of one target."""

    @property
    def name(self) -> str:
        """The target name."""

    def latest(self) -> Optional["Reading"]:
        """The newest pose, read from shared memory (no system call, no lock,
        never torn), with its age at this moment; `None` until the first pose
        arrives. Keeps the last pose when nothing new came. Call it once per
        frame, as late as you can before drawing what depends on it."""

    def wait_for_update(self, timeout: float = 1.0) -> "Reading":
        """Blocks, with the GIL released, until a pose newer than the one
        the previous call returned arrives (the first call returns the current
        pose if there is one). Raises Timeout after `timeout` seconds;
        `float("inf")` waits for ever."""

    def eyes(self, ipd: Optional[float] = None) -> Optional["Eyes"]:
        """`latest().eyes(ipd)`; `None` without a pose."""

    def predict(self, t: float, max_horizon: Optional[float] = None) -> "Predicted":
        """`latest().predict(t, max_horizon)`; raises NoPose without a pose."""

    def _rust_latest_ns(self, n: int = 1) -> int:
        """Benchmark helper: nanoseconds `n` calls of the Rust client's own
        `latest()` take on this target, timed inside Rust."""

class Eyes:
    """Left and right eye positions in display coordinates, metres."""

    @property
    def left(self) -> Vec3:
        """Left eye."""
    @property
    def right(self) -> Vec3:
        """Right eye."""
    @property
    def ipd(self) -> float:
        """The interocular distance used, metres."""

class _Pose:
    """What `Reading` and `Predicted` share (not a class of the module)."""

    @property
    def target(self) -> str:
        """The target name."""
    @property
    def position(self) -> Vec3:
        """Position in the display frame, metres."""
    @property
    def quaternion(self) -> Quat:
        """Orientation display <- target, unit quaternion `(w, x, y, z)`."""
    @property
    def linear_velocity(self) -> Vec3:
        """Linear velocity in the display frame, m/s (the fusion service's
        estimate)."""
    @property
    def angular_velocity(self) -> Vec3:
        """Angular velocity in the display frame, rad/s."""
    @property
    def state(self) -> str:
        """"ok", "predicted", "stale", "lost" or "none"."""
    @property
    def contributors(self) -> list[str]:
        """Kinds of measurement that contributed: "6dof", "position",
        "orientation", "optical", "inertial", "magnetic", "lighthouse"."""
    @property
    def contributor_bits(self) -> int:
        """The same as bit flags (1 6dof, 2 position, 4 orientation, 8
        optical, 16 inertial, 32 magnetic, 64 lighthouse)."""
    @property
    def quality(self) -> float:
        """Quality in 0..1 (1: fresh from a healthy source)."""
    @property
    def interocular(self) -> float:
        """Interocular distance from the registration, metres; 0 for a target
        that is not a pair of glasses."""
    @property
    def seq(self) -> int:
        """Per-target sequence number within one fusion session."""
    @property
    def fusion_session(self) -> int:
        """Changes every time the fusion service starts."""
    @property
    def t_sample(self) -> float:
        """Physical measurement time of the newest source sample, seconds."""
    @property
    def t_sample_ns(self) -> int:
        """`t_sample` in nanoseconds."""
    @property
    def t_driver_read_ns(self) -> int:
        """When the sample's bytes arrived at the driver, ns."""
    @property
    def t_publish_ns(self) -> int:
        """When the driver published the sample, ns."""
    @property
    def t_fusion_in_ns(self) -> int:
        """When the fusion service took the sample off the bus, ns."""
    @property
    def t_fusion_out_ns(self) -> int:
        """When the fusion service published the pose, ns."""
    @property
    def stamps(self) -> list[Tuple[str, int]]:
        """Every stamp by stage, in order: sample, driver_read, publish,
        fusion_in, fusion_out, and for a pose that came over the network
        bridge_out, bridge_in (ns; `dict(r.stamps)` for a dict)."""
    @property
    def bridged(self) -> bool:
        """True when the pose came over the network through `trackbus
        bridge` (its stamps converted from the origin host's clock)."""
    def matrix(self) -> Matrix4:
        """The pose as a 4x4 matrix display <- target, row-major (OpenGL
        wants the transpose, column-major)."""
    def eyes(self, ipd: Optional[float] = None) -> Optional[Eyes]:
        """Eye positions `H·(∓d/2, 0, 0)` for interocular distance `d = ipd`
        metres or, without it, the registration's; `None` when neither is
        known (a target that is not glasses and no ipd). Raises ValueError
        for an ipd outside (0, 1) m."""

class Reading(_Pose):
    """A pose as a reader got it: an immutable value."""

    @property
    def state(self) -> str:
        """The state as a reader should treat it: the fusion service's,
        turned "stale" once the pose is older than the fusion service said
        it may be (even when no stale pose arrives, e.g. fusion is gone) and
        "lost" a second later."""
    @property
    def age(self) -> float:
        """Seconds from the physical measurement to this read."""
    @property
    def age_ns(self) -> int:
        """`age` in nanoseconds."""
    @property
    def t_read_ns(self) -> int:
        """When this reader read the pose, ns."""
    def predict(self, t: float, max_horizon: Optional[float] = None) -> "Predicted":
        """The pose predicted at bus time `t` seconds (typically the frame's
        expected display time), with constant linear and angular velocity
        from `t_sample`. Raises BeyondHorizon when `|t - t_sample|` exceeds
        `max_horizon` seconds (default DEFAULT_MAX_HORIZON), NotFresh for a
        stale or lost pose."""
    def predict_ns(self, t_ns: int, max_horizon: Optional[float] = None) -> "Predicted":
        """`predict` with the time in nanoseconds."""

class Predicted(_Pose):
    """A pose predicted at a time: an immutable value, state "predicted"; its
    stamps and sequence numbers are those of the reading it came from."""

    @property
    def horizon(self) -> float:
        """How far it was extrapolated, `t - t_sample`, seconds."""
    @property
    def horizon_ns(self) -> int:
        """`horizon` in nanoseconds."""
    @property
    def t(self) -> float:
        """The time it is predicted at, seconds."""
    @property
    def t_ns(self) -> int:
        """`t` in nanoseconds."""

class FrameReporter:
    """Reports, per frame, which pose a renderer used and when the frame
    reached (or is expected to reach) the display, for `trackbus latency`.
    Wait-free and without a system call."""

    @property
    def renderer(self) -> str:
        """The renderer name."""
    def report(
        self, pose: Union[Reading, Predicted], t_photon: float, measured: bool = False
    ) -> None:
        """Says this frame used `pose` and is expected on the display at bus
        time `t_photon` seconds (`measured=False`) or was put on it then
        (`measured=True`, e.g. `trackbus.now()` right after a blocking flip).
        Raises TypeError for anything else than a Reading or Predicted."""
    def report_ns(
        self, pose: Union[Reading, Predicted], t_photon_ns: int, measured: bool = False
    ) -> None:
        """`report` with the time in nanoseconds."""
