//! Triangle-surface files: STL (binary and ASCII, read and write), OBJ and PLY (write, and
//! read back the subset calcmesh and most tools write).
//!
//! * **STL.** Binary is recognised by its size (`84 + 50 × triangles` bytes, whatever the
//!   header says), otherwise a file starting with `solid` is read as ASCII (several
//!   `solid` blocks are concatenated). STL stores each triangle's corners separately:
//!   the reader merges corners with *identical* coordinates (exact bit comparison, `-0.0`
//!   equal to `0.0`) into one vertex, numbered in order of first appearance, so the result
//!   is deterministic. Triangles that end up with a repeated vertex are dropped (with a
//!   `warn` log event). Binary STL stores `f32`: writing rounds coordinates to the
//!   nearest `f32`; ASCII STL is written with the shortest decimal of each `f64` and
//!   round-trips bit for bit. Normals are recomputed on writing and ignored on reading.
//! * **OBJ.** `v x y z` and `f a b c` lines (1-based indices). The reader accepts
//!   `f a/t/n` forms and negative (relative) indices, fan-triangulates polygons and
//!   ignores every other statement.
//! * **PLY.** Written as `binary_little_endian 1.0` with `double` x, y, z (exact, compact,
//!   and read by ParaView, MeshLab, Blender, trimesh, Open3D) and faces as
//!   `list uchar int vertex_indices`. The reader takes ASCII and both binary byte orders,
//!   any scalar types for `x y z`, `vertex_indices` or `vertex_index` face lists
//!   (fan-triangulating polygons), and skips other properties and elements.
//!
//! None of these formats carries [`TriSurface::vertex_node`] or
//! [`TriSurface::face_source`]; they are written as absent.

use crate::encode::{fmt_f64, put_all};
use crate::limits::Limits;
use crate::{atomic, file_name_lower, IoError};
use calcmesh_mesh::TriSurface;
use std::collections::HashMap;
use std::io::{self, Write};
use std::path::Path;

const EXPECTED: &str = ".stl, .obj, .ply";

/// Reads a surface, choosing the format by extension (`.stl`, `.obj`, `.ply`).
pub fn read_surface(path: &Path) -> Result<TriSurface, IoError> {
    read_surface_with(path, &Limits::default())
}

/// [`read_surface`] within a memory budget ([`crate::limits`]).
pub fn read_surface_with(path: &Path, limits: &Limits) -> Result<TriSurface, IoError> {
    let name = file_name_lower(path);
    if name.ends_with(".stl") {
        read_stl_with(path, limits)
    } else if name.ends_with(".obj") {
        read_obj_with(path, limits)
    } else if name.ends_with(".ply") {
        read_ply_with(path, limits)
    } else {
        Err(IoError::UnknownFormat { path: path.to_path_buf(), expected: EXPECTED })
    }
}

/// Every reader refuses a file without a single (non-degenerate) triangle.
fn nonempty(path: &Path, s: TriSurface) -> Result<TriSurface, IoError> {
    if s.triangles.is_empty() {
        return Err(IoError::parse(path, None, "the file holds no triangle"));
    }
    Ok(s)
}

/// Writes a surface, choosing the format by extension (`.stl` is written binary).
pub fn write_surface(path: &Path, s: &TriSurface) -> Result<(), IoError> {
    let name = file_name_lower(path);
    if name.ends_with(".stl") {
        write_stl(path, s, true)
    } else if name.ends_with(".obj") {
        write_obj(path, s)
    } else if name.ends_with(".ply") {
        write_ply(path, s)
    } else {
        Err(IoError::UnknownFormat { path: path.to_path_buf(), expected: EXPECTED })
    }
}

