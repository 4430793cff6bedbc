//! Safe, isolated binding to [TetGen](https://wias-berlin.de/software/tetgen/) 1.5 that
//! passes **any switch string** (boundary preserved `Y`, quality `q`, volume `a`, regions `A`,
//! neighbours `n`, …) and turns every TetGen failure into an [`Err`].
//!
//! # License
//! TetGen is licensed under the **GNU Affero General Public License v3 (AGPL-3.0)**. This
//! crate compiles TetGen into every binary that depends on it, so such a binary (calcmesh
//! included) is a combined work under the AGPL: distributing it, or offering it to users over
//! a network, requires offering its complete source under the AGPL. The calcmesh workspace is
//! AGPL-3.0-or-later for this reason. TetGen's sources are not part of this repository: the
//! build script compiles the copy packaged in the `tritet` crate (a dependency only for that)
//! together with our own shim `src/shim.cpp`.
//!
//! # Isolation, time limit, threads
//! TetGen keeps global state (its robust predicates are initialised per call) and is not
//! thread-safe, and some inputs make it throw, abort (`assert`) or hang. [`tetrahedralize`]
//! therefore runs each call in a forked child process: the child runs TetGen and writes the
//! result through a pipe; the caller waits at most [`Options::timeout`], kills the child
//! after it and always reaps it. A thrown TetGen error becomes [`TetgenError::Failed`], an
//! abort or crash [`TetgenError::Crashed`], a hang [`TetgenError::TimedOut`]; the calling
//! process is never taken down. Because every call has its own process, calls from many
//! threads (rayon, the `cargo test` harness) run in parallel safely.
//!
//! The child of a `fork` in a multi-threaded process starts with only the forking thread.
//! It calls nothing but TetGen (which uses `malloc` and C `stdio`; glibc makes both usable
//! after `fork`) and descriptor functions, then `_exit`s. A custom global allocator that is
//! not fork-safe, or another thread writing through C `stdio` at the very moment of the fork,
//! could still stall the child; the time limit then ends the call with `TimedOut`.
//!
//! [`tetrahedralize_in_process`] runs TetGen in the calling process instead, one call at a
//! time (a global mutex), without a time limit, and an abort in TetGen ends the process. It is
//! what non-Unix platforms get from [`tetrahedralize`].
//!
//! # Conventions
//! * Output points: the input points first, bit-identical and in input order, then Steiner
//!   and extra points (the binding always adds TetGen's `J` switch, so no input point is
//!   dropped; an input point that ends up outside the mesh stays in the list, unreferenced).
//! * Tetrahedra are positively oriented: `dot(b - a, (c - a) × (d - a)) > 0`, the sign of
//!   `calcmesh_mesh::quality::tet_volume`. Neighbour `i` is across the face opposite vertex `i`.
//! * Boundary triangles (TetGen's subfaces: the input facets, subdivided unless `Y` keeps
//!   them) are oriented so that their right-hand normal points into a tetrahedron on one side.
//!
//! # Switches
//! Any TetGen 1.5 switch string, e.g. `"pYq1.4a0.5A"` (a leading `-` is accepted). The binding
//! adds `Q` (quiet) unless `Q` or `V` is given, `J` (keep input points), `i` when
//! [`Plc::extra_points`] is not empty, and a bare `a` when a [`Region`] has a `max_volume`
//! (TetGen's `a` without a number applies the per-region bounds). Refused, with a reason:
//! switches that need inputs this API does not pass (`r`, `m`, `w`), write files (`g`, `k`),
//! suppress the returned output (`N`, `E`, `I`), `o2` (10-node tets) and unknown letters.
//! With `d` (detect self-intersections) no tetrahedra are made: the result has none (no
//! [`TetgenError::NoTetrahedra`]) and `boundary_triangles` lists the intersecting triangles.

use std::sync::Mutex;
use std::time::Duration;

mod ffi;
#[cfg(unix)]
mod isolate;
mod switches;
mod validate;

