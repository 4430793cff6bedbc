//! Abaqus / CalculiX input files (`.inp`): reader and writer.
//!
//! # What is read
//!
//! | keyword | parameters | becomes |
//! |---|---|---|
//! | `*HEADING` | | [`InpInfo::heading`] |
//! | `*NODE` | `NSET=` | nodes (ids kept), node set |
//! | `*ELEMENT` | `TYPE=` (required), `ELSET=` | cells (ids kept); `ELSET=` is the cells' part *and* an element set |
//! | `*ELSET` | `ELSET=`, `GENERATE`, `INSTANCE=` | element set; members are element ids or names of earlier element sets |
//! | `*NSET` | `NSET=`, `GENERATE`, `ELSET=`, `INSTANCE=` | node set; members are node ids or names of earlier node sets; with `ELSET=`, the nodes of that element set |
//! | `*SURFACE` | `NAME=`, `TYPE=ELEMENT` (default) | [`VolumeMesh::surfaces`]; data lines `elset or element id, Sn` |
//! | `*INCLUDE` | `INPUT=` | the named file is read in place (relative to the including file) |
//! | `*PART`, `*END PART`, `*ASSEMBLY`, `*INSTANCE`, `*END INSTANCE`, `*END ASSEMBLY` | | flattened, see below |
//!
//! Element types (suffixes `R`, `I`, `H`, `T`, `P` and the heat-transfer prefix `DC` accepted):
//! `C3D4` → tet4, `C3D5` → pyramid5, `C3D6` → wedge6, `C3D8` (`C3D8R`, `C3D8I`, `C3D8RH`, …)
//! → hex8; shells and surface elements `S3`, `S3R`, `STRI3`, `M3D3`, `SFM3D3`, `R3D3` →
//! tri3 and `S4`, `S4R`, `S4R5`, `M3D4`, `M3D4R`, `SFM3D4`, `SFM3D4R`, `R3D4` → quad4.
//! Quadratic types (`C3D10`, `C3D15`, `C3D20`, `S8R`, `STRI65`, …) are refused with an
//! [`IoError::Unsupported`] naming the type and the line; any other type is a parse error
//! naming it. Cells keep the Abaqus node order, which is calcmesh's internal order.
//!
//! Syntax: keywords and parameter names are case-insensitive; comment lines start with
//! `**`; blank lines are ignored; a data line ending with a comma continues on the next
//! line (elements with many nodes, long keyword lines); names may be quoted
//! (`ELSET="left leaflet"`). Set names are case-insensitive, as in Abaqus: `*ELSET,
//! ELSET=wall` adds to a set defined as `WALL`, and the first spelling is kept. A set
//! listed twice keeps each member once. Numbers may use a Fortran `D` exponent.
//!
//! # Surfaces: Abaqus face numbers
//!
//! `Sn` names face *n* of the element in Abaqus's numbering (Abaqus Analysis User's
//! Guide, "Three-dimensional solid element library", face tables). calcmesh's
//! [`CellKind::faces`] lists the faces in the same order, so `Sn` is local face `n − 1`:
//!
//! | kind | S1 | S2 | S3 | S4 | S5 | S6 |
//! |---|---|---|---|---|---|---|
//! | C3D4 | 1-2-3 → 0 | 1-4-2 → 1 | 2-4-3 → 2 | 3-4-1 → 3 | | |
//! | C3D8 | 1-2-3-4 → 0 | 5-8-7-6 → 1 | 1-5-6-2 → 2 | 2-6-7-3 → 3 | 3-7-8-4 → 4 | 4-8-5-1 → 5 |
//! | C3D6 | 1-2-3 → 0 | 4-6-5 → 1 | 1-4-5-2 → 2 | 2-5-6-3 → 3 | 3-6-4-1 → 4 | |
//! | C3D5 | 1-2-3-4 → 0 | 1-5-2 → 1 | 2-5-3 → 2 | 3-5-4 → 3 | 4-5-1 → 4 | |
//!
//! (Abaqus node numbers are 1-based, local indices 0-based. The manual lists each face
//! with its normal pointing into the element, [`CellKind::faces`] points out: the unit
//! tests check that each pair has the same nodes in reversed cyclic order.) For shells `SPOS` is face 0; `SNEG` is
//! refused. Node-based surfaces (`TYPE=NODE`) and other surface types are skipped with a
//! warning, like unknown keywords.
//!
//! # Parts, instances, assemblies
//!
//! A file with one `*PART` and one `*INSTANCE` of it (the usual Abaqus/CAE export of a
//! single mesh) is flattened: the part's mesh is the mesh, and assembly-level sets and
//! surfaces (`INSTANCE=` parameters, `instance.set` references) refer to it. An instance
//! that is translated or rotated, a second part or a second instance is refused with a
//! message naming the line; re-export with "flat" input (Abaqus/CAE: *Model → Edit
//! Attributes → do not use parts and assemblies in input files*) or merge the parts.
//!
//! # What is not read
//!
//! Every other keyword (materials, sections, steps, boundary conditions, …) is skipped
//! together with its data lines, reported once per keyword in [`InpInfo::skipped`] and
//! by a `tracing` warning. This version does not carry them to the output: the writer
//! keeps the mesh, its ids, sets, parts and surfaces, not the analysis definition.
//!
//! # Errors
//!
//! Errors name the file and the line: an element naming a missing node (element id and
//! node id), duplicate node or element ids, unknown element types, malformed or
//! non-finite numbers, a set naming a missing element, node or set, an empty file, a
//! file with no elements.
//!
//! # Writer
//!
//! `*HEADING`, `*NODE`, one `*ELEMENT` block per (element type, part) with `ELSET=part`,
//! `*ELSET`/`*NSET` for every set (16 ids per line; members already defined by a block's
//! `ELSET=` are not repeated), `*SURFACE, TYPE=ELEMENT` with one `element id, Sn` line
//! per face. Ids are kept; coordinates are written with Rust's shortest round-trip
//! representation, so reading gives back the same `f64` bit for bit. Blocks of cells
//! with no part (empty part name) come last and have no `ELSET=`. The element type
//! written for each kind is [`InpWriteOptions::element_types`] (defaults `C3D4`, `C3D8`,
//! `C3D6`, `C3D5`, `S3`, `S4`).
//!
//! ```
//! # use calcmesh_mesh::{CellKind, VolumeMesh};
//! let text = b"*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 0, 1, 0\n4, 0, 0, 1\n*ELEMENT, TYPE=C3D4, ELSET=Tet\n7, 1, 2, 3, 4\n";
//! let (mesh, _info) = calcmesh_io::inp::parse_inp("mem.inp".as_ref(), text, &Default::default()).unwrap();
//! assert_eq!(mesh.cell_ids, vec![7]);
//! assert_eq!(mesh.element_set("TET").unwrap().members, vec![0]);
//! ```

use crate::atomic::write_atomic_with;
use crate::encode::{push_f64, push_u64};
use crate::ids::IdMap;
use crate::limits::Limits;
use crate::IoError;
use calcmesh_mesh::mesh::{CellKind, FaceSet, NamedSet, VolumeMesh};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

/// What a read found besides the mesh.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct InpInfo {
    /// The data lines of `*HEADING`.
    pub heading: Vec<String>,
    /// Keywords that were skipped, once per keyword, in order of first appearance.
    pub skipped: Vec<SkippedKeyword>,
    /// The Abaqus element type first seen for each cell kind (`(Hex8, "C3D8R")`), in
    /// `CellKind` order; pass it to [`InpWriteOptions::element_types`] to write the same
    /// types back.
    pub element_types: Vec<(CellKind, String)>,
}

/// A keyword the reader does not understand and skipped with its data lines.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SkippedKeyword {
    /// The keyword, upper case, without the `*` (`"MATERIAL"`).
    pub keyword: String,
    /// File of the first occurrence.
    pub file: PathBuf,
    /// 1-based line of the first occurrence.
    pub first_line: usize,
    /// How many times it occurred.
    pub count: usize,
}

/// Reads an Abaqus `.inp` file.
pub fn read_inp(path: &Path) -> Result<VolumeMesh, IoError> {
    read_inp_with(path, &Limits::default()).map(|(m, _)| m)
}

/// Reads an Abaqus `.inp` file within a memory budget, with the heading, skipped keywords
/// and element types.
pub fn read_inp_with(path: &Path, limits: &Limits) -> Result<(VolumeMesh, InpInfo), IoError> {
    let bytes = crate::limits::read_file(path, limits)?;
    parse_inp(path, &bytes, limits)
}

/// Reads an Abaqus `.inp` file and reports the heading, skipped keywords and element types.
pub fn read_inp_with_info(path: &Path) -> Result<(VolumeMesh, InpInfo), IoError> {
    read_inp_with(path, &Limits::default())
}

/// Parses `.inp` text held in memory; `path` names it in errors and anchors `*INCLUDE`.
/// The text, every included file and what is parsed from them stay within `limits`.
pub fn parse_inp(path: &Path, bytes: &[u8], limits: &Limits) -> Result<(VolumeMesh, InpInfo), IoError> {
    let mut p = Parser::new(*limits);
    p.files.push(path.to_path_buf());
    p.text_bytes = bytes.len() as u64;
    p.include_stack.push(file_identity(path));
    p.parse_source(0, bytes, 0)?;
    p.finish()
}

/// How deep `*INCLUDE`s may nest (real models use two or three levels).
pub const MAX_INCLUDE_DEPTH: usize = 16;

/// `(device, inode)` of a file, to recognise a file that includes itself however it is
/// named; `None` for text that is not a file.
fn file_identity(path: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
}

// ---------------------------------------------------------------------------------------
// Element types and faces
// ---------------------------------------------------------------------------------------

/// What an Abaqus element type name means to calcmesh.
#[derive(Debug, PartialEq, Eq)]
enum TypeMeaning {
    Kind(CellKind),
    /// A known but unsupported (quadratic) type.
    Unsupported,
    Unknown,
}