/// What the file [`write_surface`] writes at `path` does not keep of `s`, one sentence
/// each, for a converter to warn about; empty when reading it back gives `s`.
pub fn conversion_losses(path: &Path, s: &TriSurface) -> Vec<String> {
    let name = file_name_lower(path);
    let mut out = Vec::new();
    if s.vertex_node.is_some() || s.face_source.is_some() {
        out.push(
            "the surface's link to its volume mesh (the node of each vertex, the cell face of each triangle) is \
             not stored"
                .to_string(),
        );
    }
    if name.ends_with(".stl") {
        if s.vertices.iter().flatten().any(|&x| x as f32 as f64 != x) {
            out.push("binary STL rounds coordinates to 32-bit floats".to_string());
        }
        // STL repeats every corner; reading merges equal coordinates in order of first use
        let mut m = Merger::new();
        (0..s.triangles.len()).for_each(|t| m.triangle(s.corners(t).map(|p| p.map(|x| x as f32 as f64))));
        let same = m.dropped == 0 && m.surface.vertices.len() == s.vertices.len() && m.surface.triangles == s.triangles;
        if !same {
            out.push(
                "STL stores no vertices: reading it back merges corners with equal coordinates, numbered in order of \
                 first use, and drops unused vertices and triangles that collapse"
                    .to_string(),
            );
        }
    }
    out
}

/// Refuses a file with nothing but white space in it.
fn check_nonempty(path: &Path, b: &[u8]) -> Result<(), IoError> {
    if b.iter().all(|c| c.is_ascii_whitespace()) {
        return Err(IoError::parse(path, None, "the file is empty"));
    }
    Ok(())
}

/// Decodes a surface held in memory as if it were the file `path` (the extension picks
/// the format), within `limits`: what [`read_surface_with`] does after reading the file.
pub fn surface_from_bytes(path: &Path, bytes: &[u8], limits: &Limits) -> Result<TriSurface, IoError> {
    let name = file_name_lower(path);
    if name.ends_with(".stl") {
        stl_from_bytes(path, bytes, limits)
    } else if name.ends_with(".obj") {
        obj_from_bytes(path, bytes, limits)
    } else if name.ends_with(".ply") {
        ply_from_bytes(path, bytes, limits)
    } else {
        Err(IoError::UnknownFormat { path: path.to_path_buf(), expected: EXPECTED })
    }
}

fn check_before_write(path: &Path, s: &TriSurface) -> Result<(), IoError> {
    s.validate().map_err(|source| IoError::Invalid { path: path.to_path_buf(), source })
}

// ---------------------------------------------------------------------------------------
// STL
// ---------------------------------------------------------------------------------------

/// Merges exactly identical corners into shared vertices, in order of first appearance.
struct Merger {
    map: HashMap<[u64; 3], u32>,
    surface: TriSurface,
    dropped: usize,
}

impl Merger {
    fn new() -> Self {
        Merger { map: HashMap::new(), surface: TriSurface::default(), dropped: 0 }
    }
    fn vertex(&mut self, p: [f64; 3]) -> u32 {
        // + 0.0 turns -0.0 into 0.0 so that both merge
        let key = p.map(|x| (x + 0.0).to_bits());
        let s = &mut self.surface;
        *self.map.entry(key).or_insert_with(|| {
            s.vertices.push(p.map(|x| x + 0.0));
            (s.vertices.len() - 1) as u32
        })
    }
    fn triangle(&mut self, c: [[f64; 3]; 3]) {
        let t = c.map(|p| self.vertex(p));
        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
            self.dropped += 1;
        } else {
            self.surface.triangles.push(t);
        }
    }
    fn finish(self, path: &Path) -> TriSurface {
        if self.dropped > 0 {
            tracing::warn!("{}: dropped {} degenerate triangles (a repeated corner)", path.display(), self.dropped);
        }
        self.surface
    }
}

/// Reads a binary or ASCII STL file, merging identical corners (see the module docs).
pub fn read_stl(path: &Path) -> Result<TriSurface, IoError> {
    read_stl_with(path, &Limits::default())
}

/// Memory per triangle read from STL, with its share of the merged vertices and of the
/// merging table (a closed surface has half as many vertices as triangles).
const STL_BYTES_PER_TRIANGLE: u64 = 100;

/// [`read_stl`] within a memory budget.
pub fn read_stl_with(path: &Path, limits: &Limits) -> Result<TriSurface, IoError> {
    stl_from_bytes(path, &crate::limits::read_file(path, limits)?, limits)
}