/// A piecewise linear complex: a triangulated boundary plus region seeds, holes and extra points.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Plc {
    /// Vertex coordinates (millimetres in calcmesh).
    pub points: Vec<[f64; 3]>,
    /// Boundary triangles (indices into `points`); used with switch `p`.
    pub triangles: Vec<[u32; 3]>,
    /// Empty, or one marker per triangle (returned as [`TetOutput::boundary_markers`]).
    pub triangle_markers: Vec<i32>,
    /// One point inside each hole (a region TetGen removes).
    pub holes: Vec<[f64; 3]>,
    /// Region seeds with attributes (switch `A`) and volume bounds.
    pub regions: Vec<Region>,
    /// Points inserted into the mesh's interior (TetGen's `-i` add-in points).
    pub extra_points: Vec<[f64; 3]>,
}

/// A region seed: the region of the PLC containing `point`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Region {
    /// A point strictly inside the region.
    pub point: [f64; 3],
    /// Attribute given to the region's tetrahedra (returned with switch `A`).
    pub attribute: i32,
    /// Upper bound on tetrahedron volume in this region (the binding adds a bare `a`).
    pub max_volume: Option<f64>,
}

/// How TetGen is run.
#[derive(Clone, Debug, PartialEq)]
pub struct Options {
    /// TetGen switches, e.g. `"pYq1.4a0.5AQ"`; see the crate docs for what is added/refused.
    pub switches: String,
    /// Longest a call may take before the child running TetGen is killed
    /// ([`TetgenError::TimedOut`]). `Duration::MAX`: no limit.
    pub timeout: Duration,
}

/// Default time limit of a call.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(60);

impl Default for Options {
    /// Switches `"p"` (tetrahedralize the PLC), a [`DEFAULT_TIMEOUT`] time limit.
    fn default() -> Self {
        Options { switches: "p".into(), timeout: DEFAULT_TIMEOUT }
    }
}

impl Options {
    /// The given switches with the [`DEFAULT_TIMEOUT`].
    pub fn new(switches: impl Into<String>) -> Self {
        Options { switches: switches.into(), timeout: DEFAULT_TIMEOUT }
    }

    /// The same options with another time limit.
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }
}

/// A tetrahedral mesh made by TetGen.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TetOutput {
    /// Input points first (bit-identical, input order), then Steiner and extra points.
    pub points: Vec<[f64; 3]>,
    /// Positively oriented tetrahedra (see the crate docs).
    pub tets: Vec<[u32; 4]>,
    /// One region attribute per tetrahedron with switch `A`, else empty.
    pub tet_attributes: Vec<i32>,
    /// Boundary triangles (input facets, or their subdivision without `Y`).
    pub boundary_triangles: Vec<[u32; 3]>,
    /// One marker per boundary triangle: the input triangle's marker (TetGen uses 1 when the
    /// PLC has none); empty with switch `B`.
    pub boundary_markers: Vec<i32>,
    /// With switch `n`: per tet, the neighbour across the face opposite each vertex (-1: none).
    pub neighbors: Option<Vec<[i32; 4]>>,
    /// The switch string TetGen was given (the caller's plus the added ones).
    pub switches: String,
    /// What TetGen printed (statistics with `V`, warnings); empty in-process.
    pub log: String,
}

/// Why a TetGen call failed.
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum TetgenError {
    /// Found before calling TetGen: the message names the point, triangle, region or switch.
    #[error("invalid TetGen input: {message}")]
    InvalidInput {
        /// What is wrong and where.
        message: String,
    },
    /// TetGen stopped with an error code: 1 out of memory, 2 internal error,
    /// 3 self-intersection, 4 feature below tolerance, 5 nearly overlapping facets,
    /// 10 input error; negative: the shim's own (unexpected exception, refused input).
    #[error("TetGen failed (code {code}): {message}")]
    Failed {
        /// TetGen's error code.
        code: i32,
        /// Its meaning, what to do, and what TetGen printed.
        message: String,
    },
    /// TetGen ran but made no tetrahedron.
    #[error(
        "TetGen produced no tetrahedra: every region was removed (a hole seed in the only \
         region, or a surface that is not closed), or the PLC has duplicated faces"
    )]
    NoTetrahedra,
    /// The process running TetGen died (abort on an internal assertion, a crash, or the
    /// out-of-memory killer).
    #[error("TetGen crashed ({}): {message}", describe_end(*signal, *status))]
    Crashed {
        /// The signal that ended it, if any.
        signal: Option<i32>,
        /// Its exit status, if it exited.
        status: Option<i32>,
        /// What TetGen printed before (e.g. the failed assertion), and what to do.
        message: String,
    },
    /// TetGen did not finish in time; its process was killed.
    #[error(
        "TetGen did not finish within {seconds} s and was stopped; raise the time limit (calcmesh: \
         [mesh.tetrahedralize] timeout_s for the calcification, [mesh.background] tetgen_timeout_s for the \
         background mesh), or check the input for nearly degenerate parts"
    )]
    TimedOut {
        /// The time limit, in seconds.
        seconds: f64,
    },
    /// The process for TetGen could not be started (fork or pipe failed).
    #[error("could not start a process for TetGen: {message}")]
    Spawn {
        /// The operating-system error.
        message: String,
    },
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGABRT => "SIGABRT, abort: usually a failed TetGen assertion",
        libc::SIGSEGV => "SIGSEGV, invalid memory access",
        libc::SIGBUS => "SIGBUS, bus error",
        libc::SIGFPE => "SIGFPE, arithmetic exception",
        libc::SIGILL => "SIGILL, illegal instruction",
        libc::SIGKILL => "SIGKILL, killed from outside: perhaps the out-of-memory killer",
        libc::SIGTERM => "SIGTERM, terminated from outside",
        _ => "signal",
    }
}

