//! Legacy VTK files (`.vtk`, `DATASET UNSTRUCTURED_GRID`): reader and writer.
//!
//! # What is read
//!
//! `ASCII` and `BINARY` (big-endian, as the format prescribes) files of any version with
//! `POINTS`, `CELLS` in the classic form (`CELLS n size` followed by `count i0 i1 ...`
//! per cell) and in the version-5.1 form (`CELLS nOffsets nConn` followed by `OFFSETS` and
//! `CONNECTIVITY` arrays), `CELL_TYPES`, and `POINT_DATA` / `CELL_DATA` with `SCALARS`
//! (with or without `LOOKUP_TABLE`), `FIELD`, `VECTORS`, `NORMALS`, `TENSORS`,
//! `TEXTURE_COORDINATES`, `COLOR_SCALARS`, `GLOBAL_IDS`, `PEDIGREE_IDS`; `METADATA` blocks
//! are skipped; a dataset-level `FIELD` holds field data. Array names are decoded from
//! VTK's `%XX` escapes. `long` / `unsigned_long` are read as 64-bit (what VTK writes on
//! Linux and macOS, and what meshio assumes).
//!
//! Cell kinds, the wedge node order (both orders read, decided per file by the sign of the
//! wedges' volumes) and the data scheme (`node_id`, `element_id`, `part`, `elset:NAME`,
//! `nset:NAME`, and the field data `part:NAME` and `surface:NAME`) are those of
//! [`crate::vtk_scheme`]; the same rules give defaults for files without them. Every count
//! of the file (`POINTS n`, `CELLS n size`, `CELL_TYPES n`, the values of a kept or ASCII
//! array) is checked against the memory budget ([`crate::limits`]) before it is read.
//!
//! # What is written
//!
//! Version 5.1 (`OFFSETS` / `CONNECTIVITY` as `vtktypeint64`), readable by VTK ≥ 9,
//! ParaView ≥ 5.9 and meshio. Points are `double`; in ASCII they are printed with the
//! shortest decimal that reads back to the same `f64`, so both encodings round-trip
//! coordinates bit for bit. Binary is big-endian. Every integer array (ids, `part`, set
//! flags, part names, surfaces) is `vtktypeint64`, the one integer type that VTK's legacy
//! reader and meshio both read correctly; names are `%XX`-escaped. Wedges are in calcmesh's
//! (VTK ≥ 9.7) node order, see [`crate::vtk_scheme`]. The part names and surfaces are a
//! dataset-level `FIELD FieldData`: VTK and ParaView read them, meshio 5.3.5 skips them
//! (it reads them from `.vtu`). For big meshes prefer `.vtu`.

use crate::encode::{fmt_f64, put_all};
use crate::limits::Limits;
use crate::vtk_scheme::{
    build_mesh, check_point_index, kind_of_vtk_type, scheme_arrays, vtk_cell_type, vtk_type_name, wanted_cell_array,
    wanted_field_array, wanted_point_array, RawGrid, SchemeArray, SchemeArrays, SchemeData, BYTES_PER_CELL,
    BYTES_PER_POINT, SURFACE_PREFIX,
};
use crate::vtk_values::{check_nonempty, line_of, parse_ascii_values, DType, Values};
use crate::{atomic, IoError};
use calcmesh_mesh::VolumeMesh;
use std::io::{self, Write};
use std::path::Path;

/// Reads a legacy `.vtk` unstructured grid (ASCII or binary).
pub fn read_vtk(path: &Path) -> Result<VolumeMesh, IoError> {
    read_vtk_with(path, &Limits::default())
}

/// [`read_vtk`] within a memory budget.
pub fn read_vtk_with(path: &Path, limits: &Limits) -> Result<VolumeMesh, IoError> {
    vtk_from_bytes(path, &crate::limits::read_file(path, limits)?, limits)
}

/// [`read_vtk_with`] of bytes held in memory; `path` names them in errors.
pub fn vtk_from_bytes(path: &Path, bytes: &[u8], limits: &Limits) -> Result<VolumeMesh, IoError> {
    check_nonempty(path, bytes)?;
    let grid = Reader::new(path, bytes, limits).read()?;
    build_mesh(path, grid)
}