fn element_kind(ty: &str) -> TypeMeaning {
    let t = ty.to_ascii_uppercase();
    let suffix_ok = |s: &str| s.chars().all(|c| matches!(c, 'R' | 'I' | 'H' | 'T' | 'P'));
    let solid = t.strip_prefix("DC3D").or_else(|| t.strip_prefix("C3D"));
    if let Some(rest) = solid {
        let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
        let suffix = &rest[digits.len()..];
        if !suffix_ok(suffix) && !matches!(suffix, "M" | "MH" | "MT" | "HS") {
            return TypeMeaning::Unknown;
        }
        return match digits.as_str() {
            "4" if suffix_ok(suffix) => TypeMeaning::Kind(CellKind::Tet4),
            "5" if suffix_ok(suffix) => TypeMeaning::Kind(CellKind::Pyramid5),
            "6" if suffix_ok(suffix) => TypeMeaning::Kind(CellKind::Wedge6),
            "8" if suffix_ok(suffix) => TypeMeaning::Kind(CellKind::Hex8),
            "10" | "13" | "15" | "20" | "27" => TypeMeaning::Unsupported,
            _ => TypeMeaning::Unknown,
        };
    }
    match t.as_str() {
        "S3" | "S3R" | "S3RS" | "S3RT" | "STRI3" | "M3D3" | "SFM3D3" | "R3D3" => TypeMeaning::Kind(CellKind::Tri3),
        "S4" | "S4R" | "S4RS" | "S4RSW" | "S4R5" | "S4RT" | "S4T" | "M3D4" | "M3D4R" | "SFM3D4" | "SFM3D4R"
        | "R3D4" => TypeMeaning::Kind(CellKind::Quad4),
        "S8R" | "S8R5" | "S8RT" | "S9R5" | "STRI65" | "M3D6" | "M3D8" | "M3D8R" | "M3D9" | "M3D9R" | "SFM3D6"
        | "SFM3D8" | "SFM3D8R" => TypeMeaning::Unsupported,
        _ => TypeMeaning::Unknown,
    }
}

/// The default Abaqus type written for each kind.
pub fn default_element_type(kind: CellKind) -> &'static str {
    match kind {
        CellKind::Tet4 => "C3D4",
        CellKind::Hex8 => "C3D8",
        CellKind::Wedge6 => "C3D6",
        CellKind::Pyramid5 => "C3D5",
        CellKind::Tri3 => "S3",
        CellKind::Quad4 => "S4",
    }
}

/// Abaqus face `S1..Sn` (1-based node numbers), per solid kind, from the Abaqus manual's
/// face tables. Used by the tests to prove that `Sn` ↔ local face `n − 1`.
#[cfg(test)]
const ABAQUS_FACES: &[(CellKind, &[&[usize]])] = &[
    (CellKind::Tet4, &[&[1, 2, 3], &[1, 4, 2], &[2, 4, 3], &[3, 4, 1]]),
    (CellKind::Hex8, &[&[1, 2, 3, 4], &[5, 8, 7, 6], &[1, 5, 6, 2], &[2, 6, 7, 3], &[3, 7, 8, 4], &[4, 8, 5, 1]]),
    (CellKind::Wedge6, &[&[1, 2, 3], &[4, 6, 5], &[1, 4, 5, 2], &[2, 5, 6, 3], &[3, 6, 4, 1]]),
    (CellKind::Pyramid5, &[&[1, 2, 3, 4], &[1, 5, 2], &[2, 5, 3], &[3, 5, 4], &[4, 5, 1]]),
];

/// Local face index (into [`CellKind::faces`]) of Abaqus face label `label` (`S3`,
/// `SPOS`), or a message saying why not.
fn abaqus_face(kind: CellKind, label: &str) -> Result<u8, String> {
    let l = label.to_ascii_uppercase();
    if !kind.is_volume() {
        return match l.as_str() {
            "SPOS" => Ok(0),
            "SNEG" => {
                Err(format!("face {label} of a {} shell: calcmesh keeps only the SPOS side of shells", kind.name()))
            }
            _ => Err(format!("face label {label} is not valid for a {} shell (expected SPOS)", kind.name())),
        };
    }
    let n: usize = l
        .strip_prefix('S')
        .and_then(|d| d.parse().ok())
        .ok_or_else(|| format!("face label '{label}' is not S1..S6"))?;
    let nf = kind.faces().len();
    if n == 0 || n > nf {
        return Err(format!("face {label} does not exist on a {} element (it has S1..S{nf})", kind.name()));
    }
    Ok((n - 1) as u8)
}

// ---------------------------------------------------------------------------------------
// Small byte helpers
// ---------------------------------------------------------------------------------------

#[inline]
fn is_blank(b: u8) -> bool {
    b == b' ' || b == b'\t' || b == b'\r'
}

#[inline]
fn trim(mut s: &[u8]) -> &[u8] {
    while let [first, rest @ ..] = s {
        if is_blank(*first) {
            s = rest;
        } else {
            break;
        }
    }
    while let [rest @ .., last] = s {
        if is_blank(*last) {
            s = rest;
        } else {
            break;
        }
    }
    s
}

fn lossy(s: &[u8]) -> String {
    String::from_utf8_lossy(s).into_owned()
}

/// Parses an unsigned integer (optional leading `+`).
#[inline]
fn parse_u64(s: &[u8]) -> Option<u64> {
    let s = match s {
        [b'+', rest @ ..] => rest,
        _ => s,
    };
    if s.is_empty() || s.len() > 19 {
        return None;
    }
    let mut v: u64 = 0;
    for &b in s {
        let d = b.wrapping_sub(b'0');
        if d > 9 {
            return None;
        }
        v = v * 10 + d as u64;
    }
    Some(v)
}

/// Parses a float, accepting Fortran `D` exponents; `None` when malformed.
#[inline]
fn parse_f64(s: &[u8]) -> Option<f64> {
    let st = std::str::from_utf8(s).ok()?;
    match st.parse::<f64>() {
        Ok(v) => Some(v),
        Err(_) if st.contains(['d', 'D']) => st.replace(['d', 'D'], "e").parse().ok(),
        Err(_) => None,
    }
}

/// Splits on commas outside double quotes.
fn split_fields(s: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut start = 0;
    let mut quoted = false;
    for (i, &b) in s.iter().enumerate() {
        if b == b'"' {
            quoted = !quoted;
        } else if b == b',' && !quoted {
            out.push(&s[start..i]);
            start = i + 1;
        }
    }
    out.push(&s[start..]);
    out
}

/// A name as written (trimmed, quotes removed).
fn unquote(s: &[u8]) -> String {
    let t = trim(s);
    let t = if t.len() >= 2 && t[0] == b'"' && t[t.len() - 1] == b'"' { &t[1..t.len() - 1] } else { t };
    lossy(t)
}

// ---------------------------------------------------------------------------------------
// Parser state
// ---------------------------------------------------------------------------------------

/// A place in the input: file index and 1-based line.
#[derive(Clone, Copy, Debug)]
struct Loc {
    file: u16,
    line: u32,
}

/// A set member specification, resolved once every node and element is known.
#[derive(Clone, Debug)]
enum Item {
    /// Node or cell indices `a..b`.
    Range(u32, u32),
    /// The ids `set_ids[a..b]` (a data line's plain ids; their lines are in `id_lines`).
    Ids(u32, u32),
    /// A node or element id.
    Id(u64, Loc),
    /// `GENERATE`: ids `first, first+step, …, ≤ last`.
    Gen { first: u64, last: u64, step: u64, loc: Loc },
    /// The nodes of an element set (node sets only).
    NodesOf(Vec<Item>),
}

#[derive(Default)]
struct SetTable {
    names: Vec<String>,
    items: Vec<Vec<Item>>,
    by_key: HashMap<String, usize>,
}

impl SetTable {
    fn find(&self, name: &str) -> Option<usize> {
        self.by_key.get(&name.to_ascii_uppercase()).copied()
    }
    fn get_or_create(&mut self, name: &str) -> usize {
        let key = name.to_ascii_uppercase();
        if let Some(&i) = self.by_key.get(&key) {
            return i;
        }
        self.names.push(name.to_string());
        self.items.push(Vec::new());
        self.by_key.insert(key, self.names.len() - 1);
        self.names.len() - 1
    }
}

struct SurfEntry {
    items: Vec<Item>,
    label: String,
    loc: Loc,
}

struct SurfDef {
    name: String,
    entries: Vec<SurfEntry>,
}

/// A parsed keyword line.
struct Keyword {
    /// Upper case, without `*`, inner blanks collapsed (`END PART`).
    name: String,
    /// `(KEY upper case, value as written)`; flags have `None`.
    params: Vec<(String, Option<String>)>,
    loc: Loc,
}

impl Keyword {
    fn param(&self, key: &str) -> Option<&str> {
        self.params.iter().find(|(k, _)| k == key).and_then(|(_, v)| v.as_deref())
    }
    fn flag(&self, key: &str) -> bool {
        self.params.iter().any(|(k, _)| k == key)
    }
}

struct Parser {
    limits: Limits,
    /// Bytes of the root file and every included file.
    text_bytes: u64,
    /// The files being parsed, outermost first (to name a file that includes itself).
    include_stack: Vec<Option<(u64, u64)>>,
    /// Every plain id of every set line, in order (a few bytes per set member).
    set_ids: Vec<u64>,
    /// `(first index into set_ids, where)` of each data line that added to `set_ids`.
    id_lines: Vec<(u32, Loc)>,
    files: Vec<PathBuf>,
    mesh: VolumeMesh,
    /// Node ids of every cell's nodes, resolved in `finish`.
    conn_ids: Vec<u64>,
    node_lines: Vec<u32>,
    cell_lines: Vec<u32>,
    /// `(first node index, file)` for each run of nodes from one file.
    node_files: Vec<(u32, u16)>,
    cell_files: Vec<(u32, u16)>,
    elsets: SetTable,
    nsets: SetTable,
    surfaces: Vec<SurfDef>,
    surf_by_key: HashMap<String, usize>,
    skipped: BTreeMap<String, (u16, u32, usize)>,
    info: InpInfo,
    part: Option<(String, Loc)>,
    parts_seen: usize,
    instance: Option<(String, Loc)>,
    in_instance: bool,
    no_part: Option<u32>,
}

/// Errors from a parallel block parse: (line within the block, message).
type LocalErr = (u32, String);

impl Parser {
    fn new(limits: Limits) -> Parser {
        Parser {
            limits,
            text_bytes: 0,
            include_stack: Vec::new(),
            set_ids: Vec::new(),
            id_lines: Vec::new(),
            files: Vec::new(),
            mesh: VolumeMesh::new(),
            conn_ids: Vec::new(),
            node_lines: Vec::new(),
            cell_lines: Vec::new(),
            node_files: Vec::new(),
            cell_files: Vec::new(),
            elsets: SetTable::default(),
            nsets: SetTable::default(),
            surfaces: Vec::new(),
            surf_by_key: HashMap::new(),
            skipped: BTreeMap::new(),
            info: InpInfo::default(),
            part: None,
            parts_seen: 0,
            instance: None,
            in_instance: false,
            no_part: None,
        }
    }

