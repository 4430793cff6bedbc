//! The C shim (`src/shim.cpp`) and the byte frame that carries one TetGen result from the
//! process that ran TetGen to the caller. The frame is written straight from TetGen's output
//! arrays (no allocation in a forked child) and read back into typed vectors.

use std::ffi::{c_char, c_void, CString};

use crate::{Plc, Region};

#[repr(C)]
struct CmTetOut {
    npoints: i32,
    points: *const f64,
    ntets: i32,
    ncorners: i32,
    tets: *const i32,
    nattr: i32,
    attrs: *const f64,
    neighbors: *const i32,
    nfaces: i32,
    faces: *const i32,
    face_markers: *const i32,
}

extern "C" {
    #[allow(clippy::too_many_arguments)]
    fn cm_tetgen_run(
        switches: *const c_char,
        npoints: i32,
        points: *const f64,
        ntri: i32,
        tris: *const i32,
        tri_markers: *const i32,
        nholes: i32,
        holes: *const f64,
        nregions: i32,
        regions: *const f64,
        nextra: i32,
        extra: *const f64,
        handle: *mut *mut c_void,
        out: *mut CmTetOut,
        msg: *mut c_char,
        msg_len: usize,
    ) -> i32;
    fn cm_tetgen_free(handle: *mut c_void);
    fn cm_tetgen_line_buffer_stdout();
    fn cm_tetgen_flush();
}

/// Line-buffers C `stdout` (in a child whose stdout is a pipe).
pub(crate) fn line_buffer_stdout() {
    // SAFETY: setvbuf on stdout before any output in this process image.
    unsafe { cm_tetgen_line_buffer_stdout() }
}

/// Flushes every C stdio stream.
pub(crate) fn flush_stdio() {
    // SAFETY: fflush(NULL) has no preconditions.
    unsafe { cm_tetgen_flush() }
}

/// Where a frame goes: a pipe (child process) or memory (in-process mode).
pub(crate) trait Sink {
    /// Writes all of `bytes`; false on failure.
    fn put(&mut self, bytes: &[u8]) -> bool;
}

impl Sink for Vec<u8> {
    fn put(&mut self, bytes: &[u8]) -> bool {
        self.extend_from_slice(bytes);
        true
    }
}

/// TetGen's input, prepared (validated, flattened) before any process is forked.
pub(crate) struct Prepared<'a> {
    pub plc: &'a Plc,
    pub switches: CString,
    /// 5 per region: x, y, z, attribute, max volume (-1: none).
    pub regions: Vec<f64>,
}

impl<'a> Prepared<'a> {
    pub fn new(plc: &'a Plc, switches: &str) -> Self {
        let regions = plc
            .regions
            .iter()
            .flat_map(|r: &Region| {
                [r.point[0], r.point[1], r.point[2], r.attribute as f64, r.max_volume.unwrap_or(-1.0)]
            })
            .collect();
        // The parser only accepts ASCII switch letters and number characters: no NUL.
        let switches = CString::new(switches).unwrap_or_default();
        Prepared { plc, switches, regions }
    }
}

const MAGIC: u64 = u64::from_le_bytes(*b"TETGEN15");
const HEADER: usize = 24;
const OK_COUNTS: usize = 7;

fn bytes_of_f64(s: &[f64]) -> &[u8] {
    // SAFETY: f64 has no padding and any byte view of it is valid.
    unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<u8>(), std::mem::size_of_val(s)) }
}

fn bytes_of_i32(s: &[i32]) -> &[u8] {
    // SAFETY: as above.
    unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<u8>(), std::mem::size_of_val(s)) }
}

/// A slice over a C array, empty when the pointer is NULL or the length is not positive.
///
/// # Safety
/// `ptr` must point to at least `len` valid `T` (when non-null and `len > 0`).
unsafe fn c_slice<'a, T>(ptr: *const T, len: i64) -> &'a [T] {
    if ptr.is_null() || len <= 0 {
        &[]
    } else {
        // SAFETY: guaranteed by the caller.
        unsafe { std::slice::from_raw_parts(ptr, len as usize) }
    }
}