/// [`read_stl_with`] of bytes held in memory; `path` names them in errors.
pub fn stl_from_bytes(path: &Path, b: &[u8], limits: &Limits) -> Result<TriSurface, IoError> {
    check_nonempty(path, b)?;
    let start = b.iter().position(|c| !c.is_ascii_whitespace()).unwrap_or(0);
    let ascii = b[start..].len() >= 5 && b[start..start + 5].eq_ignore_ascii_case(b"solid");
    if b.len() >= 84 {
        let n = u32::from_le_bytes([b[80], b[81], b[82], b[83]]) as u64;
        let binary = 84 + 50 * n == b.len() as u64;
        if binary || !ascii {
            // the count of a binary header is a claim like any other
            limits.check_items(
                path,
                &format!("the binary STL ({n} triangles in its header)"),
                n,
                STL_BYTES_PER_TRIANGLE,
            )?;
        }
        if binary {
            return nonempty(path, read_stl_binary(path, b, n as usize)?);
        }
    }
    if ascii {
        // a facet is at least 7 lines: count them by their "vertex" keywords
        let corners = b.windows(6).filter(|w| w.eq_ignore_ascii_case(b"vertex")).count() as u64;
        let what = format!("the ASCII STL ({} facets)", corners / 3);
        limits.check_items(path, &what, corners / 3, STL_BYTES_PER_TRIANGLE)?;
        return nonempty(path, read_stl_ascii(path, b)?);
    }
    if b.len() >= 84 {
        let n = u32::from_le_bytes([b[80], b[81], b[82], b[83]]) as u64;
        return Err(IoError::parse(
            path,
            None,
            format!(
                "not a valid STL file: as binary STL its header announces {n} triangles ({} bytes), but the file \
                 has {} bytes (truncated?), and it does not start with 'solid' as ASCII STL does",
                84 + 50 * n,
                b.len()
            ),
        ));
    }
    Err(IoError::parse(
        path,
        None,
        format!("not an STL file: {} bytes, shorter than a binary STL header and not starting with 'solid'", b.len()),
    ))
}

fn read_stl_binary(path: &Path, b: &[u8], n: usize) -> Result<TriSurface, IoError> {
    let mut m = Merger::new();
    m.surface.triangles.reserve(n);
    for t in 0..n {
        let rec = &b[84 + 50 * t..84 + 50 * (t + 1)];
        let f = |k: usize| f32::from_le_bytes([rec[4 * k], rec[4 * k + 1], rec[4 * k + 2], rec[4 * k + 3]]) as f64;
        let c = [0, 1, 2].map(|v| [f(3 + 3 * v), f(4 + 3 * v), f(5 + 3 * v)]);
        if let Some(v) = c.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
            return Err(IoError::parse(
                path,
                None,
                format!("facet {t}, corner {v} has a non-finite coordinate {:?}", c[v]),
            ));
        }
        m.triangle(c);
    }
    Ok(m.finish(path))
}

fn read_stl_ascii(path: &Path, b: &[u8]) -> Result<TriSurface, IoError> {
    let text = String::from_utf8_lossy(b);
    let mut m = Merger::new();
    let mut corners: Vec<[f64; 3]> = Vec::with_capacity(3);
    let mut facet = 0usize;
    let mut in_solid = false;
    let mut in_facet = false;
    let mut last_line = 0;
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        last_line = ln;
        let mut tok = line.split_whitespace();
        let Some(kw) = tok.next() else { continue };
        let err = |msg: String| IoError::parse(path, Some(ln), msg);
        match kw.to_ascii_lowercase().as_str() {
            "solid" if !in_solid => in_solid = true,
            "endsolid" if in_solid && !in_facet => in_solid = false,
            "facet" if in_solid && !in_facet => {
                in_facet = true;
                corners.clear();
            }
            "outer" | "endloop" if in_facet => {}
            "vertex" if in_facet => {
                let mut p = [0.0f64; 3];
                for (a, x) in p.iter_mut().enumerate() {
                    let t = tok
                        .next()
                        .ok_or_else(|| err(format!("facet {facet}: vertex has {a} coordinates, expected 3")))?;
                    *x = t.parse().map_err(|_| err(format!("facet {facet}: {t:?} is not a number")))?;
                }
                if !p.iter().all(|x| x.is_finite()) {
                    return Err(err(format!(
                        "facet {facet}, corner {} has a non-finite coordinate {p:?}",
                        corners.len()
                    )));
                }
                if corners.len() == 3 {
                    return Err(err(format!("facet {facet} has more than 3 vertices; STL facets are triangles")));
                }
                corners.push(p);
            }
            "endfacet" if in_facet => {
                if corners.len() != 3 {
                    return Err(err(format!("facet {facet} has {} vertices, expected 3", corners.len())));
                }
                m.triangle([corners[0], corners[1], corners[2]]);
                facet += 1;
                in_facet = false;
            }
            other => {
                let ctx = if in_facet {
                    "inside a facet"
                } else if in_solid {
                    "inside a solid"
                } else {
                    "outside a solid"
                };
                return Err(err(format!("unexpected {other:?} {ctx} (ASCII STL: solid / facet normal / outer loop / vertex ×3 / endloop / endfacet / endsolid)")));
            }
        }
    }
    if in_solid || in_facet {
        return Err(IoError::parse(
            path,
            Some(last_line),
            "the file ends inside a solid (missing endsolid: truncated?)",
        ));
    }
    Ok(m.finish(path))
}