/// Writes a legacy `.vtk` unstructured grid, ASCII or big-endian binary, version 5.1.
pub fn write_vtk(path: &Path, mesh: &VolumeMesh, binary: bool) -> Result<(), IoError> {
    let a = scheme_arrays(path, mesh)?;
    atomic::write_atomic(path, |w| write_body(w, mesh, &a, binary))
}

/// What a legacy `.vtk` written from `mesh` does not keep, or keeps in a way some readers
/// take differently, one sentence each, for a converter to warn about: what
/// [`crate::vtk_scheme::conversion_losses`] says, and that meshio does not read the surfaces.
pub fn conversion_losses(mesh: &VolumeMesh) -> Vec<String> {
    let mut out = crate::vtk_scheme::conversion_losses(mesh);
    if !mesh.surfaces.is_empty() {
        let names: Vec<&str> = mesh.surfaces.iter().map(|s| s.name.as_str()).collect();
        out.push(format!(
            "surfaces {}: written as dataset-level FIELD arrays, which VTK, ParaView and calcmesh read and meshio \
             5.3.5 skips (write .vtu for meshio)",
            names.join(", ")
        ));
    }
    out
}

/// VTK's escaping of array names: bytes outside `!`..`~` and `%` become `%XX`.
fn encode_name(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for &b in s.as_bytes() {
        if b <= b' ' || b > b'~' || b == b'%' {
            o.push_str(&format!("%{b:02X}"));
        } else {
            o.push(b as char);
        }
    }
    o
}

fn decode_name(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            let hex = |c: u8| (c as char).to_digit(16);
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// A legacy type name: a numeric type, `bit`, or a string type.
enum LType {
    Num(DType),
    Bit,
    Str,
}

fn legacy_type(s: &str) -> Option<LType> {
    Some(LType::Num(match s.to_ascii_lowercase().as_str() {
        "bit" => return Some(LType::Bit),
        "string" | "utf8_string" => return Some(LType::Str),
        "unsigned_char" | "vtktypeuint8" => DType::U8,
        "char" | "signed_char" | "vtktypeint8" => DType::I8,
        "unsigned_short" | "vtktypeuint16" => DType::U16,
        "short" | "vtktypeint16" => DType::I16,
        "unsigned_int" | "vtktypeuint32" => DType::U32,
        "int" | "vtktypeint32" => DType::I32,
        "unsigned_long" | "vtktypeuint64" | "unsigned_long_long" => DType::U64,
        "long" | "vtktypeint64" | "vtkidtype" | "long_long" => DType::I64,
        "float" | "vtktypefloat32" => DType::F32,
        "double" | "vtktypefloat64" => DType::F64,
        _ => return None,
    }))
}

#[derive(Clone, Copy, PartialEq)]
enum Active {
    None,
    Point(usize),
    Cell(usize),
}

/// What the sections read so far hold.
struct Sections {
    g: RawGrid,
    dataset: bool,
    points_read: bool,
    /// The position of the connectivity, the CSR offsets and the connectivity as read.
    cells: Option<(usize, Vec<u32>, Vec<i64>)>,
    types: Option<Vec<u8>>,
    /// The data section the attribute arrays belong to.
    active: Active,
}

struct Reader<'a> {
    path: &'a Path,
    b: &'a [u8],
    pos: usize,
    binary: bool,
    limits: &'a Limits,
}

impl<'a> Reader<'a> {
    fn new(path: &'a Path, b: &'a [u8], limits: &'a Limits) -> Self {
        Reader { path, b, pos: 0, binary: false, limits }
    }

    /// Refuses `count` items of `bytes_each` over the budget, before they are read.
    fn claim(&self, what: &str, count: usize, bytes_each: u64) -> Result<(), IoError> {
        self.limits.check_items(self.path, what, count as u64, bytes_each)
    }

    fn err(&self, at: usize, msg: impl Into<String>) -> IoError {
        IoError::parse(self.path, Some(line_of(self.b, at)), msg)
    }

    /// The next line as is (without its newline); `None` at the end of the file.
    fn raw_line(&mut self) -> Option<(usize, String)> {
        if self.pos >= self.b.len() {
            return None;
        }
        let start = self.pos;
        let end = self.b[start..].iter().position(|&c| c == b'\n').map_or(self.b.len(), |p| p + start);
        self.pos = (end + 1).min(self.b.len());
        let s = String::from_utf8_lossy(&self.b[start..end]);
        Some((start, s.trim_end_matches('\r').to_string()))
    }

