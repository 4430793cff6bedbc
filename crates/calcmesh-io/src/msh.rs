//! Gmsh MSH 4.1 files (`.msh`), ASCII and binary: reader and writer.
//!
//! Specification: Gmsh reference manual, "MSH file format" (version 4.1) and "Node
//! ordering".
//!
//! # Sections
//!
//! Read: `$MeshFormat` (4.1, ASCII or binary, `size_t` of 4 or 8 bytes, either byte
//! order), `$PhysicalNames`, `$Entities`, `$Nodes` (parametric coordinates are read
//! and dropped), `$Elements`, and calcmesh's own `$CalcmeshSurfaces` (below). Every
//! other section (`$PartitionedEntities`, `$Periodic`, `$NodeData`, …) is skipped, as the
//! format prescribes, with a `tracing` warning. MSH 2.x and 4.0 files are refused with a
//! message saying how to convert them (`gmsh in.msh -save -format msh41 -o out.msh`).
//!
//! Element types: 2 (tri3), 3 (quad4), 4 (tet4), 5 (hex8), 6 (prism6), 7 (pyramid5)
//! become cells; 15 (point) and 1 (line) carry node sets (below); higher-order types are
//! refused naming the type. Node tags and element tags are the mesh's node and element
//! ids, kept as they are.
//!
//! # Node ordering
//!
//! For the linear types the Gmsh orders are calcmesh's (= Abaqus's): tet `0,1,2,3` with
//! `(1−0)×(2−0)` pointing to node 3; hexahedron bottom `0..3`, top `4..7`; prism bottom
//! `0,1,2`, top `3,4,5` with `(1−0)×(2−0)` pointing to the top; pyramid base `0..3`,
//! apex 4. So no permutation is applied (unlike VTK's wedge); the tests check that
//! elements meshed by gmsh itself are positively oriented in calcmesh's convention.
//!
//! # Sets, parts and surfaces
//!
//! * **Element sets ↔ physical groups of dimension 3 (solids) or 2 (shells).** A cell
//!   may belong to several sets, so the writer gives each distinct combination of (part,
//!   set memberships, dimension) its own entity, which carries all those physical tags.
//!   A set with both solid and shell cells is written as two groups of the same name;
//!   the reader merges groups by name.
//! * **Parts ↔ the first physical group of a cell's entity.** The writer lists the
//!   part's group first. When an element set with the part's name holds every cell of
//!   the part (what the Abaqus reader produces for `ELSET=` on `*ELEMENT`), that group is
//!   shared; when no such set exists, the part gets a group of its own (so reading back
//!   adds an element set with the part's name). Cells of the unnamed part (`""`) and
//!   cells whose entity has no physical group read back with part `""`.
//! * **Node sets ↔ physical groups of dimension 0 on point elements (type 15).** Each
//!   distinct combination of node-set memberships gets one point entity holding one
//!   point element per node; the point elements get tags above the largest element id
//!   and are not cells. On reading, nodes of point elements *and of line elements
//!   (type 1)* in physical groups of dimension 0 or 1 become node sets named after the
//!   groups (gmsh's "physical curves" are mostly boundary conditions).
//! * Physical groups without a name read as `physical_<dim>_<tag>`. Named groups
//!   without elements are read as empty sets.
//! * **Surfaces** ([`VolumeMesh::surfaces`], `(element, local face)` pairs) are written
//!   in a section of calcmesh's own, which Gmsh and meshio skip as the format prescribes
//!   for unknown sections (checked with gmsh 4.15 and meshio 5.3.5 by
//!   `make_mesh_fixtures_inp_msh.py check`): calcmesh reads them back exactly, other tools
//!   do not see them.
//!
//!   ```text
//!   $CalcmeshSurfaces
//!   <number of surfaces>
//!   "<name>" <number of faces>
//!   <element tag> <local face index into CellKind::faces>
//!   ...
//!   $EndCalcmeshSurfaces
//!   ```
//!   (always ASCII, also in binary files).
//!
//!   Why not what Gmsh has: Gmsh's nearest equivalent is a physical group of dimension 2
//!   holding triangle and quadrangle *elements* laid on the faces. Those would be elements
//!   of their own, with tags, that Gmsh, meshio, FEniCS and every solver reading the file
//!   count as cells: the file would no longer hold the mesh's elements and nothing else,
//!   which calcmesh promises, and a reader could not tell a face element from one of the
//!   mesh's real shells (Tri3 / Quad4 cells, written the same way). Users who need the
//!   surfaces in another tool get them from `.inp` (`*SURFACE`) or `.vtu`
//!   (`surface:NAME` field data); [`conversion_losses`] says so at conversion.
//!
//! All nodes are written in one node block classified on the first entity; node order
//! is the mesh's order. Coordinates in ASCII files use the shortest representation that
//! reads back to the same `f64`.

use crate::atomic::write_atomic_with;
use crate::encode::{push_f64, push_u64};
use crate::ids::IdMap;
use crate::limits::Limits;
use crate::IoError;
use calcmesh_mesh::mesh::{CellKind, FaceSet, NamedSet, VolumeMesh};
use std::collections::HashMap;
use std::path::Path;

/// ASCII or binary MSH.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum MshEncoding {
    /// Text (the default: diffable, read by every tool).
    #[default]
    Ascii,
    /// Little-endian binary with 8-byte `size_t` (smaller, faster).
    Binary,
}

/// Reads a Gmsh MSH 4.1 file (ASCII or binary).
pub fn read_msh(path: &Path) -> Result<VolumeMesh, IoError> {
    read_msh_with(path, &Limits::default())
}

/// [`read_msh`] within a memory budget.
pub fn read_msh_with(path: &Path, limits: &Limits) -> Result<VolumeMesh, IoError> {
    let bytes = crate::limits::read_file(path, limits)?;
    parse_msh_with(path, &bytes, limits)
}

/// Writes `mesh` as ASCII MSH 4.1 (atomically).
pub fn write_msh(path: &Path, mesh: &VolumeMesh) -> Result<(), IoError> {
    write_msh_with(path, mesh, MshEncoding::Ascii)
}

// ---------------------------------------------------------------------------------------
// Element types
// ---------------------------------------------------------------------------------------

/// Gmsh element type number of a cell kind.
pub fn gmsh_type(kind: CellKind) -> i32 {
    match kind {
        CellKind::Tri3 => 2,
        CellKind::Quad4 => 3,
        CellKind::Tet4 => 4,
        CellKind::Hex8 => 5,
        CellKind::Wedge6 => 6,
        CellKind::Pyramid5 => 7,
    }
}

enum GmshType {
    Cell(CellKind),
    Point,
    Line,
}

fn from_gmsh_type(t: i64) -> Result<GmshType, String> {
    Ok(match t {
        2 => GmshType::Cell(CellKind::Tri3),
        3 => GmshType::Cell(CellKind::Quad4),
        4 => GmshType::Cell(CellKind::Tet4),
        5 => GmshType::Cell(CellKind::Hex8),
        6 => GmshType::Cell(CellKind::Wedge6),
        7 => GmshType::Cell(CellKind::Pyramid5),
        15 => GmshType::Point,
        1 => GmshType::Line,
        8 | 9 | 10 | 11 | 12 | 13 | 14 | 16 | 17 | 18 | 19 | 20..=31 | 36..=140 => {
            let name = match t {
                8 => "3-node line",
                9 => "6-node triangle",
                10 => "9-node quadrangle",
                11 => "10-node tetrahedron",
                12 => "27-node hexahedron",
                13 => "18-node prism",
                14 => "14-node pyramid",
                16 => "8-node quadrangle",
                17 => "20-node hexahedron",
                18 => "15-node prism",
                19 => "13-node pyramid",
                _ => "higher-order element",
            };
            return Err(format!(
                "element type {t} ({name}) is not supported: calcmesh reads linear elements only \
                 (re-mesh with Mesh.ElementOrder = 1)"
            ));
        }
        _ => return Err(format!("unknown element type {t}")),
    })
}