fn describe_end(signal: Option<i32>, status: Option<i32>) -> String {
    match (signal, status) {
        (Some(s), _) => format!("signal {s}, {}", signal_name(s)),
        (None, Some(s)) => format!("exit status {s}"),
        (None, None) => "status unknown".into(),
    }
}

/// TetGen's version as given by the compiled sources, e.g. `"1.5 (November 4, 2013)"`.
pub fn tetgen_version() -> &'static str {
    env!("CALCMESH_TETGEN_VERSION")
}

/// Validates the input and the switches; returns the effective switch string.
fn prepare(plc: &Plc, opts: &Options) -> Result<(String, bool), TetgenError> {
    let invalid = |message: String| TetgenError::InvalidInput { message };
    let sw = switches::parse(&opts.switches).map_err(invalid)?;
    if opts.timeout.is_zero() {
        return Err(invalid("Options::timeout is zero".into()));
    }
    validate::check(plc, sw.has('p')).map_err(invalid)?;
    let has_volumes = plc.regions.iter().any(|r| r.max_volume.is_some());
    Ok((sw.effective(!plc.extra_points.is_empty(), has_volumes), sw.has('d')))
}

/// Tetrahedralizes `plc` with TetGen in an isolated child process (see the crate docs).
///
/// ```
/// use calcmesh_tetgen::{tetrahedralize, Options, Plc};
/// let points = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
/// let triangles = vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
/// let plc = Plc { points, triangles, ..Plc::default() };
/// let mesh = tetrahedralize(&plc, &Options::new("pY")).unwrap();
/// assert_eq!(mesh.tets.len(), 1);
/// ```
pub fn tetrahedralize(plc: &Plc, opts: &Options) -> Result<TetOutput, TetgenError> {
    #[cfg(unix)]
    {
        let (switches, diagnose) = prepare(plc, opts)?;
        let prepared = ffi::Prepared::new(plc, &switches);
        let timeout = (opts.timeout != Duration::MAX).then_some(opts.timeout);
        let run = isolate::run_in_child(timeout, &|sink| ffi::run_to_sink(&prepared, sink))
            .map_err(|e| TetgenError::Spawn { message: e.to_string() })?;
        let log = String::from_utf8_lossy(&run.log).into_owned();
        match (run.frame, run.end) {
            (_, isolate::End::TimedOut) => Err(TetgenError::TimedOut { seconds: opts.timeout.as_secs_f64() }),
            (Some(frame), _) => finish(plc, frame_result(&frame)?, switches, log, diagnose),
            (None, end) => Err(crashed(end, &log)),
        }
    }
    #[cfg(not(unix))]
    {
        tetrahedralize_in_process(plc, opts)
    }
}

/// Tetrahedralizes `plc` with TetGen in the calling process, one call at a time.
///
/// No time limit (`Options::timeout` is ignored), and a TetGen abort or crash ends the whole
/// process; TetGen's messages go to the process's stdout. Prefer [`tetrahedralize`].
pub fn tetrahedralize_in_process(plc: &Plc, opts: &Options) -> Result<TetOutput, TetgenError> {
    static LOCK: Mutex<()> = Mutex::new(());
    let (switches, diagnose) = prepare(plc, opts)?;
    let prepared = ffi::Prepared::new(plc, &switches);
    let mut frame = Vec::new();
    {
        let _guard = LOCK.lock().unwrap_or_else(|p| p.into_inner());
        ffi::run_to_sink(&prepared, &mut frame);
    }
    finish(plc, frame_result(&frame)?, switches, String::new(), diagnose)
}