    /// The next non-blank line, trimmed.
    fn next_line(&mut self) -> Option<(usize, String)> {
        while self.pos < self.b.len() && self.b[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        self.raw_line().map(|(s, l)| (s, l.trim().to_string()))
    }

    /// Consumes the next line if it starts with `keyword` (case-insensitive).
    fn take_line_if(&mut self, keyword: &str) -> Option<(usize, String)> {
        let save = self.pos;
        match self.next_line() {
            Some((s, l)) if l.split_whitespace().next().is_some_and(|k| k.eq_ignore_ascii_case(keyword)) => {
                Some((s, l))
            }
            _ => {
                self.pos = save;
                None
            }
        }
    }

    fn skip_metadata(&mut self) {
        while let Some((_, l)) = self.raw_line() {
            if l.trim().is_empty() {
                break;
            }
        }
    }

    /// Reads `count` values of `ty` (text or big-endian binary); `what` names them.
    fn values(&mut self, count: usize, ty: &LType, what: &str, at: usize) -> Result<Values<'a>, IoError> {
        let ty = match ty {
            LType::Num(t) => *t,
            LType::Bit => {
                if self.binary {
                    self.take_bytes(count.div_ceil(8), what, at)?;
                } else {
                    self.ascii(count, DType::U8, what, at)?;
                }
                return Ok(Values::I64(Vec::new()));
            }
            LType::Str => {
                if self.binary {
                    return Err(IoError::unsupported(self.path, format!("{what}: binary string arrays")));
                }
                for k in 0..count {
                    self.next_line()
                        .ok_or_else(|| self.err(at, format!("{what}: the file ends after {k} of {count} strings")))?;
                }
                return Ok(Values::I64(Vec::new()));
            }
        };
        if self.binary {
            let n = count.checked_mul(ty.size()).ok_or_else(|| self.err(at, format!("{what}: size overflows")))?;
            let bytes = self.take_bytes(n, what, at)?;
            Ok(Values::Bin { ty, big_endian: true, bytes: std::borrow::Cow::Borrowed(bytes) })
        } else {
            self.claim(&format!("{what} ({count} values)"), count, 8)?;
            self.ascii(count, ty, what, at)
        }
    }