fn put_u64s(sink: &mut dyn Sink, values: &[u64]) -> bool {
    values.iter().all(|v| sink.put(&v.to_ne_bytes()))
}

/// Runs TetGen on `p` in this process and writes the result frame to `sink`. Not
/// thread-safe (TetGen's global state): call from a child process or under a lock.
pub(crate) fn run_to_sink(p: &Prepared<'_>, sink: &mut dyn Sink) -> bool {
    let plc = p.plc;
    let markers = if plc.triangle_markers.is_empty() { std::ptr::null() } else { plc.triangle_markers.as_ptr() };
    let mut handle: *mut c_void = std::ptr::null_mut();
    let mut out = CmTetOut {
        npoints: 0,
        points: std::ptr::null(),
        ntets: 0,
        ncorners: 0,
        tets: std::ptr::null(),
        nattr: 0,
        attrs: std::ptr::null(),
        neighbors: std::ptr::null(),
        nfaces: 0,
        faces: std::ptr::null(),
        face_markers: std::ptr::null(),
    };
    let mut msg = [0 as c_char; 1024];
    // SAFETY: every pointer covers the count passed with it ([f64; 3] and [u32; 3] are
    // contiguous; indices were validated to fit i32); `out`, `handle`, `msg` are valid.
    let code = unsafe {
        cm_tetgen_run(
            p.switches.as_ptr(),
            plc.points.len() as i32,
            plc.points.as_ptr().cast::<f64>(),
            plc.triangles.len() as i32,
            plc.triangles.as_ptr().cast::<i32>(),
            markers,
            plc.holes.len() as i32,
            plc.holes.as_ptr().cast::<f64>(),
            plc.regions.len() as i32,
            p.regions.as_ptr(),
            plc.extra_points.len() as i32,
            plc.extra_points.as_ptr().cast::<f64>(),
            &mut handle,
            &mut out,
            msg.as_mut_ptr(),
            msg.len(),
        )
    };
    if code != 0 {
        let text: Vec<u8> = msg.iter().take_while(|&&c| c != 0).map(|&c| c as u8).collect();
        let total = (HEADER + 8 + text.len()) as u64;
        return put_u64s(sink, &[MAGIC, total, code as i64 as u64, text.len() as u64]) && sink.put(&text);
    }
    // SAFETY: on success the shim's pointers are valid for these lengths until freed.
    let (points, tets, attrs, neighbors, faces, face_markers) = unsafe {
        let nt = out.ntets as i64;
        (
            c_slice(out.points, out.npoints as i64 * 3),
            c_slice(out.tets, nt * out.ncorners as i64),
            c_slice(out.attrs, nt * out.nattr as i64),
            c_slice(out.neighbors, nt * 4),
            c_slice(out.faces, out.nfaces as i64 * 3),
            c_slice(out.face_markers, out.nfaces as i64),
        )
    };
    let counts = [
        (points.len() / 3) as u64,
        out.ntets.max(0) as u64,
        out.ncorners.max(0) as u64,
        out.nattr.max(0) as u64,
        (faces.len() / 3) as u64,
        u64::from(!neighbors.is_empty()),
        u64::from(!face_markers.is_empty()),
    ];
    let body = 8 * OK_COUNTS
        + std::mem::size_of_val(points)
        + std::mem::size_of_val(tets)
        + std::mem::size_of_val(attrs)
        + std::mem::size_of_val(neighbors)
        + std::mem::size_of_val(faces)
        + std::mem::size_of_val(face_markers);
    let ok = put_u64s(sink, &[MAGIC, (HEADER + body) as u64, 0])
        && put_u64s(sink, &counts)
        && sink.put(bytes_of_f64(points))
        && sink.put(bytes_of_i32(tets))
        && sink.put(bytes_of_f64(attrs))
        && sink.put(bytes_of_i32(neighbors))
        && sink.put(bytes_of_i32(faces))
        && sink.put(bytes_of_i32(face_markers));
    // SAFETY: the handle came from cm_tetgen_run and is freed once.
    unsafe { cm_tetgen_free(handle) };
    ok
}