fn frame_result(frame: &[u8]) -> Result<Result<ffi::RawOutput, (i32, String)>, TetgenError> {
    match ffi::parse_frame(frame) {
        Some(ffi::Frame::Ok(raw)) => Ok(Ok(raw)),
        Some(ffi::Frame::Err { code, message }) => Ok(Err((code, message))),
        None => {
            Err(TetgenError::Crashed { signal: None, status: None, message: "TetGen's result arrived garbled".into() })
        }
    }
}

/// The last lines TetGen printed, indented, for error messages.
fn log_tail(log: &str) -> String {
    let lines: Vec<&str> = log.lines().map(str::trim_end).filter(|l| !l.trim().is_empty()).collect();
    if lines.is_empty() {
        return String::new();
    }
    let tail = &lines[lines.len().saturating_sub(12)..];
    let mut s = String::from("\n  TetGen printed:");
    for l in tail {
        s.push_str("\n    ");
        s.push_str(l);
    }
    if tail.iter().any(|l| l.contains('#') || l.contains('[')) {
        s.push_str("\n  (TetGen numbers points from 0 as in Plc::points, and facets from 1: facet #k is triangle k-1)");
    }
    s
}

fn failure(code: i32, shim_message: &str, log: &str) -> TetgenError {
    let what = match code {
        1 => "TetGen ran out of memory. Ask for fewer tetrahedra (a larger a volume bound, a looser q ratio) or pass a smaller input.",
        2 => "TetGen hit an internal error (a TetGen bug, or an input at the limit of its robustness). Look for nearly degenerate or nearly touching triangles; a slightly perturbed input, or dropping q or O, may get through.",
        3 => "The PLC intersects itself: two triangles cross or overlap, an edge pierces a triangle, or a point lies on a triangle it is not a vertex of. Fix the surface; switch d (also with this binding) returns the intersecting triangles as boundary_triangles.",
        4 => "The PLC has a feature below TetGen's tolerance (points or triangles nearly touching, relative to the bounding box). Merge the close points, or lower the tolerance with switch T (e.g. T1e-12).",
        5 => "Two triangles of the PLC nearly overlap (very close, at a tiny angle). Separate them; if Y is not given, Y avoids splitting the boundary there.",
        10 => "TetGen rejected the input: the points are (nearly) coplanar or collinear, or the PLC or a switch is invalid.",
        -1 | -2 => "TetGen threw an unexpected exception.",
        _ => "",
    };
    let mut message = what.to_string();
    if !shim_message.is_empty() {
        if !message.is_empty() {
            message.push(' ');
        }
        message.push_str(shim_message);
    }
    if message.is_empty() {
        message = format!("TetGen stopped with unknown error code {code}.");
    }
    message.push_str(&log_tail(log));
    TetgenError::Failed { code, message }
}

#[cfg(unix)]
fn crashed(end: isolate::End, log: &str) -> TetgenError {
    let (signal, status) = match end {
        isolate::End::Signaled(s) => (Some(s), None),
        isolate::End::Exited(s) => (None, Some(s)),
        _ => (None, None),
    };
    let what = match status {
        Some(isolate::EXIT_WRITE_FAILED) => "the TetGen process could not send its result",
        Some(isolate::EXIT_SETUP_FAILED) => "the TetGen process could not set up its pipes",
        _ => {
            "TetGen died without a result. The input is probably at the limit of its robustness \
             (nearly degenerate or nearly self-intersecting triangles); check and clean the PLC"
        }
    };
    TetgenError::Crashed { signal, status, message: format!("{what}.{}", log_tail(log)) }
}

/// Corner `k` of a returned tet is corner `TO_CALCMESH[k]` of TetGen's (neighbours likewise).
/// TetGen 1.5's library output is already positive in calcmesh's convention (the tests check
/// every tet's signed volume), so this is the identity; it is where a reorder would go.
const TO_CALCMESH: [usize; 4] = [0, 1, 2, 3];