/// Memory per node while reading: coordinates and tag.
const NODE_BYTES: u64 = 32;
/// Memory per cell while reading, beyond its nodes: kind, tag, part, offset.
const CELL_BYTES: u64 = 17;

fn nodes_of_type(t: &GmshType) -> usize {
    match t {
        GmshType::Cell(k) => k.num_nodes(),
        GmshType::Point => 1,
        GmshType::Line => 2,
    }
}

// ---------------------------------------------------------------------------------------
// Reader
// ---------------------------------------------------------------------------------------

struct Cur<'a> {
    d: &'a [u8],
    pos: usize,
    line: usize,
    binary: bool,
    swap: bool,
    size_t: usize,
    path: &'a Path,
    section: &'static str,
    limits: &'a Limits,
}

/// `s` as a `u64`, exactly as `str::parse::<u64>` reads it (an optional `+`, then one or
/// more ASCII digits, no overflow), without a UTF-8 check first: sizes are most of the
/// tokens of a mesh.
fn parse_size(s: &[u8]) -> Option<u64> {
    let digits = s.strip_prefix(b"+").unwrap_or(s);
    if digits.is_empty() {
        return None;
    }
    let mut v: u64 = 0;
    for &b in digits {
        let d = b.wrapping_sub(b'0');
        if d > 9 {
            return None;
        }
        v = v.checked_mul(10)?.checked_add(d as u64)?;
    }
    Some(v)
}

impl<'a> Cur<'a> {
    fn err(&self, msg: impl std::fmt::Display) -> IoError {
        if self.binary && !matches!(self.section, "MeshFormat" | "PhysicalNames" | "CalcmeshSurfaces" | "") {
            IoError::parse(self.path, None, format!("${} (binary, byte {}): {msg}", self.section, self.pos))
        } else if self.section.is_empty() {
            IoError::parse(self.path, Some(self.line), msg.to_string())
        } else {
            IoError::parse(self.path, Some(self.line), format!("${}: {msg}", self.section))
        }
    }

    fn at_end(&mut self) -> bool {
        self.skip_ws();
        self.pos >= self.d.len()
    }

    fn skip_ws(&mut self) {
        while let Some(&b) = self.d.get(self.pos) {
            if b == b'\n' {
                self.line += 1;
            } else if !(b == b' ' || b == b'\t' || b == b'\r') {
                break;
            }
            self.pos += 1;
        }
    }

    /// The rest of the current line (trimmed), consuming its newline.
    fn line(&mut self) -> &'a [u8] {
        let start = self.pos;
        let end = self.d[start..].iter().position(|&b| b == b'\n').map_or(self.d.len(), |p| start + p);
        self.pos = (end + 1).min(self.d.len());
        if end < self.d.len() {
            self.line += 1;
        }
        trim(&self.d[start..end])
    }

    fn token(&mut self) -> Result<&'a [u8], IoError> {
        self.skip_ws();
        let start = self.pos;
        while let Some(&b) = self.d.get(self.pos) {
            if b.is_ascii_whitespace() {
                break;
            }
            self.pos += 1;
        }
        if start == self.pos {
            return Err(self.err("unexpected end of file"));
        }
        Ok(&self.d[start..self.pos])
    }

    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], IoError> {
        let Some(s) = self.d.get(self.pos..self.pos + N) else {
            return Err(self.err("unexpected end of file (truncated binary data)"));
        };
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        if self.swap {
            a.reverse();
        }
        self.pos += N;
        Ok(a)
    }

    /// An `int` field.
    fn int(&mut self) -> Result<i64, IoError> {
        if self.binary {
            return Ok(i32::from_le_bytes(self.bytes::<4>()?) as i64);
        }
        let t = self.token()?;
        std::str::from_utf8(t)
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| self.err(format!("'{}' is not an integer", lossy(t))))
    }

    /// A `size_t` field.
    fn size(&mut self) -> Result<u64, IoError> {
        if self.binary {
            return Ok(if self.size_t == 8 {
                u64::from_le_bytes(self.bytes::<8>()?)
            } else {
                u32::from_le_bytes(self.bytes::<4>()?) as u64
            });
        }
        let t = self.token()?;
        parse_size(t).ok_or_else(|| self.err(format!("'{}' is not a non-negative integer", lossy(t))))
    }

    fn float(&mut self) -> Result<f64, IoError> {
        if self.binary {
            return Ok(f64::from_le_bytes(self.bytes::<8>()?));
        }
        let t = self.token()?;
        std::str::from_utf8(t)
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| self.err(format!("'{}' is not a number", lossy(t))))
    }

    /// A count that must fit in the budget (`mem_each` bytes of memory per item) and in
    /// what is left of the file (`min_bytes_each` bytes of file per item).
    fn count(&mut self, what: &str, min_bytes_each: usize, mem_each: u64) -> Result<usize, IoError> {
        let n = self.size()?;
        self.claim(&format!("${} ({n} {what} entries)", self.section), n, mem_each)?;
        let left = (self.d.len() - self.pos.min(self.d.len())) as u64;
        if n > left / min_bytes_each.max(1) as u64 + 1 {
            return Err(self.err(format!("{what} count {n} is larger than the file can hold (truncated or corrupt)")));
        }
        Ok(n as usize)
    }

    /// Refuses `n` items of `mem_each` bytes over the budget, before they are read.
    fn claim(&self, what: &str, n: u64, mem_each: u64) -> Result<(), IoError> {
        self.limits.check_items(self.path, what, n, mem_each)
    }

    fn expect_end(&mut self, name: &str) -> Result<(), IoError> {
        self.skip_ws();
        let l = self.line();
        if l != format!("$End{name}").as_bytes() {
            return Err(self.err(format!("expected $End{name}, found '{}'", lossy(&l[..l.len().min(40)]))));
        }
        Ok(())
    }

    /// Skips an unknown section up to and including its `$End` line.
    fn skip_section(&mut self, name: &str) -> Result<(), IoError> {
        let end = format!("$End{name}");
        loop {
            if self.pos >= self.d.len() {
                return Err(self.err(format!("section ${name} has no {end}")));
            }
            let l = self.line();
            if l == end.as_bytes() {
                return Ok(());
            }
        }
    }
}

fn trim(s: &[u8]) -> &[u8] {
    let a = s.iter().position(|b| !b.is_ascii_whitespace()).unwrap_or(s.len());
    let b = s.iter().rposition(|b| !b.is_ascii_whitespace()).map_or(a, |p| p + 1);
    &s[a..b]
}

fn lossy(s: &[u8]) -> String {
    String::from_utf8_lossy(s).into_owned()
}

/// Element sets (dims 2, 3) and node sets (dims 0, 1) under construction, by name.
#[derive(Default)]
struct Sets {
    names: Vec<String>,
    members: Vec<Vec<u32>>,
    by_name: HashMap<String, usize>,
}

impl Sets {
    fn index(&mut self, name: &str) -> usize {
        if let Some(&i) = self.by_name.get(name) {
            return i;
        }
        self.names.push(name.to_string());
        self.members.push(Vec::new());
        self.by_name.insert(name.to_string(), self.names.len() - 1);
        self.names.len() - 1
    }