fn normal(c: [[f64; 3]; 3]) -> [f64; 3] {
    use calcmesh_mesh::quality::{cross, norm, sub};
    let n = cross(sub(c[1], c[0]), sub(c[2], c[0]));
    let l = norm(n);
    if l > 0.0 && l.is_finite() {
        n.map(|x| x / l)
    } else {
        [0.0; 3]
    }
}

/// Writes an STL file: binary (coordinates rounded to `f32`) or ASCII (exact).
pub fn write_stl(path: &Path, s: &TriSurface, binary: bool) -> Result<(), IoError> {
    check_before_write(path, s)?;
    if s.triangles.len() > u32::MAX as usize {
        return Err(IoError::unsupported(path, "binary STL holds at most 2^32 - 1 triangles"));
    }
    atomic::write_atomic(path, |w| if binary { stl_binary(w, s) } else { stl_ascii(w, s) })
}

fn stl_binary(w: &mut dyn Write, s: &TriSurface) -> io::Result<()> {
    let mut header = [b' '; 80];
    let h = format!("calcmesh {} binary STL", env!("CARGO_PKG_VERSION"));
    header[..h.len()].copy_from_slice(h.as_bytes());
    w.write_all(&header)?;
    w.write_all(&(s.triangles.len() as u32).to_le_bytes())?;
    let mut rec = Vec::with_capacity(50 * 1024);
    for t in 0..s.triangles.len() {
        let c = s.corners(t);
        for x in normal(c).into_iter().chain(c.into_iter().flatten()) {
            rec.extend_from_slice(&(x as f32).to_le_bytes());
        }
        rec.extend_from_slice(&[0, 0]);
        if rec.len() >= 50 * 1000 {
            w.write_all(&rec)?;
            rec.clear();
        }
    }
    w.write_all(&rec)
}

fn stl_ascii(w: &mut dyn Write, s: &TriSurface) -> io::Result<()> {
    writeln!(w, "solid calcmesh")?;
    for t in 0..s.triangles.len() {
        let c = s.corners(t);
        let n = normal(c);
        writeln!(w, "  facet normal {} {} {}", fmt_f64(n[0]), fmt_f64(n[1]), fmt_f64(n[2]))?;
        writeln!(w, "    outer loop")?;
        for p in c {
            writeln!(w, "      vertex {} {} {}", fmt_f64(p[0]), fmt_f64(p[1]), fmt_f64(p[2]))?;
        }
        writeln!(w, "    endloop\n  endfacet")?;
    }
    writeln!(w, "endsolid calcmesh")
}

// ---------------------------------------------------------------------------------------
// OBJ
// ---------------------------------------------------------------------------------------

/// Writes a Wavefront OBJ file (`v` and `f` lines, exact decimal coordinates).
pub fn write_obj(path: &Path, s: &TriSurface) -> Result<(), IoError> {
    check_before_write(path, s)?;
    atomic::write_atomic(path, |w| {
        writeln!(
            w,
            "# calcmesh {}: {} vertices, {} triangles",
            env!("CARGO_PKG_VERSION"),
            s.vertices.len(),
            s.triangles.len()
        )?;
        for p in &s.vertices {
            writeln!(w, "v {} {} {}", fmt_f64(p[0]), fmt_f64(p[1]), fmt_f64(p[2]))?;
        }
        for t in &s.triangles {
            writeln!(w, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1)?;
        }
        Ok(())
    })
}