    fn path(&self, file: u16) -> &Path {
        &self.files[file as usize]
    }

    fn err(&self, loc: Loc, msg: impl Into<String>) -> IoError {
        IoError::parse(self.path(loc.file), Some(loc.line as usize), msg)
    }

    fn unsupported(&self, loc: Loc, msg: impl std::fmt::Display) -> IoError {
        IoError::unsupported(self.path(loc.file), format!("line {}: {msg}", loc.line))
    }

    fn parse_source(&mut self, file: u16, data: &[u8], depth: usize) -> Result<(), IoError> {
        let mut src = Src { data, pos: 0, line: 1, file };
        while let Some((line_no, raw)) = src.next_line() {
            let t = trim(raw);
            if t.is_empty() || t.starts_with(b"**") {
                continue;
            }
            let loc = Loc { file, line: line_no as u32 };
            if t[0] != b'*' {
                return Err(self.err(loc, format!("data line '{}' outside any keyword block", lossy(trim_len(t)))));
            }
            let kw = read_keyword(&mut src, t, loc);
            self.keyword(&mut src, kw, depth)?;
        }
        Ok(())
    }

    fn keyword(&mut self, src: &mut Src<'_>, kw: Keyword, depth: usize) -> Result<(), IoError> {
        match kw.name.as_str() {
            "HEADING" => {
                while let Some((_, l)) = src.next_data_line() {
                    self.info.heading.push(lossy(trim(l)));
                }
            }
            "NODE" => self.node_block(src, &kw)?,
            "ELEMENT" => self.element_block(src, &kw)?,
            "ELSET" | "NSET" => self.set_block(src, &kw)?,
            "SURFACE" => self.surface_block(src, &kw)?,
            "INCLUDE" => self.include(src, &kw, depth)?,
            "PART" => {
                self.parts_seen += 1;
                let name = kw.param("NAME").unwrap_or("").to_string();
                if let Some((first, floc)) = &self.part {
                    return Err(self.unsupported(
                        kw.loc,
                        format!(
                            "a second *PART '{name}' (the first, '{first}', is at line {}): calcmesh reads one part; \
                             merge the parts or export a flat input file (no parts and assemblies)",
                            floc.line
                        ),
                    ));
                }
                self.part = Some((name, kw.loc));
                skip_data(src);
            }
            "INSTANCE" => self.instance_block(src, &kw)?,
            "END INSTANCE" => {
                self.in_instance = false;
                skip_data(src);
            }
            "END PART" | "ASSEMBLY" | "END ASSEMBLY" => {
                skip_data(src);
            }
            _ => {
                skip_data(src);
                let e = self.skipped.entry(kw.name.clone()).or_insert((kw.loc.file, kw.loc.line, 0));
                e.2 += 1;
            }
        }
        Ok(())
    }

    fn include(&mut self, src: &mut Src<'_>, kw: &Keyword, depth: usize) -> Result<(), IoError> {
        skip_data(src);
        let Some(input) = kw.param("INPUT") else {
            return Err(self.err(kw.loc, "*INCLUDE without INPUT="));
        };
        let base = self.path(kw.loc.file).parent().map(Path::to_path_buf).unwrap_or_default();
        let p = Path::new(input);
        let full = if p.is_absolute() { p.to_path_buf() } else { base.join(p) };
        let id = file_identity(&full);
        if id.is_some() && self.include_stack.contains(&id) {
            return Err(self.err(
                kw.loc,
                format!("*INCLUDE, INPUT={input}: {} includes itself (it is already being read)", full.display()),
            ));
        }
        if depth + 1 >= MAX_INCLUDE_DEPTH {
            return Err(self.unsupported(
                kw.loc,
                format!(
                    "*INCLUDE, INPUT={input}: includes nested {} deep; calcmesh follows at most \
                     {MAX_INCLUDE_DEPTH} levels: include the files from one main file instead of chaining them",
                    depth + 2
                ),
            ));
        }
        let budget = Limits::with_max_bytes(self.limits.max_bytes.saturating_sub(self.text_bytes));
        let bytes = crate::limits::read_file(&full, &budget)
            .map_err(|e| self.err(kw.loc, format!("*INCLUDE, INPUT={input}: {e}")))?;
        self.text_bytes += bytes.len() as u64;
        if self.files.len() >= u16::MAX as usize {
            return Err(self.err(kw.loc, "too many included files"));
        }
        self.files.push(full);
        let f = (self.files.len() - 1) as u16;
        self.include_stack.push(id);
        self.parse_source(f, &bytes, depth + 1)?;
        self.include_stack.pop();
        Ok(())
    }

    /// Bytes held so far: the text of every file read and what was parsed from it.
    fn used_bytes(&self) -> u64 {
        fn cap<T>(v: &Vec<T>) -> u64 {
            (v.capacity() * std::mem::size_of::<T>()) as u64
        }
        let m = &self.mesh;
        self.text_bytes
            + cap(&m.nodes)
            + cap(&m.node_ids)
            + cap(&m.cell_ids)
            + cap(&m.kinds)
            + cap(&m.cell_part)
            + cap(&self.conn_ids)
            + cap(&self.node_lines)
            + cap(&self.cell_lines)
            + cap(&self.set_ids)
            + cap(&self.id_lines)
    }

    /// Refuses to go on when what is held and `more` bytes about to be allocated would
    /// exceed the budget.
    fn check_budget(&self, loc: Loc, what: &str, more: u64) -> Result<(), IoError> {
        let what = format!("{what} (at line {})", loc.line);
        self.limits.check(self.path(loc.file), &what, self.used_bytes().saturating_add(more))
    }

    fn instance_block(&mut self, src: &mut Src<'_>, kw: &Keyword) -> Result<(), IoError> {
        let name = kw.param("NAME").unwrap_or("").to_string();
        if let Some((first, floc)) = &self.instance {
            return Err(self.unsupported(
                kw.loc,
                format!(
                    "a second *INSTANCE '{name}' (the first, '{first}', is at line {}): calcmesh reads a single \
                     instance of a single part; export a flat input file or merge the instances",
                    floc.line
                ),
            ));
        }
        if let (Some(part), Some((pname, _))) = (kw.param("PART"), &self.part) {
            if !part.eq_ignore_ascii_case(pname) {
                return Err(
                    self.err(kw.loc, format!("*INSTANCE '{name}' names PART={part}, but the part is '{pname}'"))
                );
            }
        }
        // Data lines: a translation, then a rotation (axis point a, axis point b, angle).
        while let Some((line, l)) = src.next_data_line() {
            let loc = Loc { file: kw.loc.file, line: line as u32 };
            for f in split_fields(trim(l)) {
                let f = trim(f);
                if f.is_empty() {
                    continue;
                }
                match parse_f64(f) {
                    Some(0.0) => {}
                    Some(_) => {
                        return Err(self.unsupported(
                            loc,
                            format!(
                                "*INSTANCE '{name}' is translated or rotated; calcmesh reads untransformed \
                                 instances only: apply the transform to the part's nodes, or export a flat input file"
                            ),
                        ))
                    }
                    None => return Err(self.err(loc, format!("bad number '{}' in *INSTANCE data", lossy(f)))),
                }
            }
        }
        self.instance = Some((name, kw.loc));
        self.in_instance = true;
        Ok(())
    }

    /// Checks an `INSTANCE=` parameter against the single instance.
    fn check_instance(&self, kw: &Keyword) -> Result<(), IoError> {
        if let Some(inst) = kw.param("INSTANCE") {
            match &self.instance {
                Some((name, _)) if name.eq_ignore_ascii_case(inst) => {}
                _ => {
                    return Err(self.err(
                        kw.loc,
                        format!("INSTANCE={inst} names no instance defined above (calcmesh reads a single instance)"),
                    ))
                }
            }
        }
        Ok(())
    }