    fn into_named(self, len: usize) -> Vec<NamedSet> {
        let mut mark = vec![false; len];
        self.names
            .into_iter()
            .zip(self.members)
            .map(|(name, m)| {
                let mut out = Vec::with_capacity(m.len());
                for &i in &m {
                    if !mark[i as usize] {
                        mark[i as usize] = true;
                        out.push(i);
                    }
                }
                for &i in &out {
                    mark[i as usize] = false;
                }
                NamedSet { name, members: out }
            })
            .collect()
    }
}

/// A `$CalcmeshSurfaces` entry before element tags are resolved: name, faces, line.
type RawSurface = (String, Vec<(u64, u8)>, usize);

struct Reader<'a> {
    cur: Cur<'a>,
    names: HashMap<(i64, i64), String>,
    entity_phys: HashMap<(i64, i64), Vec<i64>>,
    mesh: VolumeMesh,
    conn_tags: Vec<u64>,
    /// `(first cell index, line of the block header)`.
    cell_blocks: Vec<(u32, usize)>,
    elsets: Sets,
    nsets: Sets,
    /// Node tags of point/line elements per node set, resolved at the end.
    nset_tags: Vec<(usize, u64, usize)>,
    /// `(name, (element tag, local face), line)` per surface.
    surfaces: Vec<RawSurface>,
    have_nodes: bool,
    have_elements: bool,
    skipped: Vec<String>,
    ignored_lines: usize,
}

/// Parses MSH 4.1 data held in memory; `path` names it in errors.
pub fn parse_msh(path: &Path, bytes: &[u8]) -> Result<VolumeMesh, IoError> {
    parse_msh_with(path, bytes, &Limits::default())
}

/// [`parse_msh`] within a memory budget.
pub fn parse_msh_with(path: &Path, bytes: &[u8], limits: &Limits) -> Result<VolumeMesh, IoError> {
    let mut r = Reader {
        cur: Cur { d: bytes, pos: 0, line: 1, binary: false, swap: false, size_t: 8, path, section: "", limits },
        names: HashMap::new(),
        entity_phys: HashMap::new(),
        mesh: VolumeMesh::new(),
        conn_tags: Vec::new(),
        cell_blocks: Vec::new(),
        elsets: Sets::default(),
        nsets: Sets::default(),
        nset_tags: Vec::new(),
        surfaces: Vec::new(),
        have_nodes: false,
        have_elements: false,
        skipped: Vec::new(),
        ignored_lines: 0,
    };
    r.run()?;
    r.finish()
}

impl<'a> Reader<'a> {
    fn run(&mut self) -> Result<(), IoError> {
        if self.cur.at_end() {
            return Err(IoError::parse(self.cur.path, None, "empty file"));
        }
        let mut first = true;
        while !self.cur.at_end() {
            self.cur.section = "";
            let l = self.cur.line();
            let Some(name) = l.strip_prefix(b"$") else {
                return Err(self.cur.err(format!(
                    "expected a section header such as $Nodes, found '{}'",
                    lossy(&l[..l.len().min(40)])
                )));
            };
            let name = lossy(name);
            if first && name != "MeshFormat" {
                return Err(self.cur.err("not a Gmsh MSH file: it does not start with $MeshFormat"));
            }
            first = false;
            match name.as_str() {
                "MeshFormat" => self.mesh_format()?,
                "PhysicalNames" => self.physical_names()?,
                "Entities" => self.entities()?,
                "Nodes" => self.nodes()?,
                "Elements" => self.elements()?,
                "CalcmeshSurfaces" => self.calcmesh_surfaces()?,
                other => {
                    self.skipped.push(other.to_string());
                    self.cur.skip_section(other)?;
                }
            }
        }
        Ok(())
    }

    fn mesh_format(&mut self) -> Result<(), IoError> {
        self.cur.section = "MeshFormat";
        let l = self.cur.line();
        let f: Vec<&[u8]> = l.split(|b| b.is_ascii_whitespace()).filter(|t| !t.is_empty()).collect();
        let bad = || self.cur.err(format!("expected 'version file-type data-size', found '{}'", lossy(l)));
        if f.len() != 3 {
            return Err(bad());
        }
        let version = lossy(f[0]);
        if !(version == "4.1" || version.starts_with("4.1")) {
            return Err(IoError::unsupported(
                self.cur.path,
                format!(
                    "MSH version {version}; calcmesh reads MSH 4.1: convert with \
                     `gmsh in.msh -save -format msh41 -o out.msh` (or meshio)"
                ),
            ));
        }
        let ftype = lossy(f[1]);
        let dsize: usize = lossy(f[2]).parse().map_err(|_| bad())?;
        match ftype.as_str() {
            "0" => {}
            "1" => {
                if dsize != 8 && dsize != 4 {
                    return Err(self.cur.err(format!("data-size {dsize} is not supported (expected 8 or 4)")));
                }
                self.cur.size_t = dsize;
                let one = self.cur.bytes::<4>()?;
                if i32::from_le_bytes(one) == 1 {
                    self.cur.swap = false;
                } else if i32::from_be_bytes(one) == 1 {
                    self.cur.swap = true;
                } else {
                    return Err(self.cur.err("binary file without the endianness marker (the integer 1)"));
                }
                self.cur.binary = true;
            }
            _ => return Err(bad()),
        }
        self.cur.expect_end("MeshFormat")
    }

    fn physical_names(&mut self) -> Result<(), IoError> {
        self.cur.section = "PhysicalNames";
        self.cur.skip_ws();
        let l = self.cur.line();
        let n: usize = lossy(l).trim().parse().map_err(|_| self.cur.err(format!("bad count '{}'", lossy(l))))?;
        for _ in 0..n {
            self.cur.skip_ws();
            let l = self.cur.line();
            let s = lossy(l);
            let mut it = s.splitn(3, char::is_whitespace);
            let (Some(d), Some(t), Some(rest)) = (it.next(), it.next(), it.next()) else {
                return Err(self.cur.err(format!("expected 'dim tag \"name\"', found '{s}'")));
            };
            let (Ok(d), Ok(t)) = (d.parse::<i64>(), t.parse::<i64>()) else {
                return Err(self.cur.err(format!("expected 'dim tag \"name\"', found '{s}'")));
            };
            let name = rest.trim().trim_matches('"').to_string();
            self.names.insert((d, t), name);
        }
        self.cur.expect_end("PhysicalNames")
    }

    fn entities(&mut self) -> Result<(), IoError> {
        self.cur.section = "Entities";
        let counts = [self.cur.size()?, self.cur.size()?, self.cur.size()?, self.cur.size()?];
        for (dim, &n) in counts.iter().enumerate() {
            for _ in 0..n {
                let tag = self.cur.int()?;
                for _ in 0..(if dim == 0 { 3 } else { 6 }) {
                    self.cur.float()?;
                }
                let np = self.cur.count("physical tag", 4, 8)?;
                let mut phys = Vec::with_capacity(np);
                for _ in 0..np {
                    phys.push(self.cur.int()?);
                }
                if dim > 0 {
                    let nb = self.cur.count("bounding entity", 4, 0)?;
                    for _ in 0..nb {
                        self.cur.int()?;
                    }
                }
                self.entity_phys.insert((dim as i64, tag), phys);
            }
        }
        self.cur.expect_end("Entities")
    }