/// Reads the vertices and faces of an OBJ file (see the module docs).
pub fn read_obj(path: &Path) -> Result<TriSurface, IoError> {
    read_obj_with(path, &Limits::default())
}

/// Memory per OBJ vertex (its coordinates) and per triangle (its indices and the line it
/// came from), checked against the budget before the file is parsed.
const OBJ_BYTES_PER_VERTEX: u64 = 24;
const OBJ_BYTES_PER_TRIANGLE: u64 = 16;

/// [`read_obj`] within a memory budget.
pub fn read_obj_with(path: &Path, limits: &Limits) -> Result<TriSurface, IoError> {
    obj_from_bytes(path, &crate::limits::read_file(path, limits)?, limits)
}

/// [`read_obj_with`] of bytes held in memory; `path` names them in errors.
pub fn obj_from_bytes(path: &Path, b: &[u8], limits: &Limits) -> Result<TriSurface, IoError> {
    check_nonempty(path, b)?;
    let text = String::from_utf8_lossy(b);
    // what the parse will hold: one vertex per `v` line, n - 2 triangles per `f` line of n
    let (mut nv, mut nt) = (0u64, 0u64);
    for line in text.lines() {
        let mut tok = line.split_whitespace();
        match tok.next() {
            Some("v") => nv += 1,
            Some("f") => nt += (tok.count() as u64).saturating_sub(2),
            _ => {}
        }
    }
    let bytes = nv.saturating_mul(OBJ_BYTES_PER_VERTEX).saturating_add(nt.saturating_mul(OBJ_BYTES_PER_TRIANGLE));
    limits.check(path, &format!("the OBJ mesh ({nv} vertices, {nt} triangles)"), bytes)?;
    let mut s = TriSurface::default();
    s.vertices.reserve(nv as usize);
    s.triangles.reserve(nt as usize);
    // 1-based line of each triangle, to name a face whose vertex turns out to be missing
    let mut lines: Vec<u32> = Vec::with_capacity(nt as usize);
    let mut idx: Vec<u32> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let err = |msg: String| IoError::parse(path, Some(ln), msg);
        let mut tok = line.split_whitespace();
        match tok.next() {
            Some("v") => {
                let mut p = [0.0f64; 3];
                for (a, x) in p.iter_mut().enumerate() {
                    let t = tok.next().ok_or_else(|| {
                        err(format!("vertex {} has {a} coordinates, expected 3", s.vertices.len() + 1))
                    })?;
                    *x = t
                        .parse()
                        .map_err(|_| err(format!("vertex {}: {t:?} is not a number", s.vertices.len() + 1)))?;
                }
                if !p.iter().all(|x| x.is_finite()) {
                    return Err(err(format!("vertex {} has a non-finite coordinate {p:?}", s.vertices.len() + 1)));
                }
                s.vertices.push(p);
            }
            Some("f") => {
                idx.clear();
                // relative indices count from the vertices defined so far
                let nv = s.vertices.len() as i64;
                for t in tok {
                    let k = t.split('/').next().unwrap_or("");
                    let k = k.parse::<i64>().map_err(|_| err(format!("face index {t:?} is not an integer")))?;
                    let k = if k < 0 { nv + k + 1 } else { k };
                    if k < 1 || k > u32::MAX as i64 {
                        return Err(err(format!("face refers to vertex {k}, but vertices are numbered from 1")));
                    }
                    idx.push((k - 1) as u32);
                }
                if idx.len() < 3 {
                    return Err(err(format!("a face needs at least 3 vertices, found {}", idx.len())));
                }
                for j in 1..idx.len() - 1 {
                    s.triangles.push([idx[0], idx[j], idx[j + 1]]);
                    lines.push(ln.min(u32::MAX as usize) as u32);
                }
            }
            _ => {}
        }
    }
    let nv = s.vertices.len();
    if let Some(t) = s.triangles.iter().position(|t| t.iter().any(|&k| k as usize >= nv)) {
        let k = s.triangles[t].iter().map(|&k| k as u64 + 1).max().unwrap_or(0);
        return Err(IoError::parse(
            path,
            Some(lines[t] as usize),
            format!("face refers to vertex {k}, but there are {nv} vertices (1-based)"),
        ));
    }
    s.validate().map_err(|source| IoError::Invalid { path: path.to_path_buf(), source })?;
    nonempty(path, s)
}

