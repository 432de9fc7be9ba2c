// Trackbus.cs: read trackbus poses from C# (Unity, any .NET or Mono renderer)
// through the C ABI of clients/c (libtrackbus_c.so; trackbus_c.dll on
// Windows once built there). One file, no dependencies beyond the runtime.
//
// The structs below mirror clients/c/include/trackbus.h field for field
// (LayoutKind.Sequential, blittable: scalars only), so a read copies 264
// bytes and allocates nothing. The tests (clients/c/tests/csharp.rs) compile
// this file with Mono's mcs and compare Marshal.SizeOf and every field
// offset with the Rust library's.
//
// Threads: a Bus and every Target and FrameReporter opened from it belong
// to the thread that opened the Bus (Unity: the main thread). Calls from
// another thread throw TrackbusException with ErrorCode.WrongThread.
//
// Frames: poses are in the trackbus display frame (right-handed: x right,
// y up, z out of the screen towards the viewer, metres, origin at the
// screen centre). Unity's frame is left-handed (z into the screen): use
// DisplayToUnity, the one place that converts.

using System;
using System.Runtime.InteropServices;

namespace Trackbus
{
    /// <summary>What a call returned; mirrors <c>TrackbusError</c>.</summary>
    public enum ErrorCode : int
    {
        Ok = 0,
        InvalidArgument = 1,
        InvalidName = 2,
        Join = 3,
        TargetNotFound = 4,
        Open = 5,
        NoPose = 6,
        Timeout = 7,
        WrongThread = 8,
        Busy = 9,
        BeyondHorizon = 10,
        NotFresh = 11,
        NotGlasses = 12,
        Bus = 13,
        Panic = 14,
    }

    /// <summary>How far a pose can be trusted; mirrors <c>TrackbusPoseState</c>.</summary>
    public enum PoseState : uint
    {
        None = 0,
        Ok = 1,
        Predicted = 2,
        Stale = 3,
        Lost = 4,
    }

    /// <summary>
    /// A pose in the display frame, exactly <c>TrackbusPose</c> of trackbus.h:
    /// metres, radians, quaternion (w, x, y, z), stamps in nanoseconds of
    /// CLOCK_MONOTONIC (<see cref="Clock.NowNanos"/>).
    /// </summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct Pose
    {
        public double x_m, y_m, z_m;
        public double qw, qx, qy, qz;
        public double vx_m_s, vy_m_s, vz_m_s;
        public double wx_rad_s, wy_rad_s, wz_rad_s;
        public ulong age_nanos;
        public ulong stale_after_nanos;
        public ulong seq;
        public ulong fusion_session;
        public ulong t_sample_nanos;
        public ulong t_driver_read_nanos;
        public ulong t_publish_nanos;
        public ulong t_fusion_in_nanos;
        public ulong t_fusion_out_nanos;
        public ulong transit_nanos;
        public ulong t_read_nanos;
        public ulong t_pose_nanos;
        public long horizon_nanos;
        public ulong source_seq;
        public ulong source_session;
        public uint state;
        public uint contributors;
        public float quality;
        public float interocular_m;
        public uint source_count;
        public uint clock;
        /// <summary>Bridged poses only (else 0): when the origin host's bridge took it off its bus, this host's clock.</summary>
        public ulong t_bridge_out_nanos;
        /// <summary>Bridged poses only (else 0): when this host's bridge published it; the network hop is in - out.</summary>
        public ulong t_bridge_in_nanos;

        /// <summary>The pose came over the network through a bridge.</summary>
        public bool Bridged { get { return t_bridge_in_nanos != 0; } }

        /// <summary>The state as an enum.</summary>
        public PoseState State { get { return (PoseState)state; } }

        /// <summary>Fresh (measured) or predicted from a fresh pose: usable.</summary>
        public bool Usable { get { return State == PoseState.Ok || State == PoseState.Predicted; } }
    }

    /// <summary>Eye positions in the display frame, metres; mirrors <c>TrackbusEyes</c>.</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct Eyes
    {
        public double left_x_m, left_y_m, left_z_m;
        public double right_x_m, right_y_m, right_z_m;
    }