    fn nodes(&mut self) -> Result<(), IoError> {
        self.cur.section = "Nodes";
        let nblocks = self.cur.count("node block", 8, 0)?;
        let total = self.cur.count("node", 8, NODE_BYTES)?;
        self.cur.size()?;
        self.cur.size()?;
        self.mesh.nodes.reserve(total);
        self.mesh.node_ids.reserve(total);
        for _ in 0..nblocks {
            let edim = self.cur.int()?;
            let _etag = self.cur.int()?;
            let param = self.cur.int()?;
            let n = self.cur.count("node", 8, NODE_BYTES)?;
            let held = (self.mesh.nodes.len() + n) as u64;
            self.cur.claim(&format!("$Nodes ({held} nodes so far)"), held, NODE_BYTES)?;
            for _ in 0..n {
                let t = self.cur.size()?;
                self.mesh.node_ids.push(t);
            }
            let extra = if param != 0 { edim.clamp(0, 3) as usize } else { 0 };
            for k in 0..n {
                let p = [self.cur.float()?, self.cur.float()?, self.cur.float()?];
                if !p.iter().all(|x| x.is_finite()) {
                    let id = self.mesh.node_ids[self.mesh.node_ids.len() - n + k];
                    return Err(self.cur.err(format!("node {id} has a non-finite coordinate {p:?}")));
                }
                self.mesh.nodes.push(p);
                for _ in 0..extra {
                    self.cur.float()?;
                }
            }
        }
        if self.mesh.nodes.len() != total {
            tracing::warn!(
                "{}: $Nodes announces {total} nodes but holds {}",
                self.cur.path.display(),
                self.mesh.nodes.len()
            );
        }
        self.have_nodes = true;
        if self.cur.binary {
            self.cur.skip_ws();
        }
        self.cur.expect_end("Nodes")
    }

    fn group_name(&self, dim: i64, tag: i64) -> String {
        self.names.get(&(dim, tag)).cloned().unwrap_or_else(|| format!("physical_{dim}_{tag}"))
    }

    fn elements(&mut self) -> Result<(), IoError> {
        self.cur.section = "Elements";
        let nblocks = self.cur.count("element block", 8, 0)?;
        let total = self.cur.count("element", 8, 8)?;
        self.cur.size()?;
        self.cur.size()?;
        self.mesh.kinds.reserve(total);
        for _ in 0..nblocks {
            self.cur.skip_ws();
            let header_line = self.cur.line;
            let edim = self.cur.int()?;
            let etag = self.cur.int()?;
            let etype = self.cur.int()?;
            let n = self.cur.count("element", 8, 8)?;
            let ty = from_gmsh_type(etype).map_err(|m| {
                if m.starts_with("unknown") {
                    self.cur.err(format!("element block of entity ({edim}, {etag}): {m}"))
                } else {
                    IoError::unsupported(
                        self.cur.path,
                        format!("element block of entity ({edim}, {etag}) at line {header_line}: {m}"),
                    )
                }
            })?;
            let nn = nodes_of_type(&ty);
            let phys = self.entity_phys.get(&(edim, etag)).cloned().unwrap_or_default();
            // cells: kind, id, part, offset and 8 + 4 bytes per node; point and line
            // elements: a (set, node, line) record per node and set
            let each = match ty {
                GmshType::Cell(_) => CELL_BYTES + 12 * nn as u64,
                _ => 24 * (nn * phys.len()) as u64,
            };
            let held = match ty {
                GmshType::Cell(_) => {
                    self.mesh.kinds.len() as u64 * (CELL_BYTES + 12) + self.conn_tags.len() as u64 * 12
                }
                _ => self.nset_tags.len() as u64 * 24,
            };
            let what = format!("$Elements (the elements so far and the {n} of the block at line {header_line})");
            self.cur.limits.check(self.cur.path, &what, held.saturating_add((n as u64).saturating_mul(each)))?;
            match ty {
                GmshType::Cell(kind) => {
                    let part_name = phys.first().map(|&t| self.group_name(edim, t)).unwrap_or_default();
                    let part = self.mesh.part_index(&part_name);
                    let sets: Vec<usize> = phys
                        .iter()
                        .map(|&t| {
                            let name = self.group_name(edim, t);
                            self.elsets.index(&name)
                        })
                        .collect();
                    let start = self.mesh.kinds.len() as u32;
                    self.cell_blocks.push((start, header_line));
                    for _ in 0..n {
                        let tag = self.cur.size()?;
                        for _ in 0..nn {
                            let t = self.cur.size()?;
                            self.conn_tags.push(t);
                        }
                        self.mesh.kinds.push(kind);
                        self.mesh.cell_ids.push(tag);
                        self.mesh.cell_part.push(part);
                    }
                    let end = self.mesh.kinds.len() as u32;
                    for s in sets {
                        self.elsets.members[s].extend(start..end);
                    }
                }
                GmshType::Point | GmshType::Line => {
                    let sets: Vec<usize> = phys
                        .iter()
                        .map(|&t| {
                            let name = self.group_name(edim, t);
                            self.nsets.index(&name)
                        })
                        .collect();
                    if sets.is_empty() && matches!(ty, GmshType::Line) {
                        self.ignored_lines += n;
                    }
                    for _ in 0..n {
                        self.cur.size()?;
                        for _ in 0..nn {
                            let t = self.cur.size()?;
                            for &s in &sets {
                                self.nset_tags.push((s, t, header_line));
                            }
                        }
                    }
                }
            }
        }
        if self.mesh.kinds.len() > u32::MAX as usize || self.conn_tags.len() > u32::MAX as usize {
            return Err(self.cur.err("too many elements"));
        }
        self.have_elements = true;
        if self.cur.binary {
            self.cur.skip_ws();
        }
        self.cur.expect_end("Elements")
    }

    fn calcmesh_surfaces(&mut self) -> Result<(), IoError> {
        self.cur.section = "CalcmeshSurfaces";
        let bin = self.cur.binary;
        self.cur.binary = false;
        let r = (|| {
            let n = self.cur.count("surface", 4, 48)?;
            for _ in 0..n {
                self.cur.skip_ws();
                let line = self.cur.line;
                let l = self.cur.line();
                let s = lossy(l);
                let Some((name, count)) = s.rsplit_once(char::is_whitespace) else {
                    return Err(self.cur.err(format!("expected '\"name\" count', found '{s}'")));
                };
                let name = name.trim().trim_matches('"').to_string();
                let count: u64 = count.parse().map_err(|_| self.cur.err(format!("bad face count '{count}'")))?;
                self.cur.claim(&format!("$CalcmeshSurfaces, surface {name} ({count} faces)"), count, 16)?;
                // a face takes at least 4 bytes of text ("1 0\n")
                let left = (self.cur.d.len() - self.cur.pos.min(self.cur.d.len())) as u64;
                if count > left / 4 + 1 {
                    return Err(self.cur.err(format!("surface {name}: {count} faces is more than the file can hold")));
                }
                let mut faces = Vec::with_capacity(count as usize);
                for _ in 0..count {
                    let e = self.cur.size()?;
                    let f = self.cur.size()?;
                    if f > 5 {
                        return Err(self.cur.err(format!("surface {name}: face index {f} is out of range 0..5")));
                    }
                    faces.push((e, f as u8));
                }
                self.surfaces.push((name, faces, line));
            }
            self.cur.expect_end("CalcmeshSurfaces")
        })();
        self.cur.binary = bin;
        r
    }