    /// A set name as referenced from data lines, with an `instance.` prefix removed.
    fn local_name<'n>(&self, name: &'n str) -> &'n str {
        if let (Some((inst, _)), Some(dot)) = (&self.instance, name.find('.')) {
            if name[..dot].eq_ignore_ascii_case(inst) {
                return &name[dot + 1..];
            }
        }
        name
    }

    // ----- *NODE -----

    fn node_block(&mut self, src: &mut Src<'_>, kw: &Keyword) -> Result<(), IoError> {
        if kw.param("INPUT").is_some() {
            return Err(self.unsupported(kw.loc, "*NODE, INPUT=: put the nodes in the file or use *INCLUDE"));
        }
        if let Some(sys) = kw.param("SYSTEM") {
            if !sys.eq_ignore_ascii_case("R") {
                return Err(self.unsupported(kw.loc, format!("*NODE, SYSTEM={sys}: only rectangular coordinates (R)")));
            }
        }
        let (block, first_line) = src.take_block();
        // a node per line at most: the tables are sized (and the size checked) up front
        let lines = count_lines(block);
        self.check_budget(kw.loc, "the nodes", lines as u64 * NODE_BYTES)?;
        self.mesh.nodes.reserve_exact(lines);
        self.mesh.node_ids.reserve_exact(lines);
        self.node_lines.reserve_exact(lines);
        let chunks = split_chunks(block, 1 << 20);
        let start = self.mesh.nodes.len() as u32;
        self.node_files.push((start, kw.loc.file));
        let mut line = first_line as u32;
        // a few chunks at a time, each group's parse results checked against the budget
        for group in chunks.chunks(parse_group()) {
            let text: u64 = group.iter().map(|c| c.len() as u64).sum();
            self.check_budget(Loc { file: kw.loc.file, line }, "the nodes", text * PARSE_EXPANSION)?;
            let results: Vec<Result<NodeChunk, LocalErr>> = group.par_iter().map(|c| parse_node_chunk(c)).collect();
            for r in results {
                let c = r.map_err(|(l, m)| self.err(Loc { file: kw.loc.file, line: line + l }, m))?;
                self.mesh.nodes.extend_from_slice(&c.coords);
                self.mesh.node_ids.extend_from_slice(&c.ids);
                self.node_lines.extend(c.lines.iter().map(|&l| l + line));
                line += c.newlines;
            }
        }
        let end = self.mesh.nodes.len() as u32;
        if u32::try_from(self.mesh.nodes.len()).is_err() {
            return Err(self.err(kw.loc, "more than 4 billion nodes"));
        }
        if let Some(ns) = kw.param("NSET") {
            let ns = self.local_name(ns).to_string();
            let s = self.nsets.get_or_create(&ns);
            self.nsets.items[s].push(Item::Range(start, end));
        }
        Ok(())
    }

    // ----- *ELEMENT -----

    fn element_block(&mut self, src: &mut Src<'_>, kw: &Keyword) -> Result<(), IoError> {
        if kw.param("INPUT").is_some() {
            return Err(self.unsupported(kw.loc, "*ELEMENT, INPUT=: put the elements in the file or use *INCLUDE"));
        }
        let Some(ty) = kw.param("TYPE") else {
            return Err(self.err(kw.loc, "*ELEMENT without TYPE="));
        };
        let kind = match element_kind(ty) {
            TypeMeaning::Kind(k) => k,
            TypeMeaning::Unsupported => {
                return Err(self.unsupported(
                    kw.loc,
                    format!(
                        "element type {ty} is quadratic; calcmesh reads linear elements only (C3D4, C3D5, C3D6, \
                         C3D8, S3, S4): convert the mesh to linear elements first"
                    ),
                ))
            }
            TypeMeaning::Unknown => {
                return Err(self.err(
                    kw.loc,
                    format!(
                        "unknown element type {ty}; calcmesh reads C3D4, C3D5, C3D6, C3D8 (suffixes R, I, H), \
                         S3, S3R, S4, S4R, M3D3/4, SFM3D3/4, R3D3/4"
                    ),
                ))
            }
        };
        if !self.info.element_types.iter().any(|(k, _)| *k == kind) {
            self.info.element_types.push((kind, ty.to_ascii_uppercase()));
            self.info.element_types.sort_by_key(|(k, _)| *k);
        } else if let Some((_, t0)) = self.info.element_types.iter().find(|(k, _)| *k == kind) {
            if !t0.eq_ignore_ascii_case(ty) {
                tracing::warn!(
                    "{}: line {}: element type {ty} after {t0} for {}; both are read as {}",
                    self.path(kw.loc.file).display(),
                    kw.loc.line,
                    kind.name(),
                    kind.name()
                );
            }
        }
        let part = match kw.param("ELSET") {
            Some(p) => {
                let name = self.local_name(p).to_string();
                let set = self.elsets.get_or_create(&name);
                let canonical = self.elsets.names[set].clone();
                Some((self.mesh.part_index(&canonical), set))
            }
            None => None,
        };
        let part_index = match part {
            Some((p, _)) => p,
            None => match self.no_part {
                Some(p) => p,
                None => {
                    let p = self.mesh.part_index("");
                    self.no_part = Some(p);
                    p
                }
            },
        };
        let (block, first_line) = src.take_block();
        let n = kind.num_nodes();
        let lines = count_lines(block);
        self.check_budget(kw.loc, "the elements", lines as u64 * (17 + 8 * n as u64))?;
        self.mesh.cell_ids.reserve_exact(lines);
        self.mesh.kinds.reserve_exact(lines);
        self.mesh.cell_part.reserve_exact(lines);
        self.conn_ids.reserve_exact(lines * n);
        self.cell_lines.reserve_exact(lines);
        let chunks = split_chunks(block, 1 << 20);
        let start = self.mesh.kinds.len() as u32;
        self.cell_files.push((start, kw.loc.file));
        let mut line = first_line as u32;
        for group in chunks.chunks(parse_group()) {
            let text: u64 = group.iter().map(|c| c.len() as u64).sum();
            self.check_budget(Loc { file: kw.loc.file, line }, "the elements", text * PARSE_EXPANSION)?;
            let results: Vec<Result<ElemChunk, LocalErr>> =
                group.par_iter().map(|c| parse_element_chunk(c, n, ty)).collect();
            for r in results {
                let c = r.map_err(|(l, m)| self.err(Loc { file: kw.loc.file, line: line + l }, m))?;
                let count = c.ids.len();
                self.mesh.cell_ids.extend_from_slice(&c.ids);
                self.mesh.kinds.resize(self.mesh.kinds.len() + count, kind);
                self.mesh.cell_part.resize(self.mesh.cell_part.len() + count, part_index);
                self.conn_ids.extend_from_slice(&c.nodes);
                self.cell_lines.extend(c.lines.iter().map(|&l| l + line));
                line += c.newlines;
            }
        }
        if self.conn_ids.len() > u32::MAX as usize {
            return Err(self.err(kw.loc, "more than 4 billion cell-node entries"));
        }
        let end = self.mesh.kinds.len() as u32;
        if let Some((_, set)) = part {
            self.elsets.items[set].push(Item::Range(start, end));
        }
        Ok(())
    }

    // ----- *ELSET / *NSET -----

    fn set_block(&mut self, src: &mut Src<'_>, kw: &Keyword) -> Result<(), IoError> {
        let is_elset = kw.name == "ELSET";
        let key = if is_elset { "ELSET" } else { "NSET" };
        let Some(name) = kw.param(key) else {
            return Err(self.err(kw.loc, format!("*{key} without {key}=")));
        };
        self.check_instance(kw)?;
        let name = self.local_name(name).to_string();
        let generate = kw.flag("GENERATE");
        let mut items: Vec<Item> = Vec::new();
        if !is_elset {
            if let Some(es) = kw.param("ELSET") {
                let es = self.local_name(es);
                let Some(i) = self.elsets.find(es) else {
                    return Err(self.err(kw.loc, format!("*NSET {name}: ELSET={es} is not defined above this line")));
                };
                items.push(Item::NodesOf(self.elsets.items[i].clone()));
            }
        }
        if !generate {
            // at most one id per comma or line: `set_ids` is sized (and checked) up front
            let most = src.peek_block().iter().filter(|&&b| b == b',' || b == b'\n').count() + 1;
            self.check_budget(kw.loc, &format!("*{key} {name}"), 8 * most as u64)?;
            self.set_ids.reserve_exact(most);
        }
        while let Some((line, l)) = src.next_data_line() {
            let loc = Loc { file: kw.loc.file, line: line as u32 };
            if !generate {
                self.set_line(&mut items, l, loc, is_elset, key, &name)?;
                continue;
            }
            let fields: Vec<&[u8]> = split_fields(trim(l)).into_iter().map(trim).filter(|f| !f.is_empty()).collect();
            let nums: Option<Vec<u64>> = fields.iter().map(|f| parse_u64(f)).collect();
            let bad = || {
                self.err(
                    loc,
                    format!("*{key} {name}, GENERATE: expected 'first, last[, increment]', got '{}'", lossy(trim(l))),
                )
            };
            let nums = nums.ok_or_else(bad)?;
            let (first, last, step) = match nums.as_slice() {
                [a, b] => (*a, *b, 1),
                [a, b, c] => (*a, *b, *c),
                _ => return Err(bad()),
            };
            if step == 0 || last < first {
                return Err(self.err(
                    loc,
                    format!(
                        "*{key} {name}, GENERATE: need first ≤ last and increment > 0, got {first}, {last}, {step}"
                    ),
                ));
            }
            if (last - first) / step > 100_000_000 {
                return Err(self.err(loc, format!("*{key} {name}, GENERATE: range {first}..{last} is too large")));
            }
            items.push(Item::Gen { first, last, step, loc });
        }
        let table = if is_elset { &mut self.elsets } else { &mut self.nsets };
        let s = table.get_or_create(&name);
        table.items[s].extend(items);
        Ok(())
    }

    /// One data line of a set without GENERATE: plain ids go into `set_ids` (8 bytes
    /// each, one [`Item::Ids`] per run of them), set names are expanded where they stand.
    fn set_line(
        &mut self,
        items: &mut Vec<Item>,
        l: &[u8],
        loc: Loc,
        is_elset: bool,
        key: &str,
        name: &str,
    ) -> Result<(), IoError> {
        let mut first = self.set_ids.len();
        for f in l.split(|&b| b == b',').map(trim).filter(|f| !f.is_empty()) {
            if let Some(id) = parse_u64(f) {
                self.set_ids.push(id);
                continue;
            }
            self.flush_ids(items, first, loc)?;
            let refname = unquote(f);
            let refname = self.local_name(&refname).to_string();
            let table = if is_elset { &self.elsets } else { &self.nsets };
            match table.find(&refname) {
                Some(i) => items.extend(table.items[i].iter().cloned()),
                None => {
                    return Err(self.err(
                        loc,
                        format!(
                            "*{key} {name}: '{}' is neither an id nor the name of a {} defined above this line",
                            lossy(trim_len(f)),
                            if is_elset { "element set" } else { "node set" }
                        ),
                    ))
                }
            }
            first = self.set_ids.len();
        }
        self.flush_ids(items, first, loc)
    }

    /// Closes the run of plain ids `set_ids[first..]` of one line into an [`Item::Ids`].
    fn flush_ids(&mut self, items: &mut Vec<Item>, first: usize, loc: Loc) -> Result<(), IoError> {
        let end = self.set_ids.len();
        if end == first {
            return Ok(());
        }
        let (a, b) = match (u32::try_from(first), u32::try_from(end)) {
            (Ok(a), Ok(b)) => (a, b),
            _ => return Err(self.err(loc, "more than 4 billion set members")),
        };
        // one entry per line: later runs of the same line find it as the last start ≤ theirs
        if !matches!(self.id_lines.last(), Some((_, l)) if l.line == loc.line && l.file == loc.file) {
            self.id_lines.push((a, loc));
        }
        match items.last_mut() {
            Some(Item::Ids(_, e)) if *e == a => *e = b,
            _ => items.push(Item::Ids(a, b)),
        }
        Ok(())
    }

    // ----- *SURFACE -----

    fn surface_block(&mut self, src: &mut Src<'_>, kw: &Keyword) -> Result<(), IoError> {
        let ty = kw.param("TYPE").unwrap_or("ELEMENT").to_ascii_uppercase();
        if ty != "ELEMENT" {
            skip_data(src);
            let e = self.skipped.entry(format!("SURFACE, TYPE={ty}")).or_insert((kw.loc.file, kw.loc.line, 0));
            e.2 += 1;
            return Ok(());
        }
        let Some(name) = kw.param("NAME") else {
            return Err(self.err(kw.loc, "*SURFACE without NAME="));
        };
        let name = self.local_name(name).to_string();
        let mut entries = Vec::new();
        while let Some((line, l)) = src.next_data_line() {
            let loc = Loc { file: kw.loc.file, line: line as u32 };
            let fields: Vec<&[u8]> = split_fields(trim(l)).into_iter().map(trim).filter(|f| !f.is_empty()).collect();
            let (target, label) = match fields.as_slice() {
                [t, f] => (*t, unquote(f)),
                [t] => {
                    return Err(self.unsupported(
                        loc,
                        format!(
                            "*SURFACE {name}: '{}' has no face label; calcmesh needs explicit faces (S1..S6 or SPOS)",
                            lossy(t)
                        ),
                    ))
                }
                _ => {
                    return Err(self.err(
                        loc,
                        format!("*SURFACE {name}: expected 'element or set, face', got '{}'", lossy(trim(l))),
                    ))
                }
            };
            let items = if let Some(id) = parse_u64(target) {
                vec![Item::Id(id, loc)]
            } else {
                let refname = unquote(target);
                let refname = self.local_name(&refname);
                match self.elsets.find(refname) {
                    Some(i) => self.elsets.items[i].clone(),
                    None => {
                        return Err(self.err(
                            loc,
                            format!(
                                "*SURFACE {name}: '{}' is neither an element id nor an element set defined above",
                                lossy(target)
                            ),
                        ))
                    }
                }
            };
            entries.push(SurfEntry { items, label, loc });
        }
        let key = name.to_ascii_uppercase();
        let i = match self.surf_by_key.get(&key) {
            Some(&i) => i,
            None => {
                self.surfaces.push(SurfDef { name, entries: Vec::new() });
                self.surf_by_key.insert(key, self.surfaces.len() - 1);
                self.surfaces.len() - 1
            }
        };
        self.surfaces[i].entries.extend(entries);
        Ok(())
    }

    // ----- resolution -----

    /// Where the set id `set_ids[k]` was written.
    fn id_loc(&self, k: u32) -> Loc {
        let i = self.id_lines.partition_point(|&(s, _)| s <= k);
        self.id_lines[i.saturating_sub(1)].1
    }

    fn file_of(runs: &[(u32, u16)], index: u32) -> u16 {
        match runs.binary_search_by(|(s, _)| s.cmp(&index)) {
            Ok(i) => runs[i].1,
            Err(0) => 0,
            Err(i) => runs[i - 1].1,
        }
    }

    fn node_loc(&self, i: usize) -> Loc {
        Loc { file: Self::file_of(&self.node_files, i as u32), line: self.node_lines[i] }
    }

    fn cell_loc(&self, i: usize) -> Loc {
        Loc { file: Self::file_of(&self.cell_files, i as u32), line: self.cell_lines[i] }
    }

    /// What [`Parser::finish`] will allocate on top of what is held: the id tables, the
    /// connectivity as indices, the set marks and the resolved set members.
    fn finish_bytes(&self) -> u64 {
        let id_table = |ids: &[u64]| {
            let max = ids.iter().copied().max().unwrap_or(0);
            if (max as u128) <= 2 * ids.len() as u128 + 1_000_000 {
                4 * (max + 1)
            } else {
                32 * ids.len() as u64
            }
        };
        let items: u64 = [&self.elsets, &self.nsets]
            .iter()
            .flat_map(|t| t.items.iter().flatten())
            .map(|it| match it {
                Item::Range(a, b) | Item::Ids(a, b) => u64::from(b - a),
                Item::Gen { first, last, step, .. } => (last - first) / step + 1,
                Item::Id(..) | Item::NodesOf(_) => 1,
            })
            .sum();
        let (nn, nc) = (self.mesh.node_ids.len() as u64, self.mesh.cell_ids.len() as u64);
        // the structure check builds both id tables once more
        2 * id_table(&self.mesh.node_ids)
            + 2 * id_table(&self.mesh.cell_ids)
            + 4 * self.conn_ids.len() as u64
            + 4 * nn.max(nc)
            + 8 * items
    }

    fn finish(mut self) -> Result<(VolumeMesh, InpInfo), IoError> {
        let root = self.files[0].clone();
        self.limits.check(&root, "the mesh and its sets", self.used_bytes() + self.finish_bytes())?;
        if self.mesh.nodes.is_empty() && self.mesh.kinds.is_empty() {
            return Err(IoError::parse(
                &root,
                None,
                "no *NODE or *ELEMENT data: the file is empty or not an Abaqus input file",
            ));
        }
        let (node_map, cell_map) = self.id_maps(&root)?;
        self.resolve_connectivity(&node_map)?;
        self.resolve_sets(&node_map, &cell_map)?;
        // parts / instance sanity
        if self.parts_seen > 0 && self.instance.is_none() {
            tracing::warn!("{}: *PART without *INSTANCE: reading the part's mesh as the model", root.display());
        }
        if self.in_instance {
            tracing::warn!("{}: *INSTANCE without *END INSTANCE", root.display());
        }
        self.info.skipped = self.skipped_keywords(&root);
        crate::structure::check_structure(&root, &self.mesh)?;
        Ok((self.mesh, self.info))
    }

    /// Node id → index and element id → index; a repeated id is an error naming both
    /// definitions, and so is a file without elements.
    fn id_maps(&self, root: &Path) -> Result<(IdMap, IdMap), IoError> {
        let node_map = IdMap::build(&self.mesh.node_ids).map_err(|(first, second)| {
            let (l1, l2) = (self.node_loc(first), self.node_loc(second));
            self.err(
                l2,
                format!(
                    "duplicate node id {} (first defined at {}line {})",
                    self.mesh.node_ids[second],
                    self.other_file(l1, l2),
                    l1.line
                ),
            )
        })?;
        if self.mesh.kinds.is_empty() {
            return Err(IoError::parse(
                root,
                None,
                format!(
                    "the file defines {} nodes but no elements (*ELEMENT); calcmesh needs a volume mesh",
                    self.mesh.nodes.len()
                ),
            ));
        }
        let cell_map = IdMap::build(&self.mesh.cell_ids).map_err(|(first, second)| {
            let (l1, l2) = (self.cell_loc(first), self.cell_loc(second));
            self.err(
                l2,
                format!(
                    "duplicate element id {} (first defined at {}line {})",
                    self.mesh.cell_ids[second],
                    self.other_file(l1, l2),
                    l1.line
                ),
            )
        })?;
        Ok((node_map, cell_map))
    }

    /// The CSR offsets of the cells and their connectivity as node indices; a node id that
    /// no `*NODE` defines is an error naming the element.
    fn resolve_connectivity(&mut self, node_map: &IdMap) -> Result<(), IoError> {
        let mut offsets = Vec::with_capacity(self.mesh.kinds.len() + 1);
        offsets.push(0u32);
        let mut acc = 0u32;
        for &k in &self.mesh.kinds {
            acc += k.num_nodes() as u32;
            offsets.push(acc);
        }
        let conn: Vec<u32> = self.conn_ids.par_iter().map(|&id| node_map.get(id).unwrap_or(u32::MAX)).collect();
        if let Some(pos) = conn.par_iter().position_first(|&i| i == u32::MAX) {
            let cell = offsets.partition_point(|&o| o as usize <= pos) - 1;
            return Err(self.err(
                self.cell_loc(cell),
                format!(
                    "element {} refers to node {}, which no *NODE defines",
                    self.mesh.cell_ids[cell], self.conn_ids[pos]
                ),
            ));
        }
        self.mesh.offsets = offsets;
        self.mesh.connectivity = conn;
        self.conn_ids = Vec::new();
        Ok(())
    }

    /// The element sets, node sets and surfaces, their members resolved to indices.
    fn resolve_sets(&mut self, node_map: &IdMap, cell_map: &IdMap) -> Result<(), IoError> {
        let nc = self.mesh.kinds.len();
        let nn = self.mesh.nodes.len();
        let mut mark = vec![0u32; nc.max(nn)];
        let mut stamp = 0u32;
        let mut element_sets = Vec::with_capacity(self.elsets.names.len());
        for (name, items) in self.elsets.names.iter().zip(&self.elsets.items) {
            stamp += 1;
            let members = self.resolve(name, items, cell_map, "element", &mut mark, stamp, None)?;
            element_sets.push(NamedSet { name: name.clone(), members });
        }
        let mut node_sets = Vec::with_capacity(self.nsets.names.len());
        for (name, items) in self.nsets.names.iter().zip(&self.nsets.items) {
            stamp += 1;
            let members = self.resolve(name, items, node_map, "node", &mut mark, stamp, Some(cell_map))?;
            node_sets.push(NamedSet { name: name.clone(), members });
        }
        // surfaces
        let mut surfaces = Vec::with_capacity(self.surfaces.len());
        let mut seen: HashMap<(u32, u8), ()> = HashMap::new();
        for s in &self.surfaces {
            seen.clear();
            let mut faces = Vec::new();
            for e in &s.entries {
                stamp += 1;
                let cells = self.resolve(&s.name, &e.items, cell_map, "element", &mut mark, stamp, None)?;
                for c in cells {
                    let kind = self.mesh.kinds[c as usize];
                    let f = abaqus_face(kind, &e.label).map_err(|m| {
                        self.err(e.loc, format!("*SURFACE {}: element {}: {m}", s.name, self.mesh.cell_ids[c as usize]))
                    })?;
                    if seen.insert((c, f), ()).is_none() {
                        faces.push((c, f));
                    }
                }
            }
            surfaces.push(FaceSet { name: s.name.clone(), faces });
        }
        self.mesh.element_sets = element_sets;
        self.mesh.node_sets = node_sets;
        self.mesh.surfaces = surfaces;
        Ok(())
    }

    /// The keywords skipped, in file order (the main file first), with a warning listing
    /// them.
    fn skipped_keywords(&self, root: &Path) -> Vec<SkippedKeyword> {
        let mut skipped: Vec<SkippedKeyword> = self
            .skipped
            .iter()
            .map(|(k, &(f, l, c))| SkippedKeyword {
                keyword: k.clone(),
                file: self.files[f as usize].clone(),
                first_line: l as usize,
                count: c,
            })
            .collect();
        skipped.sort_by_key(|s| (s.file.as_path() != root, s.first_line));
        if !skipped.is_empty() {
            let list: Vec<String> = skipped.iter().map(|s| format!("*{} ×{}", s.keyword, s.count)).collect();
            tracing::warn!(
                "{}: skipped keywords calcmesh does not read (they are not carried to outputs): {}",
                root.display(),
                list.join(", ")
            );
        }
        skipped
    }

    fn other_file(&self, l1: Loc, l2: Loc) -> String {
        if l1.file == l2.file {
            String::new()
        } else {
            format!("{} ", self.path(l1.file).display())
        }
    }

    /// Resolves set items to indices (first occurrence order, no repeats). With
    /// `cells` (node sets), `NodesOf` items are expanded through the element map.
    #[allow(clippy::too_many_arguments)]
    fn resolve(
        &self,
        set: &str,
        items: &[Item],
        map: &IdMap,
        what: &str,
        mark: &mut [u32],
        stamp: u32,
        cells: Option<&IdMap>,
    ) -> Result<Vec<u32>, IoError> {
        let mut out = Vec::new();
        let mut push = |i: u32, out: &mut Vec<u32>| {
            if mark[i as usize] != stamp {
                mark[i as usize] = stamp;
                out.push(i);
            }
        };
        let missing =
            |id: u64, loc: Loc| self.err(loc, format!("set {set} names {what} {id}, which the file does not define"));
        for it in items {
            match it {
                Item::Range(a, b) => (*a..*b).for_each(|i| push(i, &mut out)),
                Item::Ids(a, b) => {
                    for k in *a..*b {
                        let id = self.set_ids[k as usize];
                        match map.get(id) {
                            Some(i) => push(i, &mut out),
                            None => return Err(missing(id, self.id_loc(k))),
                        }
                    }
                }
                Item::Id(id, loc) => push(map.get(*id).ok_or_else(|| missing(*id, *loc))?, &mut out),
                Item::Gen { first, last, step, loc } => {
                    let mut id = *first;
                    while id <= *last {
                        push(map.get(id).ok_or_else(|| missing(id, *loc))?, &mut out);
                        id = match id.checked_add(*step) {
                            Some(v) => v,
                            None => break,
                        };
                    }
                }
                Item::NodesOf(el_items) => {
                    let Some(cmap) = cells else { continue };
                    // resolve the element items without disturbing the node marks
                    let mut cell_mark = vec![0u32; self.mesh.kinds.len()];
                    let cs = self.resolve(set, el_items, cmap, "element", &mut cell_mark, 1, None)?;
                    for c in cs {
                        for &n in self.mesh.cell(c as usize) {
                            push(n, &mut out);
                        }
                    }
                }
            }
        }
        Ok(out)
    }
}