    /// <summary>A failed call, with the library's message for it.</summary>
    public class TrackbusException : Exception
    {
        public ErrorCode Code { get; private set; }

        public TrackbusException(ErrorCode code, string message) : base(message)
        {
            Code = code;
        }

        internal static void Check(ErrorCode code)
        {
            if (code != ErrorCode.Ok)
                throw new TrackbusException(code, Native.LastErrorMessage());
        }
    }

    /// <summary>The C functions, one to one (see trackbus.h for each).</summary>
    public static class Native
    {
        /// <summary>The library name: libtrackbus_c.so, trackbus_c.dll.</summary>
        public const string Library = "trackbus_c";

        /// <summary>The ABI this file was written for; see <see cref="trackbus_abi_version"/>.</summary>
        public const uint AbiVersion = 2;

        [DllImport(Library)] public static extern uint trackbus_abi_version();
        [DllImport(Library)] public static extern ulong trackbus_now_nanos();
        [DllImport(Library)] public static extern IntPtr trackbus_last_error_message();
        [DllImport(Library)] public static extern IntPtr trackbus_error_name(ErrorCode code);
        [DllImport(Library)] public static extern ErrorCode trackbus_bus_open(byte[] name, out IntPtr bus);
        [DllImport(Library)] public static extern ErrorCode trackbus_bus_close(IntPtr bus);
        [DllImport(Library)]
        public static extern ErrorCode trackbus_target_open(IntPtr bus, byte[] target, ulong timeoutNanos, out IntPtr handle);
        [DllImport(Library)] public static extern ErrorCode trackbus_target_close(IntPtr target);
        [DllImport(Library)] public static extern ErrorCode trackbus_latest(IntPtr target, out Pose pose);
        [DllImport(Library)]
        public static extern ErrorCode trackbus_wait_for_update(IntPtr target, ulong timeoutNanos, out Pose pose);
        [DllImport(Library)]
        public static extern ErrorCode trackbus_eyes(ref Pose pose, double interocularM, out Eyes eyes);
        [DllImport(Library)]
        public static extern ErrorCode trackbus_predict(IntPtr target, ulong tNanos, ulong maxHorizonNanos, out Pose pose);
        [DllImport(Library)]
        public static extern ErrorCode trackbus_frame_reporter_open(IntPtr bus, byte[] renderer, out IntPtr reporter);
        [DllImport(Library)]
        public static extern ErrorCode trackbus_frame_report(IntPtr reporter, IntPtr target, ulong tPhotonNanos,
            [MarshalAs(UnmanagedType.U1)] bool measured);
        [DllImport(Library)] public static extern ErrorCode trackbus_frame_reporter_close(IntPtr reporter);

        /// <summary>The calling thread's last error message.</summary>
        public static string LastErrorMessage()
        {
            return Utf8(trackbus_last_error_message());
        }

        /// <summary>A NUL-terminated UTF-8 copy of <paramref name="s"/> (null stays null).</summary>
        internal static byte[] CString(string s)
        {
            if (s == null) return null;
            byte[] b = System.Text.Encoding.UTF8.GetBytes(s);
            Array.Resize(ref b, b.Length + 1);
            return b;
        }

        internal static string Utf8(IntPtr p)
        {
            if (p == IntPtr.Zero) return "";
            int n = 0;
            while (Marshal.ReadByte(p, n) != 0) n++;
            byte[] b = new byte[n];
            Marshal.Copy(p, b, 0, n);
            return System.Text.Encoding.UTF8.GetString(b);
        }
    }

    /// <summary>The clock of every stamp on the bus.</summary>
    public static class Clock
    {
        /// <summary>Now, nanoseconds of CLOCK_MONOTONIC.</summary>
        public static ulong NowNanos() { return Native.trackbus_now_nanos(); }

        internal static ulong Nanos(TimeSpan t)
        {
            return t <= TimeSpan.Zero ? 0UL : (ulong)t.Ticks * 100UL;
        }
    }

    /// <summary>A connection to one bus. Dispose its targets and reporters first.</summary>
    public sealed class Bus : IDisposable
    {
        internal IntPtr handle;

        private Bus(IntPtr h) { handle = h; }