// ---------------------------------------------------------------------------------------
// PLY
// ---------------------------------------------------------------------------------------

/// Writes a binary little-endian PLY file with `double` coordinates.
pub fn write_ply(path: &Path, s: &TriSurface) -> Result<(), IoError> {
    check_before_write(path, s)?;
    if s.vertices.len() > i32::MAX as usize {
        return Err(IoError::unsupported(path, "PLY int face indices hold at most 2^31 - 1 vertices"));
    }
    atomic::write_atomic(path, |w| {
        write!(
            w,
            "ply\nformat binary_little_endian 1.0\ncomment calcmesh {}\nelement vertex {}\nproperty double x\n\
             property double y\nproperty double z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            env!("CARGO_PKG_VERSION"),
            s.vertices.len(),
            s.triangles.len()
        )?;
        put_all(w, 3 * s.vertices.len(), |i| s.vertices[i / 3][i % 3].to_le_bytes())?;
        put_all(w, s.triangles.len(), |t| {
            let mut r = [0u8; 13];
            r[0] = 3;
            for k in 0..3 {
                r[1 + 4 * k..5 + 4 * k].copy_from_slice(&(s.triangles[t][k] as i32).to_le_bytes());
            }
            r
        })
    })
}

#[derive(Clone, Copy, PartialEq)]
enum PlyType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyType {
    fn parse(s: &str) -> Option<PlyType> {
        Some(match s {
            "char" | "int8" => PlyType::I8,
            "uchar" | "uint8" => PlyType::U8,
            "short" | "int16" => PlyType::I16,
            "ushort" | "uint16" => PlyType::U16,
            "int" | "int32" => PlyType::I32,
            "uint" | "uint32" => PlyType::U32,
            "float" | "float32" => PlyType::F32,
            "double" | "float64" => PlyType::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            PlyType::I8 | PlyType::U8 => 1,
            PlyType::I16 | PlyType::U16 => 2,
            PlyType::I32 | PlyType::U32 | PlyType::F32 => 4,
            PlyType::F64 => 8,
        }
    }
}

enum PlyProp {
    Scalar(String, PlyType),
    List(String, PlyType, PlyType),
}

struct PlyElement {
    name: String,
    count: u64,
    props: Vec<PlyProp>,
}

/// Reads values one after another from the body of a PLY file.
struct PlyBody<'a> {
    b: &'a [u8],
    pos: usize,
    /// None for ASCII, Some(big_endian) for binary.
    binary: Option<bool>,
}

impl PlyBody<'_> {
    fn value(&mut self, t: PlyType) -> Result<f64, String> {
        match self.binary {
            None => {
                while self.pos < self.b.len() && self.b[self.pos].is_ascii_whitespace() {
                    self.pos += 1;
                }
                let s = self.pos;
                while self.pos < self.b.len() && !self.b[self.pos].is_ascii_whitespace() {
                    self.pos += 1;
                }
                if s == self.pos {
                    return Err("the file ends early (truncated?)".into());
                }
                let tok = String::from_utf8_lossy(&self.b[s..self.pos]);
                tok.parse::<f64>().map_err(|_| format!("{tok:?} is not a number"))
            }
            Some(big) => {
                let n = t.size();
                let r = self.b.get(self.pos..self.pos + n).ok_or("the file ends early (truncated?)")?;
                self.pos += n;
                let mut a = [0u8; 8];
                a[..n].copy_from_slice(r);
                if big {
                    a[..n].reverse();
                }
                Ok(match t {
                    PlyType::I8 => a[0] as i8 as f64,
                    PlyType::U8 => a[0] as f64,
                    PlyType::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
                    PlyType::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
                    PlyType::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                    PlyType::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                    PlyType::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                    PlyType::F64 => f64::from_le_bytes(a),
                })
            }
        }
    }
}