    fn take_bytes(&mut self, n: usize, what: &str, at: usize) -> Result<&'a [u8], IoError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len()).ok_or_else(|| {
            self.err(at, format!("{what}: the file ends before its {n} bytes of binary data (truncated?)"))
        })?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn ascii(&mut self, count: usize, ty: DType, what: &str, at: usize) -> Result<Values<'a>, IoError> {
        let start = self.pos;
        let mut k = 0;
        let mut i = self.pos;
        let b = self.b;
        while k < count {
            while i < b.len() && b[i].is_ascii_whitespace() {
                i += 1;
            }
            if i >= b.len() {
                return Err(
                    self.err(at, format!("{what}: expected {count} values, the file ends after {k} (truncated?)"))
                );
            }
            while i < b.len() && !b[i].is_ascii_whitespace() {
                i += 1;
            }
            k += 1;
        }
        self.pos = i;
        parse_ascii_values(&b[start..i], ty, Some(count)).map_err(|m| self.err(at, format!("{what}: {m}")))
    }

    fn int_values(&mut self, count: usize, ty: &LType, what: &str, at: usize) -> Result<Vec<i64>, IoError> {
        self.claim(&format!("{what} ({count} values)"), count, 8)?;
        let v = self.values(count, ty, what, at)?;
        v.map_i64(|m| self.err(at, format!("{what}: {m}")), |_, x| Ok(x))
    }

    fn read(mut self) -> Result<RawGrid, IoError> {
        self.read_preamble()?;
        let mut s = Sections {
            g: RawGrid::default(),
            dataset: false,
            points_read: false,
            cells: None,
            types: None,
            active: Active::None,
        };
        while let Some((at, line)) = self.next_line() {
            self.section(&mut s, at, &line)?;
        }
        self.finish(s)
    }

    /// The version line, the title, and the `ASCII` / `BINARY` line.
    fn read_preamble(&mut self) -> Result<(), IoError> {
        let (_, l1) = self.raw_line().unwrap_or_default();
        if !l1.trim_start().starts_with("# vtk DataFile Version") {
            return Err(self.err(0, "not a legacy VTK file: the first line must be '# vtk DataFile Version x.y'"));
        }
        let title = self.raw_line();
        let (at, enc) = self.raw_line().ok_or_else(|| {
            let at = title.map_or(0, |t| t.0);
            self.err(at, "the file ends before its ASCII/BINARY line")
        })?;
        self.binary = match enc.trim().to_ascii_uppercase().as_str() {
            "ASCII" => false,
            "BINARY" => true,
            other => return Err(self.err(at, format!("line 3 must be ASCII or BINARY, found {other:?}"))),
        };
        Ok(())
    }

    /// One section, from its keyword line `line` at byte `at` through its data.
    fn section(&mut self, s: &mut Sections, at: usize, line: &str) -> Result<(), IoError> {
        let tok: Vec<&str> = line.split_whitespace().collect();
        // a line of white space other than ASCII's (a vertical tab) has no token
        let Some(first) = tok.first() else { return Ok(()) };
        let kw = first.to_ascii_uppercase();
        let num = |i: usize, what: &str| -> Result<usize, IoError> {
            tok.get(i)
                .and_then(|s| s.parse::<usize>().ok())
                .ok_or_else(|| self.err(at, format!("{}: expected {what} as item {} of {line:?}", tok[0], i + 1)))
        };
        let ltype = |i: usize| -> Result<LType, IoError> {
            let s = tok.get(i).copied().unwrap_or("");
            legacy_type(s).ok_or_else(|| self.err(at, format!("{}: unknown data type {s:?}", tok[0])))
        };
        let name = |i: usize| -> Result<String, IoError> {
            tok.get(i)
                .map(|s| decode_name(s))
                .ok_or_else(|| self.err(at, format!("{}: expected an array name", tok[0])))
        };
        let n_active = || -> Result<usize, IoError> {
            match s.active {
                Active::Point(n) | Active::Cell(n) => Ok(n),
                Active::None => Err(self.err(at, format!("{} before POINT_DATA or CELL_DATA", tok[0]))),
            }
        };
        match kw.as_str() {
            "DATASET" => {
                let t = tok.get(1).copied().unwrap_or("");
                if !t.eq_ignore_ascii_case("UNSTRUCTURED_GRID") {
                    return Err(IoError::unsupported(
                        self.path,
                        format!("DATASET {t}: calcmesh reads only UNSTRUCTURED_GRID legacy VTK files"),
                    ));
                }
                s.dataset = true;
            }
            "POINTS" => {
                let n = num(1, "the number of points")?;
                let ty = ltype(2)?;
                s.g.points = self.points(at, n, &ty)?;
                s.points_read = true;
            }
            "CELLS" => {
                let a = num(1, "the number of cells")?;
                let m = num(2, "the size")?;
                s.cells = Some(self.cells(at, a, m)?);
            }
            "CELL_TYPES" => {
                let n = num(1, "the number of cells")?;
                s.types = Some(self.cell_types(at, n)?);
            }
            "POINT_DATA" => {
                let n = num(1, "the number of points")?;
                if s.points_read && n != s.g.points.len() {
                    return Err(self.err(at, format!("POINT_DATA {n}: the file has {} points", s.g.points.len())));
                }
                s.active = Active::Point(n);
            }
            "CELL_DATA" => {
                let n = num(1, "the number of cells")?;
                if let Some(nc) = s.cells.as_ref().map(|c| c.1.len() - 1) {
                    if n != nc {
                        return Err(self.err(at, format!("CELL_DATA {n}: the file has {nc} cells")));
                    }
                }
                s.active = Active::Cell(n);
            }
            "METADATA" => self.skip_metadata(),
            "SCALARS" => {
                let nm = name(1)?;
                let ty = ltype(2)?;
                let ncomp = if tok.len() > 3 { num(3, "the number of components")? } else { 1 };
                let n = n_active()?;
                self.take_line_if("LOOKUP_TABLE");
                let count = n.checked_mul(ncomp).ok_or_else(|| self.err(at, "SCALARS: count overflows"))?;
                self.attribute(&mut s.g, s.active, nm, ncomp, count, &ty, at)?;
            }
            "VECTORS" | "NORMALS" | "TENSORS" | "TENSORS6" | "GLOBAL_IDS" | "PEDIGREE_IDS" => {
                let nm = name(1)?;
                let ty = ltype(2)?;
                let ncomp = match kw.as_str() {
                    "VECTORS" | "NORMALS" => 3,
                    "TENSORS" => 9,
                    "TENSORS6" => 6,
                    _ => 1,
                };
                let count = n_active()?.checked_mul(ncomp).ok_or_else(|| self.err(at, "count overflows"))?;
                self.attribute(&mut s.g, s.active, nm, ncomp, count, &ty, at)?;
            }
            "TEXTURE_COORDINATES" => {
                let dim = num(2, "the dimension")?;
                let ty = ltype(3)?;
                let count = n_active()?.checked_mul(dim).ok_or_else(|| self.err(at, "count overflows"))?;
                self.values(count, &ty, &kw, at)?;
            }
            "COLOR_SCALARS" | "LOOKUP_TABLE" => {
                let k = num(2, "a count")?;
                let count = if kw == "LOOKUP_TABLE" { k.checked_mul(4) } else { n_active()?.checked_mul(k) };
                let count = count.ok_or_else(|| self.err(at, "count overflows"))?;
                let ty = if self.binary { DType::U8 } else { DType::F32 };
                self.values(count, &LType::Num(ty), &kw, at)?;
            }
            "FIELD" => {
                let k = num(2, "the number of arrays")?;
                self.field(&mut s.g, s.active, at, k)?;
            }
            _ => {
                return Err(self.err(at, format!("unknown keyword {:?} (expected a legacy VTK section such as POINTS, CELLS, CELL_TYPES, POINT_DATA, CELL_DATA)", tok[0])));
            }
        }
        Ok(())
    }

    /// The `n` points of a `POINTS n type` section (`at` is its line).
    fn points(&mut self, at: usize, n: usize, ty: &LType) -> Result<Vec<[f64; 3]>, IoError> {
        self.claim(&format!("POINTS ({n} points)"), n, BYTES_PER_POINT + 24)?;
        if n >= u32::MAX as usize {
            return Err(IoError::unsupported(self.path, "more than 2^32 - 1 points"));
        }
        let count = n.checked_mul(3).ok_or_else(|| self.err(at, "POINTS: count overflows"))?;
        let v = self.values(count, ty, "POINTS", at)?;
        Ok(v.to_f64().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
    }

    /// The cells of a `CELLS a m` section (`at` is its line): the `OFFSETS` and
    /// `CONNECTIVITY` arrays of version 5.1 when they follow, else the classic list of
    /// `count i0 i1 ...`. Returns the position of the connectivity for messages, the CSR
    /// offsets and the connectivity as read.
    fn cells(&mut self, at: usize, a: usize, m: usize) -> Result<(usize, Vec<u32>, Vec<i64>), IoError> {
        self.claim(&format!("CELLS ({a} cells)"), a, BYTES_PER_CELL)?;
        self.claim(&format!("CELLS / CONNECTIVITY ({m} entries)"), m, 16)?;
        if let Some((oat, oline)) = self.take_line_if("OFFSETS") {
            self.cells_offsets(oat, &oline, a, m)
        } else {
            self.cells_classic(at, a, m)
        }
    }

    /// Version 5.1 cells: `OFFSETS` (its line `oline` at `oat`), then `CONNECTIVITY`.
    fn cells_offsets(
        &mut self,
        oat: usize,
        oline: &str,
        a: usize,
        m: usize,
    ) -> Result<(usize, Vec<u32>, Vec<i64>), IoError> {
        let oty = legacy_type(oline.split_whitespace().nth(1).unwrap_or("int")).unwrap_or(LType::Num(DType::I64));
        let offs = self.int_values(a, &oty, "OFFSETS", oat)?;
        let (cat, cline) = self
            .take_line_if("CONNECTIVITY")
            .ok_or_else(|| self.err(self.pos, "OFFSETS is not followed by CONNECTIVITY"))?;
        let cty = legacy_type(cline.split_whitespace().nth(1).unwrap_or("int")).unwrap_or(LType::Num(DType::I64));
        let conn = self.int_values(m, &cty, "CONNECTIVITY", cat)?;
        if offs.first().is_some_and(|&o| o != 0) || (a == 0 && m != 0) {
            return Err(self.err(oat, "OFFSETS must start with 0"));
        }
        let mut csr = Vec::with_capacity(a);
        let mut prev = 0i64;
        for (c, &o) in offs.iter().enumerate() {
            if o < prev || o > m as i64 {
                return Err(self.err(
                    oat,
                    format!("OFFSETS: entry {c} ({o}) is out of order or beyond the {m} connectivity entries"),
                ));
            }
            prev = o;
            csr.push(o as u32);
        }
        if a > 0 && prev != m as i64 {
            return Err(self.err(oat, format!("OFFSETS: the last offset is {prev}, but CONNECTIVITY has {m} entries")));
        }
        if csr.is_empty() {
            csr.push(0);
        }
        Ok((cat, csr, conn))
    }

    /// Classic cells: `a` lists of `count i0 i1 ...`, `m` integers in all.
    fn cells_classic(&mut self, at: usize, a: usize, m: usize) -> Result<(usize, Vec<u32>, Vec<i64>), IoError> {
        let v = self.int_values(m, &LType::Num(DType::I32), "CELLS", at)?;
        let mut csr = vec![0u32];
        let mut conn = Vec::with_capacity(m.saturating_sub(a));
        let mut k = 0usize;
        for c in 0..a {
            let cnt = *v
                .get(k)
                .ok_or_else(|| self.err(at, format!("CELLS: cell {c} is missing (the size {m} is too small)")))?;
            let end = usize::try_from(cnt).ok().and_then(|n| k.checked_add(1 + n)).filter(|&e| e <= v.len());
            let end =
                end.ok_or_else(|| self.err(at, format!("CELLS: cell {c} claims {cnt} points, beyond the size {m}")))?;
            conn.extend_from_slice(&v[k + 1..end]);
            csr.push(conn.len() as u32);
            k = end;
        }
        if k != m {
            return Err(self.err(at, format!("CELLS: {a} cells use {k} of the {m} declared entries")));
        }
        Ok((at, csr, conn))
    }

    /// The `n` VTK types of a `CELL_TYPES n` section, each one calcmesh reads.
    fn cell_types(&mut self, at: usize, n: usize) -> Result<Vec<u8>, IoError> {
        self.claim(&format!("CELL_TYPES ({n} cells)"), n, 9)?;
        let v = self.int_values(n, &LType::Num(DType::I32), "CELL_TYPES", at)?;
        let mut t = Vec::with_capacity(n);
        for (c, &x) in v.iter().enumerate() {
            if kind_of_vtk_type(x).is_none() {
                return Err(IoError::unsupported(
                    self.path,
                    format!(
                        "cell {c} has VTK type {x} ({}); calcmesh reads only tetra (10), hexahedron (12), \
                         wedge (13), pyramid (14), triangle (5) and quad (9) cells — remove or convert the others",
                        vtk_type_name(x)
                    ),
                ));
            }
            t.push(x as u8);
        }
        Ok(t)
    }

    /// The `k` arrays of a `FIELD` section (`at` is its line): field data outside
    /// `POINT_DATA` / `CELL_DATA`, attribute arrays inside them.
    fn field(&mut self, g: &mut RawGrid, active: Active, at: usize, k: usize) -> Result<(), IoError> {
        for _ in 0..k {
            let (fat, fline) = loop {
                let (fat, fline) =
                    self.next_line().ok_or_else(|| self.err(at, "FIELD: the file ends before all its arrays"))?;
                if fline.eq_ignore_ascii_case("METADATA") {
                    self.skip_metadata();
                    continue;
                }
                break (fat, fline);
            };
            let ft: Vec<&str> = fline.split_whitespace().collect();
            if ft.len() != 4 {
                return Err(
                    self.err(fat, format!("FIELD array: expected 'name components tuples type', found {fline:?}"))
                );
            }
            let (ncomp, ntup) = match (ft[1].parse::<usize>(), ft[2].parse::<usize>()) {
                (Ok(a), Ok(b)) => (a, b),
                _ => return Err(self.err(fat, format!("FIELD array: bad sizes in {fline:?}"))),
            };
            let ty = legacy_type(ft[3])
                .ok_or_else(|| self.err(fat, format!("FIELD array: unknown data type {:?}", ft[3])))?;
            let nm = decode_name(ft[0]);
            let count = ncomp.checked_mul(ntup).ok_or_else(|| self.err(fat, "FIELD array: size overflows"))?;
            match active {
                Active::None => {
                    let v = self.values(count, &ty, &nm, fat)?;
                    if wanted_field_array(&nm) {
                        let surface = nm.starts_with(SURFACE_PREFIX);
                        if surface && ncomp != 2 {
                            return Err(self.err(
                                fat,
                                format!(
                                    "FIELD array {nm}: a surface has 2 components (element id, face), found {ncomp}"
                                ),
                            ));
                        }
                        self.claim(&format!("FIELD array {nm} ({count} values)"), count, 8)?;
                        let v = v.map_i64(|m| self.err(fat, format!("{nm}: {m}")), |_, x| Ok(x))?;
                        if surface {
                            g.surface_arrays.push((nm, v));
                        } else {
                            g.field_arrays.push((nm, v));
                        }
                    }
                }
                Active::Point(n) | Active::Cell(n) => {
                    if ntup != n && (wanted_point_array(&nm) || wanted_cell_array(&nm)) {
                        return Err(
                            self.err(fat, format!("FIELD array {nm}: {ntup} tuples, but the data section has {n}"))
                        );
                    }
                    self.attribute(g, active, nm, ncomp, count, &ty, fat)?;
                }
            }
        }
        Ok(())
    }

    /// The checks once every section is read, and the grid they make.
    fn finish(&self, s: Sections) -> Result<RawGrid, IoError> {
        if !s.dataset {
            return Err(self.err(self.b.len(), "no DATASET line"));
        }
        if !s.points_read {
            return Err(self.err(self.b.len(), "no POINTS section"));
        }
        let (cat, csr, conn) = s.cells.ok_or_else(|| self.err(self.b.len(), "no CELLS section"))?;
        let types = s.types.ok_or_else(|| self.err(self.b.len(), "no CELL_TYPES section"))?;
        let nc = csr.len() - 1;
        if types.len() != nc {
            return Err(self.err(self.b.len(), format!("CELL_TYPES lists {} cells, CELLS lists {nc}", types.len())));
        }
        let mut g = s.g;
        let np = g.points.len();
        let line = Some(line_of(self.b, cat));
        g.connectivity = conn
            .iter()
            .enumerate()
            .map(|(k, &v)| check_point_index(self.path, line, "CELLS", v, k, np, &csr, &types))
            .collect::<Result<_, _>>()?;
        g.offsets = csr;
        g.types = types;
        for (what, arrays, n) in [("POINT_DATA", &g.point_arrays, np), ("CELL_DATA", &g.cell_arrays, nc)] {
            if let Some((name, v)) = arrays.iter().find(|(_, v)| v.len() != n) {
                return Err(IoError::parse(
                    self.path,
                    None,
                    format!("{what} array {name} has {} values, expected {n}", v.len()),
                ));
            }
        }
        Ok(g)
    }

    /// Reads one attribute array; keeps it when the scheme uses it.
    fn attribute(
        &mut self,
        g: &mut RawGrid,
        active: Active,
        name: String,
        ncomp: usize,
        count: usize,
        ty: &LType,
        at: usize,
    ) -> Result<(), IoError> {
        let v = self.values(count, ty, &name, at)?;
        let keep = match active {
            Active::Point(_) => wanted_point_array(&name),
            Active::Cell(_) => wanted_cell_array(&name),
            Active::None => false,
        };
        if !keep {
            return Ok(());
        }
        if ncomp != 1 {
            return Err(self.err(at, format!("{name}: expected 1 component, found {ncomp}")));
        }
        self.claim(&format!("{name} ({count} values)"), count, 8)?;
        let v = v.map_i64(|m| self.err(at, format!("{name}: {m}")), |_, x| Ok(x))?;
        match active {
            Active::Point(_) => g.point_arrays.push((name, v)),
            _ => g.cell_arrays.push((name, v)),
        }
        Ok(())
    }
}