/// TetGen's output arrays, as read from a frame.
#[derive(Debug, Default)]
pub(crate) struct RawOutput {
    pub points: Vec<f64>,
    pub ncorners: usize,
    pub tets: Vec<i32>,
    pub nattr: usize,
    pub attrs: Vec<f64>,
    pub neighbors: Option<Vec<i32>>,
    pub faces: Vec<i32>,
    pub face_markers: Option<Vec<i32>>,
}

/// The total frame length announced by a frame's first 16 bytes, if they are a frame header.
pub(crate) fn frame_len(head: &[u8]) -> Option<usize> {
    if head.len() < 16 {
        return None;
    }
    let magic = u64::from_ne_bytes(head[0..8].try_into().ok()?);
    let total = u64::from_ne_bytes(head[8..16].try_into().ok()?);
    (magic == MAGIC && total >= HEADER as u64 && total < (1u64 << 44)).then_some(total as usize)
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn bytes(&mut self, n: usize) -> Option<&[u8]> {
        let end = self.pos.checked_add(n)?;
        let s = self.buf.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }

    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_ne_bytes(self.bytes(8)?.try_into().ok()?))
    }

    fn f64s(&mut self, n: usize) -> Option<Vec<f64>> {
        let b = self.bytes(n.checked_mul(8)?)?;
        Some(b.chunks_exact(8).map(|c| f64::from_ne_bytes(c.try_into().unwrap_or_default())).collect())
    }

    fn i32s(&mut self, n: usize) -> Option<Vec<i32>> {
        let b = self.bytes(n.checked_mul(4)?)?;
        Some(b.chunks_exact(4).map(|c| i32::from_ne_bytes(c.try_into().unwrap_or_default())).collect())
    }
}

/// What a frame says: TetGen's output, or its error code and message.
pub(crate) enum Frame {
    Ok(RawOutput),
    Err { code: i32, message: String },
}

/// Decodes a complete frame; `None` when it is malformed.
pub(crate) fn parse_frame(buf: &[u8]) -> Option<Frame> {
    let total = frame_len(buf)?;
    if buf.len() != total {
        return None;
    }
    let mut r = Reader { buf, pos: 16 };
    let status = r.u64()? as i64;
    if status != 0 {
        let len = r.u64()? as usize;
        let message = String::from_utf8_lossy(r.bytes(len)?).into_owned();
        return Some(Frame::Err { code: status as i32, message });
    }
    let mut c = [0usize; OK_COUNTS];
    for v in c.iter_mut() {
        *v = usize::try_from(r.u64()?).ok()?;
    }
    let [npoints, ntets, ncorners, nattr, nfaces, has_neighbors, has_markers] = c;
    let out = RawOutput {
        points: r.f64s(npoints.checked_mul(3)?)?,
        ncorners,
        tets: r.i32s(ntets.checked_mul(ncorners)?)?,
        nattr,
        attrs: r.f64s(ntets.checked_mul(nattr)?)?,
        neighbors: if has_neighbors == 1 { Some(r.i32s(ntets.checked_mul(4)?)?) } else { None },
        faces: r.i32s(nfaces.checked_mul(3)?)?,
        face_markers: if has_markers == 1 { Some(r.i32s(nfaces)?) } else { None },
    };
    (r.pos == buf.len()).then_some(Frame::Ok(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_reject_garbage_and_truncation() {
        assert!(parse_frame(b"").is_none());
        assert!(parse_frame(&[0u8; 64]).is_none());
        let mut err = Vec::new();
        put_u64s(&mut err, &[MAGIC, (HEADER + 8 + 2) as u64, 3, 2]);
        err.extend_from_slice(b"hi");
        match parse_frame(&err) {
            Some(Frame::Err { code, message }) => assert_eq!((code, message.as_str()), (3, "hi")),
            _ => panic!("error frame not decoded"),
        }
        assert!(parse_frame(&err[..err.len() - 1]).is_none());
    }
}