/// Reads the vertices and faces of a PLY file (see the module docs).
pub fn read_ply(path: &Path) -> Result<TriSurface, IoError> {
    read_ply_with(path, &Limits::default())
}

/// [`read_ply`] within a memory budget.
pub fn read_ply_with(path: &Path, limits: &Limits) -> Result<TriSurface, IoError> {
    ply_from_bytes(path, &crate::limits::read_file(path, limits)?, limits)
}

/// [`read_ply_with`] of bytes held in memory; `path` names them in errors.
pub fn ply_from_bytes(path: &Path, b: &[u8], limits: &Limits) -> Result<TriSurface, IoError> {
    check_nonempty(path, b)?;
    let (binary, elements, body_start) = ply_header(path, b)?;
    // what the counts of the header claim: 24 bytes per vertex, 12 per face (a triangle)
    for e in &elements {
        let each = match e.name.as_str() {
            "vertex" => 24,
            "face" => 12,
            _ => 0,
        };
        limits.check_items(path, &format!("PLY element {} ({} entries)", e.name, e.count), e.count, each)?;
    }
    let mut body = PlyBody { b, pos: body_start, binary };
    let mut s = TriSurface::default();
    let mut saw_vertex = false;
    for e in &elements {
        saw_vertex |= e.name == "vertex";
        read_ply_element(path, &mut body, e, &mut s)?;
    }
    if !saw_vertex {
        return Err(IoError::parse(path, None, "PLY file has no vertex element"));
    }
    s.validate().map_err(|source| IoError::Invalid { path: path.to_path_buf(), source })?;
    nonempty(path, s)
}

/// The PLY header up to `end_header`: the body's encoding (`None` for ASCII,
/// `Some(big_endian)` for binary), its elements, and the offset where the body starts.
fn ply_header(path: &Path, b: &[u8]) -> Result<(Option<bool>, Vec<PlyElement>, usize), IoError> {
    let herr = |ln: usize, m: String| IoError::parse(path, Some(ln), m);
    let hend = b
        .windows(10)
        .position(|w| w == b"end_header")
        .ok_or_else(|| IoError::parse(path, None, "not a PLY file: no end_header line"))?;
    let mut body_start = hend + 10;
    while body_start < b.len() && b[body_start] != b'\n' {
        body_start += 1;
    }
    body_start = (body_start + 1).min(b.len());
    let header = String::from_utf8_lossy(&b[..hend]);
    let mut lines = header.lines().enumerate();
    match lines.next() {
        Some((_, l)) if l.trim() == "ply" => {}
        _ => return Err(herr(1, "not a PLY file: the first line must be 'ply'".into())),
    }
    let mut binary = None;
    let mut format_seen = false;
    let mut elements: Vec<PlyElement> = Vec::new();
    for (i, l) in lines {
        let ln = i + 1;
        let t: Vec<&str> = l.split_whitespace().collect();
        match t.first().copied() {
            None | Some("comment") | Some("obj_info") => {}
            Some("format") => {
                binary = match t.get(1).copied() {
                    Some("ascii") => None,
                    Some("binary_little_endian") => Some(false),
                    Some("binary_big_endian") => Some(true),
                    other => return Err(herr(ln, format!("unknown PLY format {other:?}"))),
                };
                format_seen = true;
            }
            Some("element") => {
                let count =
                    t.get(2).and_then(|c| c.parse().ok()).ok_or_else(|| herr(ln, format!("bad element line {l:?}")))?;
                elements.push(PlyElement { name: t.get(1).unwrap_or(&"").to_string(), count, props: Vec::new() });
            }
            Some("property") => {
                let e = elements.last_mut().ok_or_else(|| herr(ln, "property before any element".into()))?;
                let bad = || herr(ln, format!("bad property line {l:?}"));
                if t.get(1) == Some(&"list") {
                    let ct = t.get(2).and_then(|s| PlyType::parse(s)).ok_or_else(bad)?;
                    let it = t.get(3).and_then(|s| PlyType::parse(s)).ok_or_else(bad)?;
                    e.props.push(PlyProp::List(t.get(4).ok_or_else(bad)?.to_string(), ct, it));
                } else {
                    let ty = t.get(1).and_then(|s| PlyType::parse(s)).ok_or_else(bad)?;
                    e.props.push(PlyProp::Scalar(t.get(2).ok_or_else(bad)?.to_string(), ty));
                }
            }
            Some(other) => return Err(herr(ln, format!("unknown PLY header line {other:?}"))),
        }
    }
    if !format_seen {
        return Err(herr(2, "PLY header has no format line".into()));
    }
    Ok((binary, elements, body_start))
}