    fn finish(mut self) -> Result<VolumeMesh, IoError> {
        let path = self.cur.path;
        if !self.have_nodes || !self.have_elements {
            return Err(IoError::parse(path, None, "no $Nodes or no $Elements section"));
        }
        let node_map = IdMap::build(&self.mesh.node_ids).map_err(|(_, b)| {
            IoError::parse(path, None, format!("$Nodes: node tag {} appears twice", self.mesh.node_ids[b]))
        })?;
        if self.mesh.kinds.is_empty() {
            return Err(IoError::parse(
                path,
                None,
                format!(
                    "no volume or surface elements (only points/lines, or none) among {} nodes",
                    self.mesh.nodes.len()
                ),
            ));
        }
        let mut offsets = Vec::with_capacity(self.mesh.kinds.len() + 1);
        offsets.push(0u32);
        let mut acc = 0u32;
        for &k in &self.mesh.kinds {
            acc += k.num_nodes() as u32;
            offsets.push(acc);
        }
        let mut conn = Vec::with_capacity(self.conn_tags.len());
        for (pos, &t) in self.conn_tags.iter().enumerate() {
            match node_map.get(t) {
                Some(i) => conn.push(i),
                None => {
                    let cell = offsets.partition_point(|&o| o as usize <= pos) - 1;
                    let b = self.cell_blocks.partition_point(|&(s, _)| s as usize <= cell) - 1;
                    let line = if self.cur.binary { None } else { Some(self.cell_blocks[b].1) };
                    return Err(IoError::parse(
                        path,
                        line,
                        format!(
                            "$Elements: element {} refers to node {t}, which $Nodes does not define",
                            self.mesh.cell_ids[cell]
                        ),
                    ));
                }
            }
        }
        self.mesh.offsets = offsets;
        self.mesh.connectivity = conn;
        let cell_map = IdMap::build(&self.mesh.cell_ids).map_err(|(_, b)| {
            IoError::parse(path, None, format!("$Elements: element tag {} appears twice", self.mesh.cell_ids[b]))
        })?;
        for (s, t, line) in std::mem::take(&mut self.nset_tags) {
            let i = node_map.get(t).ok_or_else(|| {
                IoError::parse(
                    path,
                    (!self.cur.binary).then_some(line),
                    format!("$Elements: a point/line element of node set {} refers to node {t}, which $Nodes does not define", self.nsets.names[s]),
                )
            })?;
            self.nsets.members[s].push(i);
        }
        // named groups without elements are empty sets
        let mut named: Vec<(&(i64, i64), &String)> = self.names.iter().collect();
        named.sort();
        for ((d, _), name) in named {
            if *d >= 2 {
                self.elsets.index(name);
            } else {
                self.nsets.index(name);
            }
        }
        let nc = self.mesh.kinds.len();
        let nn = self.mesh.nodes.len();
        self.mesh.element_sets = std::mem::take(&mut self.elsets).into_named(nc);
        self.mesh.node_sets = std::mem::take(&mut self.nsets).into_named(nn);
        for (name, faces, line) in std::mem::take(&mut self.surfaces) {
            let mut out = Vec::with_capacity(faces.len());
            for (e, f) in faces {
                let c = cell_map.get(e).ok_or_else(|| {
                    IoError::parse(
                        path,
                        Some(line),
                        format!("$CalcmeshSurfaces: surface {name} names element {e}, which $Elements does not define"),
                    )
                })?;
                if f as usize >= self.mesh.kinds[c as usize].faces().len() {
                    return Err(IoError::parse(
                        path,
                        Some(line),
                        format!("$CalcmeshSurfaces: surface {name}: element {e} has no face {f}"),
                    ));
                }
                out.push((c, f));
            }
            self.mesh.surfaces.push(FaceSet { name, faces: out });
        }
        if !self.skipped.is_empty() {
            tracing::warn!("{}: skipped sections calcmesh does not read: {}", path.display(), self.skipped.join(", "));
        }
        if self.ignored_lines > 0 {
            tracing::warn!(
                "{}: {} line elements outside any physical group were ignored",
                path.display(),
                self.ignored_lines
            );
        }
        crate::structure::check_structure(path, &self.mesh)?;
        Ok(self.mesh)
    }
}

// ---------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------

/// Token output in ASCII or binary.
struct Out {
    bin: bool,
    buf: Vec<u8>,
}

impl Out {
    fn i(&mut self, v: i32) {
        if self.bin {
            self.buf.extend_from_slice(&v.to_le_bytes());
        } else {
            if v < 0 {
                self.buf.push(b'-');
            }
            push_u64(&mut self.buf, v.unsigned_abs() as u64);
            self.buf.push(b' ');
        }
    }
    fn s(&mut self, v: u64) {
        if self.bin {
            self.buf.extend_from_slice(&v.to_le_bytes());
        } else {
            push_u64(&mut self.buf, v);
            self.buf.push(b' ');
        }
    }
    fn f(&mut self, v: f64) {
        if self.bin {
            self.buf.extend_from_slice(&v.to_le_bytes());
        } else {
            push_f64(&mut self.buf, v);
            self.buf.push(b' ');
        }
    }
    /// Ends a line (ASCII only).
    fn nl(&mut self) {
        if !self.bin {
            if self.buf.last() == Some(&b' ') {
                self.buf.pop();
            }
            self.buf.push(b'\n');
        }
    }
    fn text(&mut self, s: &str) {
        self.buf.extend_from_slice(s.as_bytes());
    }
    /// Ends a binary section's data before its `$End` line.
    fn end_binary(&mut self) {
        if self.bin {
            self.buf.push(b'\n');
        }
    }
}

struct Entity {
    dim: u8,
    tag: i32,
    phys: Vec<i32>,
    /// Cells per kind (blocks), or node indices for point entities.
    blocks: Vec<(CellKind, Vec<u32>)>,
    points: Vec<u32>,
}

fn dim_of(kind: CellKind) -> u8 {
    if kind.is_volume() {
        3
    } else {
        2
    }
}

/// What a `.msh` written from `mesh` does not keep, or keeps where only calcmesh reads it,
/// one sentence each, for a converter to warn about; empty when the file holds the mesh
/// exactly as calcmesh will read it back.
pub fn conversion_losses(mesh: &VolumeMesh) -> Vec<String> {
    let mut out = Vec::new();
    if !mesh.surfaces.is_empty() {
        let names: Vec<&str> = mesh.surfaces.iter().map(|s| s.name.as_str()).collect();
        out.push(format!(
            "surfaces {}: kept in calcmesh's own $CalcmeshSurfaces section, which calcmesh reads back and Gmsh and \
             meshio skip (write .inp or .vtu to use them in other tools)",
            names.join(", ")
        ));
    }
    let reordered: Vec<&str> = mesh
        .element_sets
        .iter()
        .chain(&mesh.node_sets)
        .filter(|s| {
            let mut seen = std::collections::HashSet::with_capacity(s.members.len());
            !s.members.iter().all(|m| seen.insert(*m))
        })
        .map(|s| s.name.as_str())
        .collect();
    if !reordered.is_empty() {
        out.push(format!("sets {}: repeated members are kept once", reordered.join(", ")));
    }
    // parts, as the writer turns them into physical groups
    let nc = mesh.num_cells();
    let mut cells_of = vec![Vec::new(); mesh.part_names.len()];
    for c in 0..nc {
        cells_of[mesh.cell_part[c] as usize].push(c as u32);
    }
    let (mut empty, mut own, mut dropped) = (Vec::new(), Vec::new(), Vec::new());
    for (p, name) in mesh.part_names.iter().enumerate() {
        if name.is_empty() {
            continue;
        }
        match mesh.element_sets.iter().find(|s| &s.name == name) {
            _ if cells_of[p].is_empty() => empty.push(name.as_str()),
            None => own.push(name.as_str()),
            Some(s) => {
                let inside = s.members.iter().filter(|&&m| mesh.cell_part[m as usize] as usize == p).count();
                if inside != cells_of[p].len() {
                    dropped.push(name.as_str());
                }
            }
        }
    }
    if !empty.is_empty() {
        out.push(format!("parts {} have no cells and are not written", empty.join(", ")));
    }
    if !own.is_empty() {
        out.push(format!(
            "parts {}: written as physical groups of their own, they come back as element sets too",
            own.join(", ")
        ));
    }
    if !dropped.is_empty() {
        out.push(format!(
            "parts {}: not written (the element set of the same name does not hold all their cells), their cells \
             come back in the part of their first physical group",
            dropped.join(", ")
        ));
    }
    // cells come back grouped by entity (dimension, part, sets) and kind, as written
    let mut memberships = vec![Vec::new(); nc];
    for (s, set) in mesh.element_sets.iter().enumerate() {
        for &m in &set.members {
            memberships[m as usize].push(s as u32);
        }
    }
    let mut entity: HashMap<(u8, u32, Vec<u32>), usize> = HashMap::new();
    let mut kind_rank: HashMap<(usize, CellKind), usize> = HashMap::new();
    let mut key = Vec::with_capacity(nc);
    for (c, sets) in memberships.iter_mut().enumerate() {
        sets.sort_unstable();
        sets.dedup();
        let d = dim_of(mesh.kinds[c]);
        let n = entity.len();
        let e = *entity.entry((d, mesh.cell_part[c], std::mem::take(sets))).or_insert(n);
        let n = kind_rank.len();
        let k = *kind_rank.entry((e, mesh.kinds[c])).or_insert(n);
        key.push((3 - d, e, k));
    }
    if key.windows(2).any(|w| w[0] > w[1]) {
        out.push(
            "cells come back grouped by dimension, part, element sets and kind (their ids are kept, their order in \
             the file is not)"
                .to_string(),
        );
    }
    out
}