        /// <summary>
        /// Joins bus <paramref name="name"/>, or the bus named by TRACKBUS_BUS
        /// when it is null or empty. Checks that the library speaks this file's ABI.
        /// </summary>
        public static Bus Open(string name = null)
        {
            uint abi = Native.trackbus_abi_version();
            if (abi != Native.AbiVersion)
                throw new TrackbusException(ErrorCode.InvalidArgument,
                    "Trackbus.cs is for ABI " + Native.AbiVersion + " but the library has ABI " + abi);
            IntPtr h;
            TrackbusException.Check(Native.trackbus_bus_open(
                string.IsNullOrEmpty(name) ? null : Native.CString(name), out h));
            return new Bus(h);
        }

        /// <summary>Opens <paramref name="target"/>, waiting up to <paramref name="timeout"/> for it.</summary>
        public Target OpenTarget(string target, TimeSpan timeout)
        {
            IntPtr h;
            TrackbusException.Check(Native.trackbus_target_open(Live(), Native.CString(target), Clock.Nanos(timeout), out h));
            return new Target(h);
        }

        /// <summary>Opens the frame reports of renderer <paramref name="renderer"/>.</summary>
        public FrameReporter OpenFrameReporter(string renderer)
        {
            IntPtr h;
            TrackbusException.Check(Native.trackbus_frame_reporter_open(Live(), Native.CString(renderer), out h));
            return new FrameReporter(h);
        }

        internal IntPtr Live()
        {
            if (handle == IntPtr.Zero) throw new ObjectDisposedException("Trackbus.Bus");
            return handle;
        }

        /// <summary>Closes the bus; throws (Busy) while its targets are open.</summary>
        public void Dispose()
        {
            if (handle == IntPtr.Zero) return;
            TrackbusException.Check(Native.trackbus_bus_close(handle));
            handle = IntPtr.Zero;
        }
    }

    /// <summary>The latest pose of one target.</summary>
    public sealed class Target : IDisposable
    {
        internal IntPtr handle;

        internal Target(IntPtr h) { handle = h; }

        /// <summary>The newest pose (no system call, no allocation); false until one arrived.</summary>
        public bool TryLatest(out Pose pose)
        {
            ErrorCode e = Native.trackbus_latest(Live(), out pose);
            if (e == ErrorCode.NoPose) return false;
            TrackbusException.Check(e);
            return true;
        }

        /// <summary>The newest pose; throws (NoPose) until one arrived.</summary>
        public Pose Latest()
        {
            Pose p;
            TrackbusException.Check(Native.trackbus_latest(Live(), out p));
            return p;
        }

        /// <summary>Waits up to <paramref name="timeout"/> for a newer pose; false on timeout.</summary>
        public bool WaitForUpdate(TimeSpan timeout, out Pose pose)
        {
            ErrorCode e = Native.trackbus_wait_for_update(Live(), Clock.Nanos(timeout), out pose);
            if (e == ErrorCode.Timeout) return false;
            TrackbusException.Check(e);
            return true;
        }

        /// <summary>
        /// The pose predicted at <paramref name="tNanos"/> (CLOCK_MONOTONIC, the
        /// frame's expected display time); throws BeyondHorizon past
        /// <paramref name="maxHorizonNanos"/> (0: 50 ms) and NotFresh for a stale pose.
        /// </summary>
        public Pose Predict(ulong tNanos, ulong maxHorizonNanos = 0)
        {
            Pose p;
            TrackbusException.Check(Native.trackbus_predict(Live(), tNanos, maxHorizonNanos, out p));
            return p;
        }

        /// <summary>Like <see cref="Predict"/>, false instead of throwing when refused.</summary>
        public bool TryPredict(ulong tNanos, ulong maxHorizonNanos, out Pose pose)
        {
            ErrorCode e = Native.trackbus_predict(Live(), tNanos, maxHorizonNanos, out pose);
            if (e == ErrorCode.BeyondHorizon || e == ErrorCode.NotFresh || e == ErrorCode.NoPose) return false;
            TrackbusException.Check(e);
            return true;
        }

        internal IntPtr Live()
        {
            if (handle == IntPtr.Zero) throw new ObjectDisposedException("Trackbus.Target");
            return handle;
        }