/// Chunks of a node or element block parsed at once between two budget checks: one per
/// worker thread.
fn parse_group() -> usize {
    rayon::current_num_threads().max(1)
}

/// Bytes a node takes while it is read: id, coordinates, line.
const NODE_BYTES: u64 = 8 + 24 + 4;

/// Bytes the parse of a chunk may hold per byte of its text (a 4-byte node line `1,0\n`
/// becomes 36 bytes of node).
const PARSE_EXPANSION: u64 = 9;

/// Lines in `block` (an upper bound on the nodes or elements it holds).
fn count_lines(block: &[u8]) -> usize {
    block.iter().filter(|&&b| b == b'\n').count() + 1
}

/// Trims a line for quoting in an error message.
fn trim_len(s: &[u8]) -> &[u8] {
    &s[..s.len().min(80)]
}

// ---------------------------------------------------------------------------------------
// Line source
// ---------------------------------------------------------------------------------------

struct Src<'a> {
    data: &'a [u8],
    pos: usize,
    /// Line number of the line starting at `pos`.
    line: usize,
    #[allow(dead_code)]
    file: u16,
}

impl<'a> Src<'a> {
    fn line_end(&self, from: usize) -> usize {
        self.data[from..].iter().position(|&b| b == b'\n').map_or(self.data.len(), |p| from + p)
    }