/// Every integer array is written as `vtktypeint64`: it is the only integer type that both
/// VTK's legacy reader (which rejects `vtktypeint32` / `vtktypeuint8`) and meshio (which
/// lacks `unsigned_char` and reads binary `int` as 8 bytes) read correctly.
fn write_ints(w: &mut dyn Write, binary: bool, d: &SchemeData) -> io::Result<()> {
    let n = d.len();
    let get = |i: usize| match d {
        SchemeData::I64(v) => v[i],
        SchemeData::I32(v) => v[i] as i64,
        SchemeData::U8(v) => v[i] as i64,
    };
    if binary {
        put_all(w, n, |i| get(i).to_be_bytes())?;
        return w.write_all(b"\n");
    }
    write_text_lines(w, n, |i, s| {
        use std::fmt::Write as _;
        let _ = write!(s, "{}", get(i));
    })
}

/// Writes `n` values as text, 9 to a line.
fn write_text_lines(w: &mut dyn Write, n: usize, mut f: impl FnMut(usize, &mut String)) -> io::Result<()> {
    let mut s = String::with_capacity(1 << 16);
    for i in 0..n {
        f(i, &mut s);
        s.push(if i % 9 == 8 || i + 1 == n { '\n' } else { ' ' });
        if s.len() > 1 << 15 {
            w.write_all(s.as_bytes())?;
            s.clear();
        }
    }
    w.write_all(s.as_bytes())
}