/// Writes `mesh` as MSH 4.1 in the given encoding (atomically).
pub fn write_msh_with(path: &Path, mesh: &VolumeMesh, encoding: MshEncoding) -> Result<(), IoError> {
    check_writable(path, mesh)?;
    let groups = physical_groups(path, mesh);
    let (mut entities, mut dim_count) = cell_entities(mesh, &groups);
    point_entities(mesh, &groups, &mut entities, &mut dim_count);
    let host = node_host(&mut entities, &mut dim_count);
    let bin = encoding == MshEncoding::Binary;
    let mut o = Out { bin, buf: Vec::with_capacity(64 * (mesh.num_nodes() + mesh.num_cells()) + 1024) };
    put_header(&mut o, &groups);
    let mut by_dim: [Vec<&Entity>; 4] = Default::default();
    for e in &entities {
        by_dim[e.dim as usize].push(e);
    }
    put_entities(&mut o, mesh, &by_dim);
    put_nodes(&mut o, mesh, host);
    put_elements(&mut o, mesh, &entities, &by_dim);
    put_surfaces(&mut o, mesh);
    let buf = o.buf;
    write_atomic_with(path, |w| w.write_all(&buf).map_err(|e| IoError::os(path, e)))
}

/// Refuses what MSH cannot hold: an id 0, a name with a quote or newline (and checks the
/// structure, so that a bad index is an error, not a panic).
fn check_writable(path: &Path, mesh: &VolumeMesh) -> Result<(), IoError> {
    crate::structure::check_structure(path, mesh)?;
    if mesh.node_ids.contains(&0) || mesh.cell_ids.contains(&0) {
        return Err(IoError::unsupported(path, "node or element id 0: Gmsh tags must be ≥ 1"));
    }
    for n in mesh.element_sets.iter().chain(&mesh.node_sets).map(|s| &s.name).chain(&mesh.part_names) {
        if n.contains(['"', '\n']) {
            return Err(IoError::unsupported(
                path,
                format!("name {n:?} has a quote or newline and cannot be written to MSH"),
            ));
        }
    }
    for s in &mesh.surfaces {
        if s.name.contains(['"', '\n']) {
            return Err(IoError::unsupported(path, format!("surface name {:?} cannot be written to MSH", s.name)));
        }
    }
    Ok(())
}

/// The physical groups of a mesh, and which of them each element set, part and node set
/// is written as.
struct Groups {
    /// `(dimension, tag, name)`, in tag order.
    names: Vec<(u8, i32, String)>,
    /// The tag of each element set, per dimension (2 and 3 are used).
    set_tag: Vec<[Option<i32>; 4]>,
    /// The tag of each part, per dimension: its own group, or that of the element set of
    /// the same name when the set holds all its cells.
    part_tag: Vec<[Option<i32>; 4]>,
    /// The tag of each node set (dimension 0).
    node_set_tag: Vec<i32>,
}

/// Numbers the physical groups: the element sets first (a 3-D group, then a 2-D one,
/// for the dimensions of their cells), then the parts that have no element set of their
/// name, then the node sets.
fn physical_groups(path: &Path, mesh: &VolumeMesh) -> Groups {
    let nc = mesh.num_cells();
    let mut names: Vec<(u8, i32, String)> = Vec::new();
    let mut next_tag = 1i32;
    // element set -> tag per dim (index 2, 3)
    let mut set_tag: Vec<[Option<i32>; 4]> = vec![[None; 4]; mesh.element_sets.len()];
    for (s, set) in mesh.element_sets.iter().enumerate() {
        let mut dims = [false; 4];
        for &m in &set.members {
            dims[dim_of(mesh.kinds[m as usize]) as usize] = true;
        }
        if !dims[2] && !dims[3] {
            dims[3] = true; // an empty set: a named group without elements
        }
        for d in [3usize, 2] {
            if dims[d] {
                set_tag[s][d] = Some(next_tag);
                names.push((d as u8, next_tag, set.name.clone()));
                next_tag += 1;
            }
        }
    }
    // part -> group tag per dim
    let np = mesh.part_names.len();
    let mut part_cells = vec![0usize; np];
    let mut part_dims = vec![[false; 4]; np];
    for c in 0..nc {
        let p = mesh.cell_part[c] as usize;
        part_cells[p] += 1;
        part_dims[p][dim_of(mesh.kinds[c]) as usize] = true;
    }
    let mut part_tag: Vec<[Option<i32>; 4]> = vec![[None; 4]; np];
    for (p, pname) in mesh.part_names.iter().enumerate() {
        if pname.is_empty() || part_cells[p] == 0 {
            continue;
        }
        match mesh.element_sets.iter().position(|s| &s.name == pname) {
            Some(s) => {
                let inside =
                    mesh.element_sets[s].members.iter().filter(|&&m| mesh.cell_part[m as usize] as usize == p).count();
                if inside == part_cells[p] {
                    part_tag[p] = set_tag[s];
                } else {
                    tracing::warn!(
                        "{}: part '{pname}' is not written as a physical group: the element set of that name does not hold all its cells",
                        path.display()
                    );
                }
            }
            None => {
                for d in [3usize, 2] {
                    if part_dims[p][d] {
                        part_tag[p][d] = Some(next_tag);
                        names.push((d as u8, next_tag, pname.clone()));
                        next_tag += 1;
                    }
                }
            }
        }
    }
    let mut node_set_tag = Vec::with_capacity(mesh.node_sets.len());
    for set in &mesh.node_sets {
        node_set_tag.push(next_tag);
        names.push((0, next_tag, set.name.clone()));
        next_tag += 1;
    }
    Groups { names, set_tag, part_tag, node_set_tag }
}

/// The element sets of each cell, as CSR `(offsets, members)`: cell `c` is in the sets
/// `members[offsets[c]..offsets[c + 1]]`, in set order.
fn cell_set_memberships(mesh: &VolumeMesh) -> (Vec<u32>, Vec<u32>) {
    let nc = mesh.num_cells();
    let mut cnt = vec![0u32; nc + 1];
    for set in &mesh.element_sets {
        for &m in &set.members {
            cnt[m as usize + 1] += 1;
        }
    }
    for i in 0..nc {
        cnt[i + 1] += cnt[i];
    }
    let mut fill = cnt.clone();
    let mut memb = vec![0u32; cnt[nc] as usize];
    for (s, set) in mesh.element_sets.iter().enumerate() {
        for &m in &set.members {
            memb[fill[m as usize] as usize] = s as u32;
            fill[m as usize] += 1;
        }
    }
    (cnt, memb)
}