    fn next_line(&mut self) -> Option<(usize, &'a [u8])> {
        if self.pos >= self.data.len() {
            return None;
        }
        let end = self.line_end(self.pos);
        let l = &self.data[self.pos..end];
        let n = self.line;
        self.pos = (end + 1).min(self.data.len() + 1);
        self.line += 1;
        Some((n, l))
    }

    /// The next data line of the current keyword, skipping blanks and comments; stops
    /// (without consuming it) at the next keyword line.
    fn next_data_line(&mut self) -> Option<(usize, &'a [u8])> {
        loop {
            if self.pos >= self.data.len() {
                return None;
            }
            let end = self.line_end(self.pos);
            let t = trim(&self.data[self.pos..end]);
            if t.first() == Some(&b'*') && t.get(1) != Some(&b'*') {
                return None;
            }
            let r = self.next_line();
            if t.is_empty() || t.starts_with(b"**") {
                continue;
            }
            return r;
        }
    }

    /// Everything up to the next keyword line, without consuming it.
    fn peek_block(&self) -> &'a [u8] {
        let start = self.pos.min(self.data.len());
        let d = self.data;
        let mut i = start;
        let end = loop {
            // find the next '*' that starts a line (after optional blanks) and is not '**'
            match d[i..].iter().position(|&b| b == b'*') {
                None => break d.len(),
                Some(p) => {
                    let at = i + p;
                    let mut k = at;
                    while k > start && (d[k - 1] == b' ' || d[k - 1] == b'\t') {
                        k -= 1;
                    }
                    let line_start = k == start || d[k - 1] == b'\n';
                    if line_start && d.get(at + 1) != Some(&b'*') {
                        break k;
                    }
                    // skip this line
                    i = d[at..].iter().position(|&b| b == b'\n').map_or(d.len(), |q| at + q + 1);
                    if i >= d.len() {
                        break d.len();
                    }
                }
            }
        };
        &d[start..end]
    }

    /// Everything up to the next keyword line, and the line number where it starts.
    fn take_block(&mut self) -> (&'a [u8], usize) {
        let block = self.peek_block();
        let first = self.line;
        self.line += block.iter().filter(|&&b| b == b'\n').count();
        self.pos = self.pos.min(self.data.len()) + block.len();
        (block, first)
    }
}

/// Skips the data lines of a keyword; returns how many there were.
fn skip_data(src: &mut Src<'_>) -> usize {
    let mut n = 0;
    while src.next_data_line().is_some() {
        n += 1;
    }
    n
}

/// Reads a keyword line (with continuation lines when it ends in a comma).
fn read_keyword(src: &mut Src<'_>, first: &[u8], loc: Loc) -> Keyword {
    let mut text: Vec<u8> = first[1..].to_vec();
    while text.last() == Some(&b',') {
        // a continuation line is a data-looking line
        let save = (src.pos, src.line);
        match src.next_line() {
            Some((_, l)) => {
                let t = trim(l);
                if t.starts_with(b"*") && !t.starts_with(b"**") {
                    (src.pos, src.line) = save;
                    break;
                }
                if t.starts_with(b"**") {
                    continue;
                }
                text.extend_from_slice(t);
            }
            None => break,
        }
    }
    let fields = split_fields(&text);
    let name = lossy(trim(fields[0])).to_ascii_uppercase().split_whitespace().collect::<Vec<_>>().join(" ");
    let mut params = Vec::new();
    for f in &fields[1..] {
        let f = trim(f);
        if f.is_empty() {
            continue;
        }
        match f.iter().position(|&b| b == b'=') {
            Some(eq) => {
                let key = lossy(trim(&f[..eq])).to_ascii_uppercase();
                params.push((key, Some(unquote(&f[eq + 1..]))));
            }
            None => params.push((lossy(f).to_ascii_uppercase(), None)),
        }
    }
    Keyword { name, params, loc }
}

// ---------------------------------------------------------------------------------------
// Block parsing (parallel)
// ---------------------------------------------------------------------------------------

/// Splits a block into chunks of about `size` bytes at line starts that do not follow a
/// line ending in a comma (so no element is cut in two).
fn split_chunks(block: &[u8], size: usize) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < block.len() {
        let mut cut = (start + size).min(block.len());
        loop {
            if cut >= block.len() {
                cut = block.len();
                break;
            }
            // advance to the next line start
            match block[cut..].iter().position(|&b| b == b'\n') {
                None => {
                    cut = block.len();
                    break;
                }
                Some(p) => {
                    let nl = cut + p;
                    let line_start = block[..nl].iter().rposition(|&b| b == b'\n').map_or(0, |q| q + 1);
                    let prev = trim(&block[line_start.max(start)..nl]);
                    cut = nl + 1;
                    if prev.last() != Some(&b',') {
                        break;
                    }
                }
            }
        }
        out.push(&block[start..cut]);
        start = cut;
    }
    out
}

struct NodeChunk {
    ids: Vec<u64>,
    coords: Vec<[f64; 3]>,
    /// Line of each node, relative to the chunk's first line.
    lines: Vec<u32>,
    newlines: u32,
}

/// Iterates `(relative line, trimmed line)` over a chunk, skipping blanks and comments.
fn chunk_lines(chunk: &[u8]) -> impl Iterator<Item = (u32, &[u8])> {
    chunk
        .split(|&b| b == b'\n')
        .enumerate()
        .map(|(i, l)| (i as u32, trim(l)))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with(b"**"))
}

fn parse_node_chunk(chunk: &[u8]) -> Result<NodeChunk, LocalErr> {
    let est = chunk.len() / 48 + 1;
    let mut out = NodeChunk {
        ids: Vec::with_capacity(est),
        coords: Vec::with_capacity(est),
        lines: Vec::with_capacity(est),
        newlines: 0,
    };
    for (ln, l) in chunk_lines(chunk) {
        let mut fields = l.split(|&b| b == b',');
        let idf = trim(fields.next().unwrap_or(b""));
        let id = parse_u64(idf).ok_or_else(|| (ln, format!("*NODE: '{}' is not a node id", lossy(trim_len(idf)))))?;
        let mut xyz = [0.0f64; 3];
        let mut k = 0;
        for f in fields {
            let f = trim(f);
            if k < 3 {
                if !f.is_empty() {
                    let v = parse_f64(f)
                        .ok_or_else(|| (ln, format!("node {id}: '{}' is not a number", lossy(trim_len(f)))))?;
                    if !v.is_finite() {
                        return Err((ln, format!("node {id}: coordinate '{}' is not finite", lossy(f))));
                    }
                    xyz[k] = v;
                }
            } else if k >= 6 {
                return Err((ln, format!("node {id}: too many values (expected id, x, y, z)")));
            }
            k += 1;
        }
        if k == 0 {
            return Err((ln, format!("node {id} has no coordinates")));
        }
        out.ids.push(id);
        out.coords.push(xyz);
        out.lines.push(ln);
    }
    out.newlines = chunk.iter().filter(|&&b| b == b'\n').count() as u32;
    Ok(out)
}

struct ElemChunk {
    ids: Vec<u64>,
    nodes: Vec<u64>,
    lines: Vec<u32>,
    newlines: u32,
}