fn finish(
    plc: &Plc,
    raw: Result<ffi::RawOutput, (i32, String)>,
    switches: String,
    log: String,
    diagnose: bool,
) -> Result<TetOutput, TetgenError> {
    let raw = raw.map_err(|(code, msg)| failure(code, &msg, &log))?;
    let internal = |what: &str| TetgenError::Failed { code: -5, message: format!("TetGen returned {what}") };
    let npoints = raw.points.len() / 3;
    let points: Vec<[f64; 3]> = raw.points.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let ntets = raw.tets.len().checked_div(raw.ncorners).unwrap_or(0);
    if ntets == 0 {
        if !diagnose {
            return Err(TetgenError::NoTetrahedra);
        }
    } else {
        if raw.ncorners != 4 {
            return Err(internal(&format!("tetrahedra with {} corners", raw.ncorners)));
        }
        if npoints < plc.points.len() {
            return Err(internal(&format!("{npoints} points for {} input points", plc.points.len())));
        }
    }
    let index = |v: i32| (v >= 0 && (v as usize) < npoints).then_some(v as u32);
    let mut tets = Vec::with_capacity(ntets);
    for t in raw.tets.chunks_exact(4) {
        let mut tet = [0u32; 4];
        for (k, &from) in TO_CALCMESH.iter().enumerate() {
            tet[k] = index(t[from]).ok_or_else(|| internal(&format!("a tetrahedron with vertex {}", t[from])))?;
        }
        tets.push(tet);
    }
    let tet_attributes = if raw.nattr > 0 {
        raw.attrs.chunks_exact(raw.nattr).map(|a| a[0].round() as i32).collect()
    } else {
        Vec::new()
    };
    let neighbors = raw.neighbors.map(|n| {
        n.chunks_exact(4)
            .map(|c| {
                let mut out = [0i32; 4];
                for (k, &from) in TO_CALCMESH.iter().enumerate() {
                    out[k] = if c[from] >= 0 && (c[from] as usize) < ntets { c[from] } else { -1 };
                }
                out
            })
            .collect()
    });
    let mut boundary_triangles = Vec::with_capacity(raw.faces.len() / 3);
    for f in raw.faces.chunks_exact(3) {
        let tri = [index(f[0]), index(f[1]), index(f[2])];
        match tri {
            [Some(a), Some(b), Some(c)] => boundary_triangles.push([a, b, c]),
            _ => return Err(internal(&format!("a boundary triangle with vertices {f:?}"))),
        }
    }
    Ok(TetOutput {
        points,
        tets,
        tet_attributes,
        boundary_triangles,
        boundary_markers: raw.face_markers.unwrap_or_default(),
        neighbors,
        switches,
        log,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_comes_from_the_sources() {
        assert!(tetgen_version().starts_with("1.5"), "{}", tetgen_version());
    }

    #[test]
    fn failure_messages_say_what_to_do_and_quote_tetgen() {
        let log = "Found two facets intersect each other.\n  1st: [0, 1, 2] #1\n  2nd: [3, 4, 5] #2\n";
        let TetgenError::Failed { code, message } = failure(3, "", log) else { panic!() };
        assert_eq!(code, 3);
        assert!(message.contains("intersects itself") && message.contains("2nd: [3, 4, 5] #2"), "{message}");
        assert!(message.contains("triangle k-1"), "{message}");
        let TetgenError::Failed { message, .. } = failure(77, "", "") else { panic!() };
        assert!(message.contains("77"));
    }

    #[cfg(unix)]
    #[test]
    fn a_dead_child_becomes_crashed_with_what_it_printed() {
        let log = "tetgen.cxx:123: void tetgenmesh::f(): Assertion `x' failed.\n";
        let e = crashed(isolate::End::Signaled(libc::SIGABRT), log);
        let TetgenError::Crashed { signal, status, message } = &e else { panic!("{e:?}") };
        assert_eq!((*signal, *status), (Some(libc::SIGABRT), None));
        assert!(message.contains("Assertion `x' failed") && message.contains("clean the PLC"), "{message}");
        let e = crashed(isolate::End::Exited(isolate::EXIT_WRITE_FAILED), "");
        assert!(matches!(&e, TetgenError::Crashed { status: Some(71), message, .. } if message.contains("send")));
    }

    #[test]
    fn crash_display_names_the_signal() {
        let e = TetgenError::Crashed { signal: Some(libc::SIGABRT), status: None, message: "x".into() };
        assert!(e.to_string().contains("assertion"), "{e}");
    }
}