/// One entity per (dimension, part, element sets) of the cells, in the order of their
/// first cell, with its cells in blocks by kind; and the number of entities per
/// dimension.
fn cell_entities(mesh: &VolumeMesh, g: &Groups) -> (Vec<Entity>, [i32; 4]) {
    let nc = mesh.num_cells();
    let (cnt, memb) = cell_set_memberships(mesh);
    let mut entities: Vec<Entity> = Vec::new();
    let mut ent_by_key: HashMap<(u8, u32, Vec<u32>), usize> = HashMap::new();
    let mut dim_count = [0i32; 4];
    for c in 0..nc {
        let kind = mesh.kinds[c];
        let d = dim_of(kind);
        let mut sets: Vec<u32> = memb[cnt[c] as usize..cnt[c + 1] as usize].to_vec();
        sets.sort_unstable();
        sets.dedup();
        let p = mesh.cell_part[c];
        let key = (d, p, sets);
        let e = match ent_by_key.get(&key) {
            Some(&e) => e,
            None => {
                dim_count[d as usize] += 1;
                let mut phys = Vec::new();
                if let Some(t) = g.part_tag[p as usize][d as usize] {
                    phys.push(t);
                }
                for &s in &key.2 {
                    if let Some(t) = g.set_tag[s as usize][d as usize] {
                        if !phys.contains(&t) {
                            phys.push(t);
                        }
                    }
                }
                entities.push(Entity {
                    dim: d,
                    tag: dim_count[d as usize],
                    phys,
                    blocks: Vec::new(),
                    points: Vec::new(),
                });
                ent_by_key.insert(key, entities.len() - 1);
                entities.len() - 1
            }
        };
        let ent = &mut entities[e];
        match ent.blocks.iter_mut().find(|(k, _)| *k == kind) {
            Some((_, v)) => v.push(c as u32),
            None => ent.blocks.push((kind, vec![c as u32])),
        }
    }
    (entities, dim_count)
}

/// One point entity per combination of node sets, holding the nodes in exactly those
/// sets, in the order of their first appearance.
fn point_entities(mesh: &VolumeMesh, g: &Groups, entities: &mut Vec<Entity>, dim_count: &mut [i32; 4]) {
    let mut node_memb: Vec<Vec<u32>> = Vec::new();
    let mut node_slot: HashMap<u32, usize> = HashMap::new();
    let mut order: Vec<u32> = Vec::new();
    for (s, set) in mesh.node_sets.iter().enumerate() {
        for &n in &set.members {
            let slot = *node_slot.entry(n).or_insert_with(|| {
                node_memb.push(Vec::new());
                order.push(n);
                node_memb.len() - 1
            });
            if !node_memb[slot].contains(&(s as u32)) {
                node_memb[slot].push(s as u32);
            }
        }
    }
    let mut point_ent: HashMap<Vec<u32>, usize> = HashMap::new();
    for (slot, &n) in order.iter().enumerate() {
        let mut key = node_memb[slot].clone();
        key.sort_unstable();
        let e = match point_ent.get(&key) {
            Some(&e) => e,
            None => {
                dim_count[0] += 1;
                let phys = key.iter().map(|&s| g.node_set_tag[s as usize]).collect();
                entities.push(Entity { dim: 0, tag: dim_count[0], phys, blocks: Vec::new(), points: Vec::new() });
                point_ent.insert(key, entities.len() - 1);
                entities.len() - 1
            }
        };
        entities[e].points.push(n);
    }
}

/// The entity that hosts every node (the first volume, else surface, else point entity;
/// an empty volume entity is added when there is none).
fn node_host(entities: &mut Vec<Entity>, dim_count: &mut [i32; 4]) -> (u8, i32) {
    let host = entities
        .iter()
        .filter(|e| e.dim == 3)
        .chain(entities.iter().filter(|e| e.dim == 2))
        .chain(entities.iter().filter(|e| e.dim == 0))
        .map(|e| (e.dim, e.tag))
        .next();
    match host {
        Some(h) => h,
        None => {
            dim_count[3] += 1;
            entities.push(Entity {
                dim: 3,
                tag: dim_count[3],
                phys: Vec::new(),
                blocks: Vec::new(),
                points: Vec::new(),
            });
            (3, dim_count[3])
        }
    }
}

/// `$MeshFormat` and `$PhysicalNames`.
fn put_header(o: &mut Out, g: &Groups) {
    let bin = o.bin;
    o.text("$MeshFormat\n");
    o.text(if bin { "4.1 1 8\n" } else { "4.1 0 8\n" });
    if bin {
        o.i(1);
        o.text("\n");
    }
    o.text("$EndMeshFormat\n");
    if !g.names.is_empty() {
        o.text("$PhysicalNames\n");
        o.text(&format!("{}\n", g.names.len()));
        for (d, t, name) in &g.names {
            o.text(&format!("{d} {t} \"{name}\"\n"));
        }
        o.text("$EndPhysicalNames\n");
    }
}

/// `$Entities`, by dimension.
fn put_entities(o: &mut Out, mesh: &VolumeMesh, by_dim: &[Vec<&Entity>; 4]) {
    o.text("$Entities\n");
    for d in 0..4 {
        o.s(by_dim[d].len() as u64);
    }
    o.nl();
    for d in 0..4 {
        for e in &by_dim[d] {
            o.i(e.tag);
            if d == 0 {
                let p = mesh.nodes[e.points[0] as usize];
                p.iter().for_each(|&x| o.f(x));
            } else {
                let (lo, hi) = entity_box(mesh, e).unwrap_or(([0.0; 3], [0.0; 3]));
                lo.iter().chain(hi.iter()).for_each(|&x| o.f(x));
            }
            o.s(e.phys.len() as u64);
            e.phys.iter().for_each(|&t| o.i(t));
            if d > 0 {
                o.s(0);
            }
            o.nl();
        }
    }
    o.end_binary();
    o.text("$EndEntities\n");
}

/// `$Nodes`: one block, in the host entity.
fn put_nodes(o: &mut Out, mesh: &VolumeMesh, host: (u8, i32)) {
    let nn = mesh.num_nodes();
    o.text("$Nodes\n");
    let (min_id, max_id) =
        (mesh.node_ids.iter().min().copied().unwrap_or(0), mesh.node_ids.iter().max().copied().unwrap_or(0));
    o.s(if nn > 0 { 1 } else { 0 });
    o.s(nn as u64);
    o.s(min_id);
    o.s(max_id);
    o.nl();
    if nn > 0 {
        o.i(host.0 as i32);
        o.i(host.1);
        o.i(0);
        o.s(nn as u64);
        o.nl();
        for &id in &mesh.node_ids {
            o.s(id);
            o.nl();
        }
        for p in &mesh.nodes {
            p.iter().for_each(|&x| o.f(x));
            o.nl();
        }
    }
    o.end_binary();
    o.text("$EndNodes\n");
}