fn parse_element_chunk(chunk: &[u8], n: usize, ty: &str) -> Result<ElemChunk, LocalErr> {
    let est = chunk.len() / (8 * n + 8) + 1;
    let mut out = ElemChunk {
        ids: Vec::with_capacity(est),
        nodes: Vec::with_capacity(est * n),
        lines: Vec::with_capacity(est),
        newlines: 0,
    };
    let mut buf = [0u64; 9];
    let mut have = 0usize;
    let mut first_line = 0u32;
    for (ln, l) in chunk_lines(chunk) {
        if have == 0 {
            first_line = ln;
        }
        let continues = l.last() == Some(&b',');
        let body = if continues { &l[..l.len() - 1] } else { l };
        for f in body.split(|&b| b == b',') {
            let f = trim(f);
            let v = parse_u64(f).ok_or_else(|| {
                let what =
                    if have == 0 { "an element id".to_string() } else { format!("a node id of element {}", buf[0]) };
                (ln, format!("*ELEMENT: '{}' is not {what}", lossy(trim_len(f))))
            })?;
            if have > n {
                return Err((ln, format!("element {}: too many nodes for type {ty} (expects {n})", buf[0])));
            }
            buf[have] = v;
            have += 1;
        }
        if have == n + 1 {
            out.ids.push(buf[0]);
            out.nodes.extend_from_slice(&buf[1..=n]);
            out.lines.push(first_line);
            have = 0;
        } else if !continues {
            return Err((
                ln,
                if have <= 1 {
                    format!("element {}: no nodes (type {ty} expects {n})", buf[0])
                } else {
                    format!("element {}: {} nodes, but type {ty} expects {n}", buf[0], have - 1)
                },
            ));
        }
    }
    if have > 0 {
        return Err((first_line, format!("element {}: the data ends after {} of {n} nodes", buf[0], have - 1)));
    }
    out.newlines = chunk.iter().filter(|&&b| b == b'\n').count() as u32;
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------

/// Options for [`write_inp_with`].
#[derive(Clone, Debug)]
pub struct InpWriteOptions {
    /// The `*HEADING` text (one data line per line).
    pub heading: String,
    /// The Abaqus element type written for each kind; kinds not listed get
    /// [`default_element_type`]. Each type must mean that kind (checked).
    pub element_types: Vec<(CellKind, String)>,
}

impl Default for InpWriteOptions {
    fn default() -> Self {
        InpWriteOptions { heading: "written by calcmesh".into(), element_types: Vec::new() }
    }
}

/// Writes `mesh` as an Abaqus `.inp` file (atomically) with default options.
pub fn write_inp(path: &Path, mesh: &VolumeMesh) -> Result<(), IoError> {
    write_inp_with(path, mesh, &InpWriteOptions::default())
}

/// Writes `mesh` as an Abaqus `.inp` file (atomically).
pub fn write_inp_with(path: &Path, mesh: &VolumeMesh, opts: &InpWriteOptions) -> Result<(), IoError> {
    crate::structure::check_structure(path, mesh)?;
    let plan = WritePlan::new(path, mesh, opts)?;
    write_atomic_with(path, |w| plan.write(w, mesh).map_err(|e| IoError::os(path, e)))
}

struct WritePlan {
    heading: Vec<String>,
    types: HashMap<CellKind, String>,
    /// `(kind, part or None, cells)` per `*ELEMENT` block.
    blocks: Vec<(CellKind, Option<u32>, Vec<u32>)>,
    /// `(name, members)` for each `*ELSET` written.
    elsets: Vec<(String, Vec<u32>)>,
}

fn check_name(path: &Path, what: &str, name: &str) -> Result<String, IoError> {
    if name.is_empty() || name.contains(['"', '\n', '\r']) {
        return Err(IoError::unsupported(
            path,
            format!("{what} name {name:?} cannot be written to Abaqus (empty, or has a quote or newline)"),
        ));
    }
    let needs_quotes = name.contains([',', ' ', '=', '\t', '*']);
    Ok(if needs_quotes { format!("\"{name}\"") } else { name.to_string() })
}

impl WritePlan {
    fn new(path: &Path, mesh: &VolumeMesh, opts: &InpWriteOptions) -> Result<WritePlan, IoError> {
        if let Some(i) = mesh.node_ids.iter().position(|&id| id == 0) {
            return Err(IoError::unsupported(path, format!("node index {i} has id 0; Abaqus ids must be ≥ 1")));
        }
        if let Some(i) = mesh.cell_ids.iter().position(|&id| id == 0) {
            return Err(IoError::unsupported(path, format!("cell index {i} has element id 0; Abaqus ids must be ≥ 1")));
        }
        let mut types = HashMap::new();
        for k in [CellKind::Tet4, CellKind::Hex8, CellKind::Wedge6, CellKind::Pyramid5, CellKind::Tri3, CellKind::Quad4]
        {
            types.insert(k, default_element_type(k).to_string());
        }
        for (k, t) in &opts.element_types {
            if element_kind(t) != TypeMeaning::Kind(*k) {
                return Err(IoError::unsupported(
                    path,
                    format!("element type {t} cannot be written for {} cells", k.name()),
                ));
            }
            types.insert(*k, t.to_ascii_uppercase());
        }
        // Which parts can be written as ELSET= on their blocks: an element set of the same
        // name (case-insensitive, as Abaqus) must hold every cell of the part, or not exist.
        let np = mesh.part_names.len();
        let mut part_count = vec![0usize; np];
        for &p in &mesh.cell_part {
            part_count[p as usize] += 1;
        }
        let mut part_ok: Vec<bool> = mesh.part_names.iter().map(|n| !n.is_empty()).collect();
        for (p, pname) in mesh.part_names.iter().enumerate() {
            if pname.is_empty() {
                continue;
            }
            let same: Vec<&NamedSet> =
                mesh.element_sets.iter().filter(|s| s.name.eq_ignore_ascii_case(pname)).collect();
            if same.is_empty() {
                continue;
            }
            let inside: usize = {
                let mut seen = vec![false; mesh.num_cells()];
                let mut c = 0;
                for s in same {
                    for &m in &s.members {
                        if !seen[m as usize] && mesh.cell_part[m as usize] as usize == p {
                            seen[m as usize] = true;
                            c += 1;
                        }
                    }
                }
                c
            };
            if inside != part_count[p] {
                tracing::warn!(
                    "{}: part '{pname}' is written without ELSET= on its *ELEMENT blocks: the element set of that name \
                     does not hold all its cells, and ELSET= would add them to it",
                    path.display()
                );
                part_ok[p] = false;
            }
        }
        for (p, ok) in part_ok.iter().enumerate() {
            if *ok {
                check_name(path, "part", &mesh.part_names[p])?;
            }
        }
        // blocks by (kind, part), in order of first appearance; unnamed parts last
        let mut index: HashMap<(CellKind, Option<u32>), usize> = HashMap::new();
        let mut blocks: Vec<(CellKind, Option<u32>, Vec<u32>)> = Vec::new();
        for c in 0..mesh.num_cells() {
            let p = mesh.cell_part[c];
            let key = (mesh.kinds[c], if part_ok[p as usize] { Some(p) } else { None });
            let b = *index.entry(key).or_insert_with(|| {
                blocks.push((key.0, key.1, Vec::new()));
                blocks.len() - 1
            });
            blocks[b].2.push(c as u32);
        }
        blocks.sort_by_key(|b| b.1.is_none()); // stable: keeps first-appearance order
                                               // element sets: members not already defined by a block's ELSET=
        let mut elsets = Vec::new();
        for s in &mesh.element_sets {
            let covered = |c: u32| {
                let p = mesh.cell_part[c as usize] as usize;
                part_ok[p] && mesh.part_names[p].eq_ignore_ascii_case(&s.name)
            };
            let is_part =
                mesh.part_names.iter().enumerate().any(|(p, n)| part_ok[p] && n.eq_ignore_ascii_case(&s.name));
            let rest: Vec<u32> = s.members.iter().copied().filter(|&c| !covered(c)).collect();
            if rest.is_empty() && is_part {
                continue;
            }
            elsets.push((check_name(path, "element set", &s.name)?, rest));
        }
        for s in &mesh.node_sets {
            check_name(path, "node set", &s.name)?;
        }
        for s in &mesh.surfaces {
            check_name(path, "surface", &s.name)?;
            for &(c, f) in &s.faces {
                let kind = mesh.kinds[c as usize];
                if f as usize >= kind.faces().len() {
                    return Err(IoError::unsupported(
                        path,
                        format!("surface {}: element {} has no face {f}", s.name, mesh.cell_ids[c as usize]),
                    ));
                }
            }
        }
        let heading =
            opts.heading.lines().map(|l| if l.starts_with('*') { format!(" {l}") } else { l.to_string() }).collect();
        Ok(WritePlan { heading, types, blocks, elsets })
    }

    fn write(&self, w: &mut dyn Write, mesh: &VolumeMesh) -> std::io::Result<()> {
        writeln!(w, "*HEADING")?;
        for l in &self.heading {
            writeln!(w, "{l}")?;
        }
        writeln!(
            w,
            "** written by calcmesh {}: {} nodes, {} elements",
            env!("CARGO_PKG_VERSION"),
            mesh.num_nodes(),
            mesh.num_cells()
        )?;
        writeln!(w, "*NODE")?;
        let nodes: Vec<u32> = (0..mesh.num_nodes() as u32).collect();
        write_parallel(w, &nodes, |buf, &i| {
            let i = i as usize;
            push_u64(buf, mesh.node_ids[i]);
            for x in mesh.nodes[i] {
                buf.extend_from_slice(b", ");
                push_f64(buf, x);
            }
            buf.push(b'\n');
        })?;
        for (kind, part, cells) in &self.blocks {
            write!(w, "*ELEMENT, TYPE={}", self.types[kind])?;
            if let Some(p) = part {
                let name = &mesh.part_names[*p as usize];
                let q = if name.contains([',', ' ', '=', '\t', '*']) { format!("\"{name}\"") } else { name.clone() };
                write!(w, ", ELSET={q}")?;
            }
            writeln!(w)?;
            write_parallel(w, cells, |buf, &c| {
                push_u64(buf, mesh.cell_ids[c as usize]);
                for &n in mesh.cell(c as usize) {
                    buf.extend_from_slice(b", ");
                    push_u64(buf, mesh.node_ids[n as usize]);
                }
                buf.push(b'\n');
            })?;
        }
        for (name, members) in &self.elsets {
            writeln!(w, "*ELSET, ELSET={name}")?;
            write_id_list(w, members, &mesh.cell_ids)?;
        }
        for s in &mesh.node_sets {
            let name =
                if s.name.contains([',', ' ', '=', '\t', '*']) { format!("\"{}\"", s.name) } else { s.name.clone() };
            writeln!(w, "*NSET, NSET={name}")?;
            write_id_list(w, &s.members, &mesh.node_ids)?;
        }
        for s in &mesh.surfaces {
            let name =
                if s.name.contains([',', ' ', '=', '\t', '*']) { format!("\"{}\"", s.name) } else { s.name.clone() };
            writeln!(w, "*SURFACE, TYPE=ELEMENT, NAME={name}")?;
            let mut buf = Vec::new();
            for &(c, f) in &s.faces {
                push_u64(&mut buf, mesh.cell_ids[c as usize]);
                if mesh.kinds[c as usize].is_volume() {
                    buf.extend_from_slice(b", S");
                    push_u64(&mut buf, f as u64 + 1);
                } else {
                    buf.extend_from_slice(b", SPOS");
                }
                buf.push(b'\n');
            }
            w.write_all(&buf)?;
        }
        Ok(())
    }
}

/// Formats `items` in parallel chunks and writes them in order.
fn write_parallel<T: Sync>(w: &mut dyn Write, items: &[T], f: impl Fn(&mut Vec<u8>, &T) + Sync) -> std::io::Result<()> {
    const CHUNK: usize = 1 << 15;
    for group in items.chunks(CHUNK * 8) {
        let bufs: Vec<Vec<u8>> = group
            .par_chunks(CHUNK)
            .map(|chunk| {
                let mut buf = Vec::with_capacity(chunk.len() * 64);
                for it in chunk {
                    f(&mut buf, it);
                }
                buf
            })
            .collect();
        for b in bufs {
            w.write_all(&b)?;
        }
    }
    Ok(())
}

/// Writes ids of `members` (indices into `ids`), 16 per line.
fn write_id_list(w: &mut dyn Write, members: &[u32], ids: &[u64]) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(members.len() * 8);
    for (k, &m) in members.iter().enumerate() {
        push_u64(&mut buf, ids[m as usize]);
        buf.extend_from_slice(if k % 16 == 15 || k + 1 == members.len() { b"\n" } else { b", " });
    }
    w.write_all(&buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<(VolumeMesh, InpInfo), IoError> {
        parse_inp(Path::new("t.inp"), text.as_bytes(), &Limits::default())
    }

    const TET: &str = "*NODE\n1, 0, 0, 0\n2, 1, 0, 0\n3, 0, 1, 0\n4, 0, 0, 1\n";

    #[test]
    fn abaqus_face_numbers_match_cellkind_faces() {
        // The manual lists each face with its normal pointing into the element (right-hand
        // rule); `CellKind::faces` points out. So: same nodes, reversed cyclic order.
        for (kind, faces) in ABAQUS_FACES {
            assert_eq!(faces.len(), kind.faces().len(), "{kind:?}");
            for (n, abq) in faces.iter().enumerate() {
                let local = abaqus_face(*kind, &format!("S{}", n + 1)).unwrap() as usize;
                let mut a: Vec<usize> = abq.iter().map(|i| i - 1).collect();
                a.reverse();
                let mut b: Vec<usize> = kind.faces()[local].to_vec();
                let rot = b.iter().position(|&x| x == a[0]).expect("same nodes");
                b.rotate_left(rot);
                assert_eq!(a, b, "{kind:?} S{}", n + 1);
            }
        }
        assert!(abaqus_face(CellKind::Tet4, "S5").is_err());
        assert!(abaqus_face(CellKind::Hex8, "S0").is_err());
        assert_eq!(abaqus_face(CellKind::Quad4, "SPOS"), Ok(0));
        assert!(abaqus_face(CellKind::Tri3, "SNEG").is_err());
    }

    #[test]
    fn element_type_names() {
        for (t, k) in [
            ("C3D8R", CellKind::Hex8),
            ("c3d8i", CellKind::Hex8),
            ("C3D8RH", CellKind::Hex8),
            ("C3D4", CellKind::Tet4),
            ("C3D6", CellKind::Wedge6),
            ("C3D5", CellKind::Pyramid5),
            ("S3R", CellKind::Tri3),
            ("S4R", CellKind::Quad4),
            ("DC3D8", CellKind::Hex8),
        ] {
            assert_eq!(element_kind(t), TypeMeaning::Kind(k), "{t}");
        }
        assert_eq!(element_kind("C3D10"), TypeMeaning::Unsupported);
        assert_eq!(element_kind("C3D20R"), TypeMeaning::Unsupported);
        assert_eq!(element_kind("C3D10M"), TypeMeaning::Unsupported);
        assert_eq!(element_kind("B31"), TypeMeaning::Unknown);
        assert_eq!(element_kind("C3D8X"), TypeMeaning::Unknown);
    }

    #[test]
    fn continuation_lines_comments_blank_lines_and_case() {
        let text = "** a comment\n*heading\nmy model\n\n*Node, nset=All\n1, 0., 0., 0.\n** inside\n2, 1.0D0, 0, 0\n3, 0, 1, 0\n4, 0, 0, 1\n   \n*element, type=c3d4, elset=\"My Part\"\n10, 1, 2,\n 3, 4\n*Elset, elset=my part\n10\n";
        let (m, info) = parse(text).unwrap();
        assert_eq!(info.heading, vec!["my model"]);
        assert_eq!(m.nodes[1], [1.0, 0.0, 0.0]);
        assert_eq!(m.cell(0), &[0, 1, 2, 3]);
        assert_eq!(m.part_names, vec!["My Part"]);
        assert_eq!(m.element_sets.len(), 1, "names are case-insensitive and members unique");
        assert_eq!(m.element_sets[0].members, vec![0]);
        assert_eq!(m.node_set("ALL").unwrap().members, vec![0, 1, 2, 3]);
    }

    #[test]
    fn generate_and_set_references() {
        let mut text = String::from("*NODE\n");
        for i in 1..=12 {
            text += &format!("{i}, {}, {}, {}\n", i % 2, (i / 2) % 2, i / 4);
        }
        text += "*ELEMENT, TYPE=C3D4\n1, 1, 2, 3, 5\n2, 2, 3, 4, 6\n3, 5, 6, 7, 9\n4, 6, 7, 8, 10\n";
        text += "*ELSET, ELSET=odd, GENERATE\n1, 4, 2\n*ELSET, ELSET=B\n2, odd\n*NSET, NSET=n, GENERATE\n2, 10, 4\n*NSET, NSET=m, ELSET=odd\n";
        let (m, _) = parse(&text).unwrap();
        assert_eq!(m.element_set("odd").unwrap().members, vec![0, 2]);
        assert_eq!(m.element_set("b").unwrap().members, vec![1, 0, 2]);
        assert_eq!(m.node_set("n").unwrap().members, vec![1, 5, 9]);
        let mut nodes_of_odd = m.node_set("m").unwrap().members.clone();
        nodes_of_odd.sort();
        assert_eq!(nodes_of_odd, vec![0, 1, 2, 4, 5, 6, 8]);
    }

    #[test]
    fn surfaces_by_id_and_by_set() {
        let text =
            format!("{TET}*ELEMENT, TYPE=C3D4, ELSET=E\n5, 1, 2, 3, 4\n*SURFACE, NAME=top\nE, S2\n5, S4\n5, S2\n");
        let (m, _) = parse(&text).unwrap();
        assert_eq!(m.surfaces[0].name, "top");
        assert_eq!(m.surfaces[0].faces, vec![(0, 1), (0, 3)]);
        let bad = format!("{TET}*ELEMENT, TYPE=C3D4\n5, 1, 2, 3, 4\n*SURFACE, NAME=s\n5, S5\n");
        let e = parse(&bad).unwrap_err().to_string();
        assert!(e.contains("line 9") && e.contains("element 5") && e.contains("S5"), "{e}");
    }

    #[test]
    fn quadratic_types_are_refused_with_type_and_line() {
        let text = format!("{TET}*ELEMENT, TYPE=C3D10\n1, 1, 2, 3, 4, 1, 2, 3, 4, 1, 2\n");
        let e = parse(&text).unwrap_err();
        assert!(matches!(e, IoError::Unsupported { .. }));
        let s = e.to_string();
        assert!(s.contains("C3D10") && s.contains("line 6") && s.contains("t.inp"), "{s}");
    }

    #[test]
    fn single_part_instance_is_flattened_and_two_parts_rejected() {
        let text = format!(
            "*Part, name=P\n{TET}*Element, type=C3D4\n1, 1, 2, 3, 4\n*Elset, elset=inner\n1\n*End Part\n*Assembly, name=A\n*Instance, name=P-1, part=P\n*End Instance\n*Elset, elset=outer, instance=P-1\n1\n*Surface, type=ELEMENT, name=S\nP-1.inner, S1\n*End Assembly\n*Material, name=M\n*Elastic\n1e3, 0.3\n"
        );
        let (m, info) = parse(&text).unwrap();
        assert_eq!(m.num_cells(), 1);
        assert_eq!(m.element_set("outer").unwrap().members, vec![0]);
        assert_eq!(m.surfaces[0].faces, vec![(0, 0)]);
        let kws: Vec<&str> = info.skipped.iter().map(|s| s.keyword.as_str()).collect();
        assert_eq!(kws, vec!["MATERIAL", "ELASTIC"]);
        let two = format!("*Part, name=P\n{TET}*End Part\n*Part, name=Q\n*End Part\n");
        let e = parse(&two).unwrap_err().to_string();
        assert!(e.contains("line 8") && e.contains("second *PART"), "{e}");
        let moved =
            "*Part, name=P\n*End Part\n*Assembly, name=A\n*Instance, name=P-1, part=P\n 1., 0., 0.\n*End Instance\n";
        let e = parse(moved).unwrap_err().to_string();
        assert!(e.contains("line 5") && e.contains("translated"), "{e}");
    }

    #[test]
    fn chunk_split_never_cuts_an_element() {
        let mut text = String::new();
        for i in 0..2000 {
            text += &format!("{}, 1, 2, 3, 4,\n 5, 6, 7, 8\n", i + 1);
        }
        let chunks = split_chunks(text.as_bytes(), 100);
        assert!(chunks.len() > 10);
        let total: usize = chunks.iter().map(|c| parse_element_chunk(c, 8, "C3D8").unwrap().ids.len()).sum();
        assert_eq!(total, 2000);
        assert_eq!(chunks.concat(), text.as_bytes());
    }

    #[test]
    fn f64_text_round_trips_exactly() {
        for x in [0.1, -1e-300, 1.0 / 3.0, 123_456_789.123_456_78, f64::MIN_POSITIVE, 5e-324, -0.0, 1e16, 2.5e-7] {
            let mut b = Vec::new();
            push_f64(&mut b, x);
            let y = parse_f64(&b).unwrap();
            assert_eq!(x.to_bits(), y.to_bits(), "{x}");
        }
        let mut b = Vec::new();
        push_u64(&mut b, 1234567890123);
        assert_eq!(b, b"1234567890123");
    }
}