fn write_field(w: &mut dyn Write, binary: bool, arrays: &[SchemeArray]) -> io::Result<()> {
    writeln!(w, "FIELD FieldData {}", arrays.len())?;
    for a in arrays {
        writeln!(w, "{} {} {} vtktypeint64", encode_name(&a.name), a.ncomp, a.data.len() / a.ncomp)?;
        write_ints(w, binary, &a.data)?;
    }
    Ok(())
}

fn write_body(w: &mut dyn Write, mesh: &VolumeMesh, a: &SchemeArrays, binary: bool) -> io::Result<()> {
    let np = mesh.num_nodes();
    let nc = mesh.num_cells();
    writeln!(w, "# vtk DataFile Version 5.1")?;
    writeln!(
        w,
        "calcmesh {} mesh: point data node_id nset:NAME; cell data element_id part elset:NAME; field part:NAME",
        env!("CARGO_PKG_VERSION")
    )?;
    writeln!(w, "{}", if binary { "BINARY" } else { "ASCII" })?;
    writeln!(w, "DATASET UNSTRUCTURED_GRID")?;
    if !a.field.is_empty() {
        write_field(w, binary, &a.field)?;
    }
    writeln!(w, "POINTS {np} double")?;
    if binary {
        put_all(w, 3 * np, |i| mesh.nodes[i / 3][i % 3].to_be_bytes())?;
        w.write_all(b"\n")?;
    } else {
        let mut s = String::with_capacity(1 << 16);
        for p in &mesh.nodes {
            s.push_str(&format!("{} {} {}\n", fmt_f64(p[0]), fmt_f64(p[1]), fmt_f64(p[2])));
            if s.len() > 1 << 15 {
                w.write_all(s.as_bytes())?;
                s.clear();
            }
        }
        w.write_all(s.as_bytes())?;
    }
    let conn = &mesh.connectivity;
    writeln!(w, "CELLS {} {}", nc + 1, conn.len())?;
    writeln!(w, "OFFSETS vtktypeint64")?;
    write_ints(w, binary, &SchemeData::I64(mesh.offsets.iter().map(|&o| o as i64).collect()))?;
    writeln!(w, "CONNECTIVITY vtktypeint64")?;
    write_ints(w, binary, &SchemeData::I64(conn.iter().map(|&o| o as i64).collect()))?;
    writeln!(w, "CELL_TYPES {nc}")?;
    // CELL_TYPES are always 4-byte ints
    if binary {
        put_all(w, nc, |c| (vtk_cell_type(mesh.kinds[c]) as i32).to_be_bytes())?;
        w.write_all(b"\n")?;
    } else {
        write_text_lines(w, nc, |c, s| s.push_str(&vtk_cell_type(mesh.kinds[c]).to_string()))?;
    }
    writeln!(w, "CELL_DATA {nc}")?;
    write_field(w, binary, &a.cell)?;
    writeln!(w, "POINT_DATA {np}")?;
    write_field(w, binary, &a.point)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_escape_and_unescape() {
        let n = "elset:my set%1";
        let e = encode_name(n);
        assert_eq!(e, "elset:my%20set%251");
        assert_eq!(decode_name(&e), n);
        assert_eq!(decode_name("a%2"), "a%2");
    }
}