/// The `e.count` entries of element `e`: vertices (their `x`, `y`, `z`) and faces (their
/// `vertex_indices`, fanned into triangles) go into `s`, other data is skipped.
fn read_ply_element(path: &Path, body: &mut PlyBody<'_>, e: &PlyElement, s: &mut TriSurface) -> Result<(), IoError> {
    let is_vertex = e.name == "vertex";
    let is_face = e.name == "face";
    let xyz: Vec<Option<usize>> = ["x", "y", "z"]
        .iter()
        .map(|n| e.props.iter().position(|p| matches!(p, PlyProp::Scalar(m, _) if m == n)))
        .collect();
    if is_vertex && xyz.iter().any(|x| x.is_none()) {
        return Err(IoError::parse(path, None, "PLY vertex element lacks x, y or z"));
    }
    let b = body.b;
    let remaining = b.len().saturating_sub(body.pos);
    if e.props.is_empty() {
        // no data to read: nothing to loop over, however many the header claims
        return Ok(());
    }
    if e.count > remaining as u64 {
        return Err(IoError::parse(
            path,
            None,
            format!("PLY element {} claims {} entries, but only {remaining} bytes follow", e.name, e.count),
        ));
    }
    if is_vertex {
        s.vertices.reserve((e.count as usize).min(remaining / 3 + 1));
    }
    for k in 0..e.count {
        let mut p = [0.0f64; 3];
        for (j, prop) in e.props.iter().enumerate() {
            let ctx = |m: String| IoError::parse(path, None, format!("PLY {} {k}: {m}", e.name));
            match prop {
                PlyProp::Scalar(_, t) => {
                    let v = body.value(*t).map_err(ctx)?;
                    if is_vertex {
                        if let Some(a) = xyz.iter().position(|&x| x == Some(j)) {
                            p[a] = v;
                        }
                    }
                }
                PlyProp::List(name, ct, it) => {
                    let n = body.value(*ct).map_err(ctx)?;
                    if !(0.0..=1e6).contains(&n) || n.fract() != 0.0 {
                        return Err(ctx(format!("bad list length {n}")));
                    }
                    // a list cannot hold more values than the bytes left
                    let mut idx = Vec::with_capacity((n as usize).min(b.len() - body.pos.min(b.len())));
                    for _ in 0..n as usize {
                        idx.push(body.value(*it).map_err(ctx)?);
                    }
                    if is_face && (name == "vertex_indices" || name == "vertex_index") {
                        if idx.len() < 3 {
                            return Err(ctx(format!("a face needs at least 3 vertices, found {}", idx.len())));
                        }
                        let mut f = Vec::with_capacity(idx.len());
                        for &v in &idx {
                            if v < 0.0 || v.fract() != 0.0 || v >= u32::MAX as f64 {
                                return Err(ctx(format!("bad vertex index {v}")));
                            }
                            f.push(v as u32);
                        }
                        for j in 1..f.len() - 1 {
                            s.triangles.push([f[0], f[j], f[j + 1]]);
                        }
                    }
                }
            }
        }
        if is_vertex {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(IoError::parse(path, None, format!("PLY vertex {k} has a non-finite coordinate {p:?}")));
            }
            s.vertices.push(p);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merger_joins_exact_duplicates_and_signed_zeros_only() {
        let mut m = Merger::new();
        m.triangle([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        m.triangle([[-0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 1e-300]]);
        m.triangle([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        let s = m.finish(Path::new("t.stl"));
        assert_eq!(s.vertices.len(), 4);
        assert_eq!(s.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    }
}