/// `$Elements`: the cell blocks of the volume, then surface entities, then the points of
/// the node sets (tagged after the largest element id).
fn put_elements(o: &mut Out, mesh: &VolumeMesh, entities: &[Entity], by_dim: &[Vec<&Entity>; 4]) {
    let nc = mesh.num_cells();
    let num_blocks: usize = entities.iter().map(|e| e.blocks.len() + usize::from(!e.points.is_empty())).sum();
    let num_points: usize = entities.iter().map(|e| e.points.len()).sum();
    let first_point_tag = mesh.max_cell_id() + 1;
    let (mut min_tag, mut max_tag) = (mesh.cell_ids.iter().min().copied().unwrap_or(0), mesh.max_cell_id());
    if num_points > 0 {
        min_tag = if nc == 0 { first_point_tag } else { min_tag };
        max_tag = first_point_tag + num_points as u64 - 1;
    }
    o.text("$Elements\n");
    o.s(num_blocks as u64);
    o.s((nc + num_points) as u64);
    o.s(min_tag);
    o.s(max_tag);
    o.nl();
    let mut point_tag = first_point_tag;
    for d in [3usize, 2, 0] {
        for e in &by_dim[d] {
            for (kind, cells) in &e.blocks {
                o.i(e.dim as i32);
                o.i(e.tag);
                o.i(gmsh_type(*kind));
                o.s(cells.len() as u64);
                o.nl();
                for &c in cells {
                    o.s(mesh.cell_ids[c as usize]);
                    for &n in mesh.cell(c as usize) {
                        o.s(mesh.node_ids[n as usize]);
                    }
                    o.nl();
                }
            }
            if !e.points.is_empty() {
                o.i(0);
                o.i(e.tag);
                o.i(15);
                o.s(e.points.len() as u64);
                o.nl();
                for &n in &e.points {
                    o.s(point_tag);
                    point_tag += 1;
                    o.s(mesh.node_ids[n as usize]);
                    o.nl();
                }
            }
        }
    }
    o.end_binary();
    o.text("$EndElements\n");
}

/// `$CalcmeshSurfaces`: each face surface as `(element id, face)` lines.
fn put_surfaces(o: &mut Out, mesh: &VolumeMesh) {
    if !mesh.surfaces.is_empty() {
        o.text("$CalcmeshSurfaces\n");
        o.text(&format!("{}\n", mesh.surfaces.len()));
        for s in &mesh.surfaces {
            o.text(&format!("\"{}\" {}\n", s.name, s.faces.len()));
            let mut line = Vec::new();
            for &(c, f) in &s.faces {
                push_u64(&mut line, mesh.cell_ids[c as usize]);
                line.push(b' ');
                push_u64(&mut line, f as u64);
                line.push(b'\n');
            }
            o.buf.extend_from_slice(&line);
        }
        o.text("$EndCalcmeshSurfaces\n");
    }
}

fn entity_box(mesh: &VolumeMesh, e: &Entity) -> Option<([f64; 3], [f64; 3])> {
    let mut it = e.blocks.iter().flat_map(|(_, cells)| cells.iter()).flat_map(|&c| mesh.cell(c as usize).iter());
    let first = mesh.nodes[*it.next()? as usize];
    Some(it.fold((first, first), |(mut lo, mut hi), &n| {
        let p = mesh.nodes[n as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
        (lo, hi)
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_as_str_parse_does() {
        let cases: [&[u8]; 17] = [
            b"",
            b"+",
            b"0",
            b"+0",
            b"007",
            b"00000000000000000000000001",
            b"18446744073709551615",
            b"18446744073709551616",
            b"99999999999999999999",
            b"-1",
            b"-0",
            b"1a",
            b" 1",
            b"++1",
            b"+-1",
            "\u{661}".as_bytes(),
            b"\xff1",
        ];
        let by_str = |t: &[u8]| std::str::from_utf8(t).ok().and_then(|s| s.parse::<u64>().ok());
        for t in cases {
            assert_eq!(parse_size(t), by_str(t), "{t:?}");
        }
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..20_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let len = (x % 24) as usize;
            let t: Vec<u8> = (0..len).map(|k| b"0123456789+-a \xff"[((x >> (k % 60)) % 15) as usize]).collect();
            assert_eq!(parse_size(&t), by_str(&t), "{t:?}");
        }
    }

    fn two_cells() -> VolumeMesh {
        let mut m = VolumeMesh::new();
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]];
        for (i, p) in pts.iter().enumerate() {
            m.push_node(10 + i as u64, *p);
        }
        let a = m.part_index("A");
        let b = m.part_index("B");
        m.push_cell(CellKind::Tet4, 100, &[0, 1, 2, 3], a);
        m.push_cell(CellKind::Tri3, 200, &[1, 2, 4], b);
        m.element_sets.push(NamedSet { name: "A".into(), members: vec![0] });
        m.element_sets.push(NamedSet { name: "both".into(), members: vec![0, 1] });
        m.node_sets.push(NamedSet { name: "tip".into(), members: vec![4, 3] });
        m.node_sets.push(NamedSet { name: "empty".into(), members: vec![] });
        m.surfaces.push(FaceSet { name: "bottom face".into(), faces: vec![(0, 0), (0, 2)] });
        m
    }

    fn sorted(v: &[u32]) -> Vec<u32> {
        let mut v = v.to_vec();
        v.sort();
        v
    }

    #[test]
    fn ascii_and_binary_round_trip_keep_ids_sets_parts_and_surfaces() {
        let m = two_cells();
        let d = tempfile::tempdir().unwrap();
        for enc in [MshEncoding::Ascii, MshEncoding::Binary] {
            let p = d.path().join(format!("{enc:?}.msh"));
            write_msh_with(&p, &m, enc).unwrap();
            let r = read_msh(&p).unwrap();
            assert_eq!(r.node_ids, m.node_ids);
            assert_eq!(r.nodes, m.nodes);
            assert_eq!(r.cell_ids, m.cell_ids);
            assert_eq!(r.connectivity, m.connectivity);
            let names = |v: &[NamedSet]| v.iter().map(|s| s.name.clone()).collect::<Vec<_>>();
            assert_eq!(names(&r.element_sets), vec!["A", "both", "B"], "part B gets its own group");
            assert_eq!(sorted(&r.element_set("both").unwrap().members), vec![0, 1]);
            assert_eq!(names(&r.node_sets), vec!["tip", "empty"]);
            assert_eq!(sorted(&r.node_set("tip").unwrap().members), vec![3, 4]);
            assert_eq!(r.part_names[r.cell_part[0] as usize], "A");
            assert_eq!(r.part_names[r.cell_part[1] as usize], "B");
            assert_eq!(r.surfaces, m.surfaces);
        }
    }

    #[test]
    fn old_versions_and_higher_order_are_refused_clearly() {
        let e = parse_msh(Path::new("o.msh"), b"$MeshFormat\n2.2 0 8\n$EndMeshFormat\n").unwrap_err().to_string();
        assert!(e.contains("2.2") && e.contains("msh41"), "{e}");
        let text = "$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 1 1 1\n3 1 0 1\n1\n0 0 0\n$EndNodes\n$Elements\n1 1 1 1\n3 1 11 1\n1 1 1 1 1 1 1 1 1 1 1\n$EndElements\n";
        let e = parse_msh(Path::new("q.msh"), text.as_bytes()).unwrap_err().to_string();
        assert!(e.contains("q.msh") && e.contains("type 11") && e.contains("line 12"), "{e}");
    }

    #[test]
    fn missing_node_names_element_node_and_line() {
        let text = "$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 3 1 3\n3 1 0 3\n1\n2\n3\n0 0 0\n1 0 0\n0 1 0\n$EndNodes\n$Elements\n1 1 7 7\n3 1 4 1\n7 1 2 3 9\n$EndElements\n";
        let e = parse_msh(Path::new("m.msh"), text.as_bytes()).unwrap_err().to_string();
        assert!(e.contains("m.msh") && e.contains("line 16") && e.contains("element 7") && e.contains("node 9"), "{e}");
    }

    #[test]
    fn truncated_binary_is_an_error_not_a_panic() {
        let m = two_cells();
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("b.msh");
        write_msh_with(&p, &m, MshEncoding::Binary).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        for cut in (40..bytes.len()).step_by(7) {
            let _ = parse_msh(&p, &bytes[..cut]); // must not panic
        }
        assert!(parse_msh(&p, &bytes[..bytes.len() / 2]).is_err());
    }
}