        public void Dispose()
        {
            if (handle == IntPtr.Zero) return;
            TrackbusException.Check(Native.trackbus_target_close(handle));
            handle = IntPtr.Zero;
        }
    }

    /// <summary>Per-frame feedback: which pose a frame used, when its photons appear.</summary>
    public sealed class FrameReporter : IDisposable
    {
        internal IntPtr handle;

        internal FrameReporter(IntPtr h) { handle = h; }

        /// <summary>
        /// The frame used the pose <paramref name="target"/> last handed out; it is
        /// expected on the display at <paramref name="tPhotonNanos"/> (or was, when
        /// <paramref name="measured"/>). Wait-free, no system call.
        /// </summary>
        public void Report(Target target, ulong tPhotonNanos, bool measured = false)
        {
            if (handle == IntPtr.Zero) throw new ObjectDisposedException("Trackbus.FrameReporter");
            TrackbusException.Check(Native.trackbus_frame_report(handle, target.Live(), tPhotonNanos, measured));
        }

        public void Dispose()
        {
            if (handle == IntPtr.Zero) return;
            TrackbusException.Check(Native.trackbus_frame_reporter_close(handle));
            handle = IntPtr.Zero;
        }
    }

    /// <summary>Eye positions of a pose.</summary>
    public static class Glasses
    {
        /// <summary>
        /// Eyes of <paramref name="pose"/> for interocular distance
        /// <paramref name="interocularM"/> (≤ 0: the registration's).
        /// </summary>
        public static Eyes EyesOf(Pose pose, double interocularM = 0)
        {
            Eyes e;
            TrackbusException.Check(Native.trackbus_eyes(ref pose, interocularM, out e));
            return e;
        }
    }

    /// <summary>
    /// The one conversion from the trackbus display frame (right-handed: x right,
    /// y up, z out of the screen) to Unity's frame (left-handed: x right, y up,
    /// z into the screen), with the screen centre as the origin in both.
    ///
    /// It is the reflection S = diag(1, 1, -1). A point p maps to S·p: z
    /// changes sign. A rotation R maps to S·R·S, which for a unit quaternion
    /// (w, x, y, z) is (w, -x, -y, z): the rotation axis is reflected and,
    /// because a reflection flips handedness, the angle's sense too, so the
    /// x and y components change sign and z keeps its sign. With it, for every
    /// point v given in a target's own frame (x right, y up, z back, as the
    /// display frame), Unity's <c>position + rotation * S·v</c> equals S of
    /// trackbus's <c>position + rotation·v</c>: an object, a camera or an eye
    /// lands where the tracker saw it. A camera whose pose is identity looks
    /// at the screen in both frames (display -z, Unity +z).
    ///
    /// Returned as plain doubles so the tests can run it without Unity; in
    /// Unity: <c>new Vector3((float)x, (float)y, (float)z)</c> and
    /// <c>new Quaternion((float)qx, (float)qy, (float)qz, (float)qw)</c>
    /// (Unity's constructor takes x, y, z, w).
    /// </summary>
    public static class DisplayToUnity
    {
        /// <summary>A display point in Unity coordinates.</summary>
        public static void Position(double x, double y, double z, out double ux, out double uy, out double uz)
        {
            ux = x;
            uy = y;
            uz = -z;
        }

        /// <summary>A display rotation (w, x, y, z) in Unity coordinates, (w, x, y, z).</summary>
        public static void Rotation(double w, double x, double y, double z,
            out double uw, out double ux, out double uy, out double uz)
        {
            uw = w;
            ux = -x;
            uy = -y;
            uz = z;
        }

        /// <summary>The pose's position in Unity coordinates.</summary>
        public static void Position(Pose p, out double ux, out double uy, out double uz)
        {
            Position(p.x_m, p.y_m, p.z_m, out ux, out uy, out uz);
        }

        /// <summary>The pose's rotation in Unity coordinates, (w, x, y, z).</summary>
        public static void Rotation(Pose p, out double uw, out double ux, out double uy, out double uz)
        {
            Rotation(p.qw, p.qx, p.qy, p.qz, out uw, out ux, out uy, out uz);
        }
    }
}
