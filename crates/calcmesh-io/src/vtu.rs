//! VTK XML unstructured grids (`.vtu`): reader and writer.
//!
//! # What is read
//!
//! `<VTKFile type="UnstructuredGrid">` with one or more `<Piece>`s (pieces are
//! concatenated), `byte_order` little- or big-endian, `header_type` `UInt32` (the default)
//! or `UInt64`, and every `DataArray` encoding that VTK, ParaView and meshio write:
//! `format="ascii"`; `format="binary"` (inline base64, header and data encoded together or
//! separately); `format="appended"` with `<AppendedData encoding="raw">` or `"base64"`; each
//! of the binary forms with or without `compressor="vtkZLibDataCompressor"`. LZ4 and LZMA
//! compressors are refused with a message that says to re-save with zlib or none.
//!
//! Cells: VTK types 10 tetra, 12 hexahedron, 13 wedge, 14 pyramid, 5 triangle, 9 quad. Any
//! other type is an error naming the cell index and the VTK type.
//!
//! Every size the file claims is checked against the read's memory budget
//! ([`crate::limits`]) before anything is allocated for it: the number of XML tags, each
//! piece's `NumberOfPoints` and `NumberOfCells` (32 and 17 bytes each), the connectivity
//! its offsets imply, and the size every zlib header announces, which must also be exactly
//! what the array needs. A zlib block is inflated into the room its header announced and
//! no further.
//!
//! # Wedge node order and data scheme
//!
//! Those of [`crate::vtk_scheme`]: ids, parts, sets and surfaces are arrays of plain
//! numbers, and wedges are in calcmesh's (VTK ≥ 9.7) node order; the reader takes both
//! wedge orders.
//!
//! # What is written
//!
//! One `<Piece>`, `header_type="UInt64"`, `compressor="vtkZLibDataCompressor"`, `Int64`
//! connectivity and offsets, `UInt8` types, `Float64` points, and every array in
//! `<AppendedData encoding="base64">`, as VTK itself writes it: each array cut in blocks of
//! 32 KiB, each block its own zlib stream (level 1), the header (block count, block size,
//! size of the last partial block, compressed size of each block) and the blocks
//! base64-encoded separately. Blocks are compressed in parallel; the bytes do not depend on
//! the number of threads. An array without values (a surface without faces) is written
//! inline as ASCII text holding one space, because meshio 5.3.5 cannot read an empty
//! compressed array.
//!
//! Why not raw appended data, which is faster to write and read: meshio 5.3.5 mis-reads it
//! (`buffer size must be a multiple of element size` and worse on 63 of the 590 small
//! meshes of the fixture script's sweep, among them an 11-node, 3-cell one), while VTK,
//! ParaView and meshio all read base64 zlib. It is also smaller: the demo's calcified mesh
//! takes 0.80 MB instead of 2.11 MB.

use crate::limits::Limits;
use crate::vtk_scheme::{
    build_mesh, check_point_index, kind_of_vtk_type, scheme_arrays, vtk_cell_type, vtk_type_name, wanted_cell_array,
    wanted_field_array, wanted_point_array, RawGrid, SchemeArrays, SchemeData, BYTES_PER_CELL,
    BYTES_PER_CONNECTIVITY_ENTRY, BYTES_PER_POINT,
};
pub use crate::vtk_scheme::{
    conversion_losses, DEFAULT_PART, ELEMENT_ID_ARRAY, ELSET_PREFIX, FOREIGN_PART_ARRAYS, NODE_ID_ARRAY, NSET_PREFIX,
    PART_ARRAY, PART_NAME_PREFIX, SURFACE_PREFIX,
};
use crate::vtk_values::{check_nonempty, line_of, parse_ascii_values, DType, Values};
use crate::{atomic, IoError};
use calcmesh_mesh::VolumeMesh;
use std::borrow::Cow;
use std::io::{self, Read, Write};
use std::path::Path;

// ---------------------------------------------------------------------------------------
// A small XML reader: elements, attributes, the first text segment of each element.
// ---------------------------------------------------------------------------------------

#[derive(Debug, Default)]
struct Elem {
    name: String,
    attrs: Vec<(String, String)>,
    children: Vec<Elem>,
    /// Byte range of the first text segment inside the element.
    text: (usize, usize),
    /// Byte offset of the start tag.
    pos: usize,
}

impl Elem {
    fn attr(&self, key: &str) -> Option<&str> {
        self.attrs.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }
    fn child(&self, name: &str) -> Option<&Elem> {
        self.children.iter().find(|c| c.name == name)
    }
    fn children_named<'s>(&'s self, name: &'s str) -> impl Iterator<Item = &'s Elem> + 's {
        self.children.iter().filter(move |c| c.name == name)
    }
}

struct Xml {
    root: Elem,
    /// Byte offset just after the `_` that starts the appended data.
    appended: Option<usize>,
}

fn find_bytes(b: &[u8], from: usize, pat: &[u8]) -> Option<usize> {
    if from >= b.len() {
        return None;
    }
    b[from..].windows(pat.len()).position(|w| w == pat).map(|p| p + from)
}

fn decode_entities(s: &[u8]) -> Result<String, String> {
    let s = std::str::from_utf8(s).map_err(|_| "attribute value is not UTF-8".to_string())?;
    if !s.contains('&') {
        return Ok(s.to_string());
    }
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(i) = rest.find('&') {
        out.push_str(&rest[..i]);
        let j = rest[i..].find(';').ok_or_else(|| format!("unterminated entity in {s:?}"))? + i;
        let ent = &rest[i + 1..j];
        let ch = match ent {
            "amp" => '&',
            "lt" => '<',
            "gt" => '>',
            "quot" => '"',
            "apos" => '\'',
            _ => {
                let code = if let Some(h) = ent.strip_prefix("#x").or_else(|| ent.strip_prefix("#X")) {
                    u32::from_str_radix(h, 16).ok()
                } else if let Some(d) = ent.strip_prefix('#') {
                    d.parse().ok()
                } else {
                    None
                };
                code.and_then(char::from_u32).ok_or_else(|| format!("unknown entity &{ent};"))?
            }
        };
        out.push(ch);
        rest = &rest[j + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

fn is_name_char(c: u8) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, b'_' | b'-' | b'.' | b':') || c >= 0x80
}

/// The start tag `<name key="value" ...>` or `<name .../>` at `b[i]`: the element, whether
/// it closes itself, and the offset just after the tag.
fn parse_start_tag(b: &[u8], i: usize) -> Result<(Elem, bool, usize), (usize, String)> {
    let n = b.len();
    let start = i;
    let mut j = i + 1;
    while j < n && is_name_char(b[j]) {
        j += 1;
    }
    if j == i + 1 {
        return Err((i, "'<' not followed by a tag name".into()));
    }
    let mut e = Elem { name: String::from_utf8_lossy(&b[i + 1..j]).into_owned(), pos: start, ..Elem::default() };
    let self_closing;
    loop {
        while j < n && b[j].is_ascii_whitespace() {
            j += 1;
        }
        if j >= n {
            return Err((start, format!("unterminated start tag <{}", e.name)));
        }
        if b[j] == b'>' {
            self_closing = false;
            j += 1;
            break;
        }
        if b[j..].starts_with(b"/>") {
            self_closing = true;
            j += 2;
            break;
        }
        let k0 = j;
        while j < n && is_name_char(b[j]) {
            j += 1;
        }
        if j == k0 {
            return Err((j, format!("bad character in start tag <{}", e.name)));
        }
        let key = String::from_utf8_lossy(&b[k0..j]).into_owned();
        while j < n && b[j].is_ascii_whitespace() {
            j += 1;
        }
        if j >= n || b[j] != b'=' {
            return Err((k0, format!("attribute {key} of <{}> has no value", e.name)));
        }
        j += 1;
        while j < n && b[j].is_ascii_whitespace() {
            j += 1;
        }
        let q = *b.get(j).ok_or((k0, format!("attribute {key} of <{}> has no value", e.name)))?;
        if q != b'"' && q != b'\'' {
            return Err((j, format!("attribute {key} of <{}> is not quoted", e.name)));
        }
        let v0 = j + 1;
        let v1 = b[v0..].iter().position(|&c| c == q).map(|p| p + v0);
        let v1 = v1.ok_or((k0, format!("unterminated value of attribute {key}")))?;
        let value = decode_entities(&b[v0..v1]).map_err(|m| (k0, m))?;
        e.attrs.push((key, value));
        j = v1 + 1;
    }
    Ok((e, self_closing, j))
}

/// Parses the XML part of a VTK file, stopping at `<AppendedData>`.
fn parse_xml(b: &[u8]) -> Result<Xml, (usize, String)> {
    let n = b.len();
    let mut i = 0;
    let mut stack: Vec<Elem> = Vec::new();
    let mut root: Option<Elem> = None;
    let mut appended = None;
    let close = |stack: &mut Vec<Elem>, root: &mut Option<Elem>| {
        let e = stack.pop().unwrap();
        match stack.last_mut() {
            Some(parent) => parent.children.push(e),
            None => *root = Some(e),
        }
    };
    while root.is_none() {
        let t0 = i;
        i = b[i..].iter().position(|&c| c == b'<').map_or(n, |p| p + i);
        if let Some(top) = stack.last_mut() {
            if top.text.0 == top.text.1 && top.children.is_empty() {
                top.text = (t0, i);
            }
        } else if b[t0..i].iter().any(|c| !c.is_ascii_whitespace()) && t0 > 0 {
            return Err((t0, "text outside of the root element".into()));
        }
        if i >= n {
            break;
        }
        let rest = &b[i..];
        if rest.starts_with(b"<?") {
            i = find_bytes(b, i, b"?>").ok_or((i, "unterminated <? ... ?>".to_string()))? + 2;
        } else if rest.starts_with(b"<!--") {
            i = find_bytes(b, i, b"-->").ok_or((i, "unterminated comment".to_string()))? + 3;
        } else if rest.starts_with(b"<![CDATA[") {
            let end = find_bytes(b, i, b"]]>").ok_or((i, "unterminated CDATA section".to_string()))?;
            if let Some(top) = stack.last_mut() {
                top.text = (i + 9, end);
            }
            i = end + 3;
        } else if rest.starts_with(b"<!") {
            i = find_bytes(b, i, b">").ok_or((i, "unterminated <! ... >".to_string()))? + 1;
        } else if rest.starts_with(b"</") {
            let start = i;
            let mut j = i + 2;
            while j < n && is_name_char(b[j]) {
                j += 1;
            }
            let name = String::from_utf8_lossy(&b[i + 2..j]).into_owned();
            i = find_bytes(b, j, b">").ok_or((start, format!("unterminated </{name}")))? + 1;
            match stack.last() {
                Some(top) if top.name == name => close(&mut stack, &mut root),
                Some(top) => return Err((start, format!("</{name}> closes <{}>", top.name))),
                None => return Err((start, format!("</{name}> without a matching start tag"))),
            }
        } else {
            let start = i;
            let (e, self_closing, end) = parse_start_tag(b, i)?;
            i = end;
            let is_appended = e.name == "AppendedData" && !self_closing;
            stack.push(e);
            if is_appended {
                let k = b[i..].iter().position(|c| !c.is_ascii_whitespace()).map(|p| p + i);
                match k {
                    Some(k) if b[k] == b'_' => appended = Some(k + 1),
                    _ => return Err((start, "<AppendedData> does not start with '_'".into())),
                }
                while !stack.is_empty() {
                    close(&mut stack, &mut root);
                }
                break;
            }
            if self_closing {
                close(&mut stack, &mut root);
            }
        }
    }
    if let Some(top) = stack.last() {
        return Err((n, format!("the file ends inside <{}> (truncated?)", top.name)));
    }
    let root = root.ok_or((0, "no XML element found".to_string()))?;
    Ok(Xml { root, appended })
}

// ---------------------------------------------------------------------------------------
// VTU reading
// ---------------------------------------------------------------------------------------

/// Memory per XML tag of the parsed tree (an element with its name, attributes, links).
const XML_BYTES_PER_TAG: u64 = 256;

/// Reads a `.vtu` file (see the module docs for what is supported and how ids, parts and
/// sets are recovered).
pub fn read_vtu(path: &Path) -> Result<VolumeMesh, IoError> {
    read_vtu_with(path, &Limits::default())
}

/// [`read_vtu`] within a memory budget.
pub fn read_vtu_with(path: &Path, limits: &Limits) -> Result<VolumeMesh, IoError> {
    vtu_from_bytes(path, &crate::limits::read_file(path, limits)?, limits)
}

/// [`read_vtu_with`] of bytes held in memory; `path` names them in errors.
pub fn vtu_from_bytes(path: &Path, bytes: &[u8], limits: &Limits) -> Result<VolumeMesh, IoError> {
    check_nonempty(path, bytes)?;
    let grid = parse_vtu(path, bytes, limits)?;
    build_mesh(path, grid)
}

struct Ctx<'a> {
    path: &'a Path,
    limits: &'a Limits,
    bytes: &'a [u8],
    big_endian: bool,
    header64: bool,
    compressed: bool,
    appended: Option<usize>,
    appended_base64: bool,
    /// End of the appended base64 text (first '<' after its start).
    appended_end: usize,
    /// Every appended offset in the file, sorted (base64 arrays end at the next one).
    offsets: Vec<usize>,
}

struct Array<'a> {
    ncomp: usize,
    values: Values<'a>,
}

impl<'a> Ctx<'a> {
    fn err(&self, e: &Elem, msg: impl std::fmt::Display) -> IoError {
        IoError::parse(self.path, Some(line_of(self.bytes, e.pos)), msg.to_string())
    }

    fn what(e: &Elem) -> String {
        format!("<DataArray Name={:?}>", e.attr("Name").unwrap_or(""))
    }

    fn header_word(&self, b: &[u8], k: usize) -> Option<u64> {
        if self.header64 {
            let a: [u8; 8] = b.get(8 * k..8 * k + 8)?.try_into().ok()?;
            Some(if self.big_endian { u64::from_be_bytes(a) } else { u64::from_le_bytes(a) })
        } else {
            let a: [u8; 4] = b.get(4 * k..4 * k + 4)?.try_into().ok()?;
            Some(if self.big_endian { u32::from_be_bytes(a) } else { u32::from_le_bytes(a) } as u64)
        }
    }

    /// Strips the VTK binary header (and decompresses) from the bytes of one array.
    /// `expect_bytes` is the size the array must have (from the counts of its piece):
    /// a zlib header announcing another size, or more than the budget, is refused before
    /// anything is inflated.
    fn unpack(&self, e: &Elem, b: Cow<'a, [u8]>, expect_bytes: Option<u64>) -> Result<Cow<'a, [u8]>, IoError> {
        let what = Self::what(e);
        let err = |m: String| self.err(e, format!("{what}: {m}"));
        let hs = if self.header64 { 8 } else { 4 };
        let trunc = || err("the data is truncated (shorter than its header says)".to_string());
        if !self.compressed {
            let nbytes = self.header_word(&b, 0).ok_or_else(trunc)?;
            let end = (hs as u64).checked_add(nbytes).filter(|&e| e <= b.len() as u64).ok_or_else(trunc)? as usize;
            return Ok(match b {
                Cow::Borrowed(s) => Cow::Borrowed(&s[hs..end]),
                Cow::Owned(mut v) => {
                    v.truncate(end);
                    v.drain(..hs);
                    Cow::Owned(v)
                }
            });
        }
        let nblocks = self.header_word(&b, 0).ok_or_else(trunc)?;
        let block = self.header_word(&b, 1).ok_or_else(trunc)?;
        let last = self.header_word(&b, 2).ok_or_else(trunc)?;
        let announced = match nblocks {
            0 => 0,
            n => (n - 1).saturating_mul(block).saturating_add(if last != 0 { last } else { block }),
        };
        self.limits.check(self.path, &format!("{what} (as its zlib header announces)"), announced)?;
        if let Some(want) = expect_bytes.filter(|&w| w != announced) {
            return Err(err(format!("its zlib header announces {announced} bytes; the array needs {want}")));
        }
        let head_len = nblocks.checked_add(3).and_then(|w| w.checked_mul(hs as u64)).ok_or_else(trunc)?;
        if head_len > b.len() as u64 {
            return Err(trunc());
        }
        // every block's compressed range and inflated size, checked before inflating
        let nblocks = nblocks as usize;
        let mut pos = head_len as usize;
        let mut jobs = Vec::with_capacity(nblocks);
        for k in 0..nblocks {
            let csize = self.header_word(&b, 3 + k).ok_or_else(trunc)?;
            let end = (pos as u64).checked_add(csize).filter(|&e| e <= b.len() as u64).ok_or_else(trunc)? as usize;
            let want = if k + 1 == nblocks && last != 0 { last } else { block };
            jobs.push((pos..end, want as usize));
            pos = end;
        }
        // zlib inflates at most 1032-fold: a header announcing more is corrupt
        if announced > 1032 * (pos - head_len as usize) as u64 + 64 {
            return Err(err(format!("its zlib header announces {announced} bytes, more than its data can inflate to")));
        }
        let mut out = vec![0u8; announced as usize];
        let mut slices = Vec::with_capacity(nblocks);
        let mut rest: &mut [u8] = &mut out;
        for (k, (range, want)) in jobs.into_iter().enumerate() {
            let (slot, tail) = rest.split_at_mut(want);
            slices.push((k, range, slot));
            rest = tail;
        }
        use rayon::prelude::*;
        slices.into_par_iter().try_for_each(|(k, range, slot)| {
            let mut dec = flate2::read::ZlibDecoder::new(&b[range]);
            let mut got = 0;
            // fill the block's slot, then make sure nothing is left: a longer block is an
            // error, not a bomb
            while got < slot.len() {
                match dec.read(&mut slot[got..]) {
                    Ok(0) => break,
                    Ok(n) => got += n,
                    Err(e) => return Err(err(format!("zlib block {k} does not decompress: {e}"))),
                }
            }
            let extra = dec.read(&mut [0u8; 1]).map_err(|e| err(format!("zlib block {k} does not decompress: {e}")))?;
            if got != slot.len() || extra != 0 {
                let more = if extra != 0 { "more than" } else { "only" };
                return Err(err(format!(
                    "zlib block {k} decompresses to {more} {got} bytes; the header says {}",
                    slot.len()
                )));
            }
            Ok(())
        })?;
        Ok(Cow::Owned(out))
    }

    fn decode(&self, e: &Elem, expect: Option<usize>) -> Result<Array<'a>, IoError> {
        let what = Self::what(e);
        let tyname = e.attr("type").ok_or_else(|| self.err(e, format!("{what} has no type")))?;
        let ty = DType::from_xml(tyname).ok_or_else(|| {
            self.err(e, format!("{what} has type {tyname:?}, which calcmesh does not read as numbers"))
        })?;
        let ncomp = match e.attr("NumberOfComponents") {
            None => 1,
            Some(s) => s
                .trim()
                .parse::<usize>()
                .ok()
                .filter(|&c| c >= 1)
                .ok_or_else(|| self.err(e, format!("{what}: bad NumberOfComponents {s:?}")))?,
        };
        let format = e.attr("format").unwrap_or("ascii");
        let expect_bytes = expect.map(|n| (n as u64).saturating_mul(ncomp as u64).saturating_mul(ty.size() as u64));
        let values = match format {
            "ascii" => parse_ascii_values(&self.bytes[e.text.0..e.text.1], ty, expect)
                .map_err(|m| self.err(e, format!("{what}: {m}")))?,
            "binary" => {
                let raw = decode_base64(&self.bytes[e.text.0..e.text.1])
                    .map_err(|m| self.err(e, format!("{what}: bad base64: {m}")))?;
                let bytes = self.unpack(e, Cow::Owned(raw), expect_bytes)?;
                Values::Bin { ty, big_endian: self.big_endian, bytes }
            }
            "appended" => {
                let start = self
                    .appended
                    .ok_or_else(|| self.err(e, format!("{what} is appended, but there is no <AppendedData>")))?;
                let off = e
                    .attr("offset")
                    .and_then(|s| s.trim().parse::<usize>().ok())
                    .ok_or_else(|| self.err(e, format!("{what} is appended but has no valid offset")))?;
                let at = start.checked_add(off).filter(|&a| a <= self.bytes.len());
                let at = at.ok_or_else(|| self.err(e, format!("{what}: offset {off} is past the end of the file")))?;
                let chunk: Cow<'a, [u8]> = if self.appended_base64 {
                    let next = self.offsets.iter().copied().find(|&o| o > off).map_or(self.appended_end, |o| start + o);
                    let end = next.min(self.appended_end).max(at);
                    Cow::Owned(
                        decode_base64(&self.bytes[at..end])
                            .map_err(|m| self.err(e, format!("{what}: bad base64 appended data: {m}")))?,
                    )
                } else {
                    Cow::Borrowed(&self.bytes[at..])
                };
                let bytes = self.unpack(e, chunk, expect_bytes)?;
                Values::Bin { ty, big_endian: self.big_endian, bytes }
            }
            other => return Err(self.err(e, format!("{what}: unknown format {other:?}"))),
        };
        if let Values::Bin { bytes, .. } = &values {
            if bytes.len() % ty.size() != 0 {
                return Err(self.err(e, format!("{what}: {} bytes is not a whole number of {tyname}", bytes.len())));
            }
        }
        if let Some(n) = expect {
            if values.len() as u128 != n as u128 * ncomp as u128 {
                return Err(self.err(
                    e,
                    format!("{what}: holds {} values; expected {n} tuples × {ncomp} components", values.len()),
                ));
            }
        }
        Ok(Array { ncomp, values })
    }

    /// Decodes a single-component integer array of `n` tuples.
    fn int_array(&self, e: &Elem, n: usize) -> Result<Vec<i64>, IoError> {
        let a = self.decode(e, Some(n))?;
        if a.ncomp != 1 {
            return Err(self.err(e, format!("{}: expected 1 component, found {}", Self::what(e), a.ncomp)));
        }
        a.values.map_i64(|m| self.err(e, format!("{}: {m}", Self::what(e))), |_, v| Ok(v))
    }
}

/// Decodes base64 that may be several padded pieces back to back (VTK encodes the
/// header and the data of an array separately); whitespace is ignored.
pub(crate) fn decode_base64(text: &[u8]) -> Result<Vec<u8>, String> {
    use base64::Engine;
    let engine = base64::engine::GeneralPurpose::new(
        &base64::alphabet::STANDARD,
        base64::engine::GeneralPurposeConfig::new()
            .with_decode_padding_mode(base64::engine::DecodePaddingMode::Indifferent)
            .with_decode_allow_trailing_bits(true),
    );
    let clean: Cow<[u8]> = if text.iter().any(|c| c.is_ascii_whitespace()) {
        Cow::Owned(text.iter().copied().filter(|c| !c.is_ascii_whitespace()).collect())
    } else {
        Cow::Borrowed(text)
    };
    let mut out = Vec::with_capacity(clean.len() / 4 * 3);
    let mut rest: &[u8] = &clean;
    while !rest.is_empty() {
        // a piece ends after its run of '=' padding
        let cut = match rest.iter().position(|&c| c == b'=') {
            Some(p) => p + rest[p..].iter().take_while(|&&c| c == b'=').count(),
            None => rest.len(),
        };
        let (piece, tail) = rest.split_at(cut);
        if piece.len() % 4 == 1 {
            return Err("truncated base64".into());
        }
        engine.decode_vec(piece, &mut out).map_err(|e| e.to_string())?;
        rest = tail;
    }
    Ok(out)
}

fn parse_vtu(path: &Path, b: &[u8], limits: &Limits) -> Result<RawGrid, IoError> {
    // every element of the XML tree costs a few hundred bytes: count them first
    let xml_end = find_bytes(b, 0, b"<AppendedData").unwrap_or(b.len());
    let tags = b[..xml_end].iter().filter(|&&c| c == b'<').count() as u64;
    limits.check_items(path, &format!("the XML tree ({tags} tags)"), tags, XML_BYTES_PER_TAG)?;
    let xml = parse_xml(b).map_err(|(pos, m)| IoError::parse(path, Some(line_of(b, pos)), format!("XML: {m}")))?;
    let (ctx, ug) = file_context(path, b, limits, &xml)?;
    let mut g = RawGrid { offsets: vec![0], ..RawGrid::default() };
    read_field_data(&ctx, ug, &mut g)?;
    let mut names: Option<(Vec<String>, Vec<String>)> = None;
    let mut npieces = 0;
    for (pi, piece) in ug.children_named("Piece").enumerate() {
        npieces += 1;
        let (pnames, cnames) = read_piece(&ctx, pi, piece, &mut g)?;
        match &names {
            None => names = Some((pnames, cnames)),
            Some((p0, c0)) => {
                if *p0 != pnames || *c0 != cnames {
                    return Err(IoError::unsupported(
                        path,
                        format!("piece {pi} has other data arrays than piece 0; calcmesh merges pieces only when they carry the same arrays"),
                    ));
                }
            }
        }
    }
    if npieces == 0 {
        return Err(ctx.err(ug, "<UnstructuredGrid> has no <Piece>"));
    }
    Ok(g)
}

/// The file-wide settings of the `<VTKFile>` root (byte order, header type, compressor,
/// appended data) and its `<UnstructuredGrid>`.
fn file_context<'a, 'x>(
    path: &'a Path,
    b: &'a [u8],
    limits: &'a Limits,
    xml: &'x Xml,
) -> Result<(Ctx<'a>, &'x Elem), IoError> {
    let root = &xml.root;
    let at = |e: &Elem, m: String| IoError::parse(path, Some(line_of(b, e.pos)), m);
    if root.name != "VTKFile" {
        return Err(at(root, format!("not a VTK XML file: the root element is <{}>, not <VTKFile>", root.name)));
    }
    match root.attr("type") {
        Some("UnstructuredGrid") => {}
        Some(t) => {
            return Err(IoError::unsupported(
                path,
                format!("VTKFile type {t:?}: calcmesh reads only UnstructuredGrid (.vtu) files"),
            ))
        }
        None => return Err(at(root, "<VTKFile> has no type attribute".into())),
    }
    let big_endian = match root.attr("byte_order") {
        None | Some("LittleEndian") => false,
        Some("BigEndian") => true,
        Some(o) => return Err(at(root, format!("unknown byte_order {o:?}"))),
    };
    let header64 = match root.attr("header_type") {
        None | Some("UInt32") => false,
        Some("UInt64") => true,
        Some(h) => return Err(at(root, format!("unknown header_type {h:?} (expected UInt32 or UInt64)"))),
    };
    let compressed = match root.attr("compressor") {
        None | Some("") => false,
        Some("vtkZLibDataCompressor") => true,
        Some(c) => {
            return Err(IoError::unsupported(
                path,
                format!("compressor {c:?}: calcmesh reads zlib-compressed or uncompressed .vtu; re-save the file with zlib or no compression"),
            ))
        }
    };
    let ug = root.child("UnstructuredGrid").ok_or_else(|| at(root, "no <UnstructuredGrid> element".into()))?;
    let mut appended_base64 = false;
    let mut appended_end = b.len();
    if let (Some(start), Some(ad)) = (xml.appended, root.child("AppendedData")) {
        appended_base64 = match ad.attr("encoding") {
            Some("raw") => false,
            Some("base64") => true,
            other => return Err(at(ad, format!("<AppendedData> has unknown encoding {other:?}"))),
        };
        if appended_base64 {
            appended_end = b[start..].iter().position(|&c| c == b'<').map_or(b.len(), |p| p + start);
        }
    }
    let mut offsets = Vec::new();
    collect_offsets(ug, &mut offsets);
    offsets.sort_unstable();
    let ctx = Ctx {
        path,
        limits,
        bytes: b,
        big_endian,
        header64,
        compressed,
        appended: xml.appended,
        appended_base64,
        appended_end,
        offsets,
    };
    Ok((ctx, ug))
}

/// The wanted `<FieldData>` arrays: part names and surfaces.
fn read_field_data(ctx: &Ctx<'_>, ug: &Elem, g: &mut RawGrid) -> Result<(), IoError> {
    for fd in ug.children_named("FieldData") {
        for da in fd.children_named("DataArray") {
            let name = da.attr("Name").unwrap_or("");
            if wanted_field_array(name) {
                let a = ctx.decode(da, None)?;
                let surface = name.starts_with(SURFACE_PREFIX);
                if surface && a.ncomp != 2 {
                    return Err(ctx.err(
                        da,
                        format!("{}: a surface has 2 components (element id, face), found {}", Ctx::what(da), a.ncomp),
                    ));
                }
                let v = a.values.map_i64(|m| ctx.err(da, format!("{}: {m}", Ctx::what(da))), |_, v| Ok(v))?;
                if surface {
                    g.surface_arrays.push((name.to_string(), v));
                } else {
                    g.field_arrays.push((name.to_string(), v));
                }
            }
        }
    }
    Ok(())
}

/// Appends piece `pi` to `g`; returns the names of its wanted point and cell arrays.
fn read_piece(ctx: &Ctx<'_>, pi: usize, piece: &Elem, g: &mut RawGrid) -> Result<(Vec<String>, Vec<String>), IoError> {
    let (path, limits) = (ctx.path, ctx.limits);
    let count = |key: &str| -> Result<usize, IoError> {
        let s = piece.attr(key).ok_or_else(|| ctx.err(piece, format!("<Piece> {pi} has no {key}")))?;
        s.trim().parse::<usize>().map_err(|_| ctx.err(piece, format!("<Piece> {pi}: bad {key} {s:?}")))
    };
    let np = count("NumberOfPoints")?;
    let nc = count("NumberOfCells")?;
    limits.check_items(path, &format!("the point table of piece {pi} ({np} points)"), np as u64, BYTES_PER_POINT)?;
    limits.check_items(path, &format!("the cell table of piece {pi} ({nc} cells)"), nc as u64, BYTES_PER_CELL)?;
    let base_point = g.points.len();
    if base_point as u64 + np as u64 >= u32::MAX as u64 {
        return Err(IoError::unsupported(path, "more than 2^32 - 1 points"));
    }
    if np > 0 {
        read_points(ctx, pi, piece, np, g)?;
    }
    if nc > 0 {
        read_cells(ctx, pi, piece, np, nc, base_point, g)?;
    }
    read_piece_arrays(ctx, pi, piece, np, nc, g)
}

/// The `<Points>` of a piece with `np > 0` points.
fn read_points(ctx: &Ctx<'_>, pi: usize, piece: &Elem, np: usize, g: &mut RawGrid) -> Result<(), IoError> {
    let pe = piece.child("Points").and_then(|p| p.child("DataArray"));
    let pe = pe.ok_or_else(|| ctx.err(piece, format!("<Piece> {pi} has no <Points><DataArray>")))?;
    let a = ctx.decode(pe, Some(np))?;
    if a.ncomp != 3 {
        return Err(ctx.err(pe, format!("{}: points need 3 components, found {}", Ctx::what(pe), a.ncomp)));
    }
    let f = a.values.to_f64();
    g.points.extend(f.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
    Ok(())
}

/// The `<Cells>` of a piece with `nc > 0` cells, its point indices shifted by `base_point`
/// (the points of the pieces before it).
fn read_cells(
    ctx: &Ctx<'_>,
    pi: usize,
    piece: &Elem,
    np: usize,
    nc: usize,
    base_point: usize,
    g: &mut RawGrid,
) -> Result<(), IoError> {
    let (path, limits, b) = (ctx.path, ctx.limits, ctx.bytes);
    let cells = piece.child("Cells").ok_or_else(|| ctx.err(piece, format!("<Piece> {pi} has no <Cells>")))?;
    let get = |name: &str| {
        cells
            .children_named("DataArray")
            .find(|d| d.attr("Name") == Some(name))
            .ok_or_else(|| ctx.err(cells, format!("<Cells> of piece {pi} has no DataArray {name:?}")))
    };
    let (te, oe, ce) = (get("types")?, get("offsets")?, get("connectivity")?);
    let types = ctx.int_array(te, nc)?;
    let mut cell_types = Vec::with_capacity(nc);
    for (c, &t) in types.iter().enumerate() {
        if kind_of_vtk_type(t).is_none() {
            return Err(IoError::unsupported(
                path,
                format!(
                    "cell {} has VTK type {t} ({}); calcmesh reads only tetra (10), hexahedron (12), wedge (13), \
                         pyramid (14), triangle (5) and quad (9) cells — remove or convert the others",
                    g.types.len() + c,
                    vtk_type_name(t)
                ),
            ));
        }
        cell_types.push(t as u8);
    }
    let ends = ctx.int_array(oe, nc)?;
    let mut local = Vec::with_capacity(nc + 1);
    local.push(0u32);
    let mut prev = 0i64;
    for (c, &o) in ends.iter().enumerate() {
        if o < prev || o > u32::MAX as i64 {
            return Err(ctx.err(
                oe,
                format!(
                    "{}: offset of cell {c} ({o}) is smaller than the one before ({prev}) or too large",
                    Ctx::what(oe)
                ),
            ));
        }
        prev = o;
        local.push(o as u32);
    }
    let nconn = prev as usize;
    let what = format!("the connectivity of piece {pi} ({nconn} entries)");
    limits.check_items(path, &what, nconn as u64, BYTES_PER_CONNECTIVITY_ENTRY)?;
    let ca = ctx.decode(ce, Some(nconn))?;
    let conn_base = g.connectivity.len() as u64;
    if conn_base + nconn as u64 > u32::MAX as u64 {
        return Err(IoError::unsupported(path, "more than 2^32 - 1 connectivity entries"));
    }
    let line = Some(line_of(b, ce.pos));
    let conn = ca.values.map_i64(
        |m| IoError::parse(path, line, format!("<DataArray Name=\"connectivity\">: {m}")),
        |k, v| {
            if (v as u64) < np as u64 {
                return Ok(v as u32 + base_point as u32);
            }
            check_point_index(path, line, "<DataArray Name=\"connectivity\">", v, k, np, &local, &cell_types)
        },
    )?;
    g.connectivity.extend_from_slice(&conn);
    g.offsets.extend(local[1..].iter().map(|&o| o + conn_base as u32));
    g.types.extend_from_slice(&cell_types);
    Ok(())
}

/// The wanted `<PointData>` and `<CellData>` arrays of piece `pi`, appended to those of
/// the pieces before it (which must carry the same ones); returns their names.
fn read_piece_arrays(
    ctx: &Ctx<'_>,
    pi: usize,
    piece: &Elem,
    np: usize,
    nc: usize,
    g: &mut RawGrid,
) -> Result<(Vec<String>, Vec<String>), IoError> {
    let path = ctx.path;
    let mut pnames = Vec::new();
    let mut cnames = Vec::new();
    for (section, n, wanted, out, nm) in [
        ("PointData", np, wanted_point_array as fn(&str) -> bool, &mut g.point_arrays, &mut pnames),
        ("CellData", nc, wanted_cell_array as fn(&str) -> bool, &mut g.cell_arrays, &mut cnames),
    ] {
        let mut k = 0;
        for sec in piece.children_named(section) {
            for da in sec.children_named("DataArray") {
                let name = da.attr("Name").unwrap_or("");
                if !wanted(name) {
                    continue;
                }
                let v = ctx.int_array(da, n)?;
                nm.push(name.to_string());
                if pi == 0 {
                    out.push((name.to_string(), v));
                } else {
                    match out.get_mut(k) {
                        Some((n0, v0)) if n0 == name => v0.extend_from_slice(&v),
                        _ => {
                            return Err(IoError::unsupported(
                                path,
                                format!("piece {pi} has other {section} arrays than piece 0; calcmesh merges pieces only when they carry the same arrays"),
                            ))
                        }
                    }
                }
                k += 1;
            }
        }
    }
    Ok((pnames, cnames))
}

fn collect_offsets(e: &Elem, out: &mut Vec<usize>) {
    if e.name == "DataArray" && e.attr("format") == Some("appended") {
        if let Some(o) = e.attr("offset").and_then(|s| s.trim().parse().ok()) {
            out.push(o);
        }
    }
    e.children.iter().for_each(|c| collect_offsets(c, out));
}

// ---------------------------------------------------------------------------------------
// VTU writing
// ---------------------------------------------------------------------------------------

fn xml_escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&apos;"),
            c if (c as u32) < 0x20 => o.push_str(&format!("&#{};", c as u32)),
            c => o.push(c),
        }
    }
    o
}

/// Uncompressed size of one zlib block (VTK's default).
const BLOCK: usize = 1 << 15;

/// zlib compression level of the written arrays (1 = fastest .. 9 = smallest): 1 writes
/// the demo mesh 2 % larger than 6 and a million hexahedra 7 times faster.
const ZLIB_LEVEL: u32 = 1;

/// One array of the appended section: VTK's compression header (block count, block
/// size, size of the last partial block or 0, compressed size of each block; UInt64) and
/// the compressed blocks. The two are base64-encoded separately, as VTK writes them.
struct Packed {
    header: Vec<u8>,
    blocks: Vec<u8>,
}

impl Packed {
    /// Characters of this array in the appended section.
    fn encoded_len(&self) -> usize {
        self.header.len().div_ceil(3) * 4 + self.blocks.len().div_ceil(3) * 4
    }
}

/// Compresses `raw` block by block, in parallel; the result does not depend on the number
/// of threads (every block is its own zlib stream, as the format prescribes).
fn pack(raw: &[u8]) -> Packed {
    use flate2::{write::ZlibEncoder, Compression};
    use rayon::prelude::*;
    let blocks: Vec<Vec<u8>> = raw
        .par_chunks(BLOCK)
        .map(|c| {
            let mut e = ZlibEncoder::new(Vec::with_capacity(c.len() / 2 + 64), Compression::new(ZLIB_LEVEL));
            e.write_all(c).expect("compressing into memory");
            e.finish().expect("compressing into memory")
        })
        .collect();
    let mut header = Vec::with_capacity(8 * (3 + blocks.len()));
    let words = [blocks.len(), BLOCK, raw.len() % BLOCK].into_iter().chain(blocks.iter().map(Vec::len));
    words.for_each(|w| header.extend_from_slice(&(w as u64).to_le_bytes()));
    Packed { header, blocks: blocks.concat() }
}

/// Writes `bytes` as base64, padded at its end only.
fn put_base64(w: &mut dyn Write, bytes: &[u8]) -> io::Result<()> {
    use base64::Engine;
    let e = base64::engine::general_purpose::STANDARD;
    let mut text = String::new();
    for chunk in bytes.chunks(3 << 14) {
        text.clear();
        e.encode_string(chunk, &mut text);
        w.write_all(text.as_bytes())?;
    }
    Ok(())
}

/// Little-endian bytes of `n` values.
fn le_bytes<const N: usize>(n: usize, f: impl Fn(usize) -> [u8; N]) -> Vec<u8> {
    let mut out = Vec::with_capacity(N * n);
    (0..n).for_each(|i| out.extend_from_slice(&f(i)));
    out
}

fn scheme_bytes(d: &SchemeData) -> Vec<u8> {
    match d {
        SchemeData::I64(v) => le_bytes(v.len(), |i| v[i].to_le_bytes()),
        SchemeData::I32(v) => le_bytes(v.len(), |i| v[i].to_le_bytes()),
        SchemeData::U8(v) => v.clone(),
    }
}

fn scheme_type(d: &SchemeData) -> &'static str {
    match d {
        SchemeData::I64(_) => "Int64",
        SchemeData::I32(_) => "Int32",
        SchemeData::U8(_) => "UInt8",
    }
}

/// Writes a `.vtu` file: one piece, every array zlib-compressed in base64 appended data,
/// UInt64 headers, Int64 connectivity and offsets, with the data scheme of the module
/// docs.
pub fn write_vtu(path: &Path, mesh: &VolumeMesh) -> Result<(), IoError> {
    let arrays = scheme_arrays(path, mesh)?;
    atomic::write_atomic(path, |w| write_vtu_body(w, mesh, &arrays))
}

/// One `<DataArray>` of the file, its values packed (or `None` when it has none).
struct Written<'a> {
    /// FieldData, PointData, CellData, Points or Cells.
    section: &'static str,
    name: &'a str,
    ty: &'static str,
    ncomp: usize,
    tuples: usize,
    packed: Option<Packed>,
}

fn write_vtu_body(w: &mut dyn Write, mesh: &VolumeMesh, a: &SchemeArrays) -> io::Result<()> {
    let np = mesh.num_nodes();
    let nc = mesh.num_cells();
    let some = |raw: Vec<u8>| (!raw.is_empty()).then(|| pack(&raw));
    let mut arrays: Vec<Written> = Vec::new();
    for (section, list) in [("FieldData", &a.field), ("PointData", &a.point), ("CellData", &a.cell)] {
        for s in list {
            let (ty, tuples) = (scheme_type(&s.data), s.data.len() / s.ncomp);
            arrays.push(Written {
                section,
                name: &s.name,
                ty,
                ncomp: s.ncomp,
                tuples,
                packed: some(scheme_bytes(&s.data)),
            });
        }
    }
    let points = le_bytes(3 * np, |i| mesh.nodes[i / 3][i % 3].to_le_bytes());
    arrays.push(Written {
        section: "Points",
        name: "Points",
        ty: "Float64",
        ncomp: 3,
        tuples: np,
        packed: some(points),
    });
    let conn = &mesh.connectivity;
    let cells = [
        ("connectivity", "Int64", conn.len(), le_bytes(conn.len(), |i| (conn[i] as i64).to_le_bytes())),
        ("offsets", "Int64", nc, le_bytes(nc, |c| (mesh.offsets[c + 1] as i64).to_le_bytes())),
        ("types", "UInt8", nc, (0..nc).map(|c| vtk_cell_type(mesh.kinds[c])).collect()),
    ];
    for (name, ty, tuples, raw) in cells {
        arrays.push(Written { section: "Cells", name, ty, ncomp: 1, tuples, packed: some(raw) });
    }

    let mut s = String::new();
    s.push_str("<?xml version=\"1.0\"?>\n");
    s.push_str(&format!(
        "<!-- written by calcmesh {}: point data node_id, nset:NAME; cell data element_id, part, elset:NAME; \
         field data part:NAME = part index, surface:NAME = (element_id, face) pairs; wedges in VTK >= 9.7 order -->\n",
        env!("CARGO_PKG_VERSION")
    ));
    s.push_str(
        "<VTKFile type=\"UnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\" \
         compressor=\"vtkZLibDataCompressor\">\n",
    );
    s.push_str("  <UnstructuredGrid>\n");
    let mut offset = 0usize;
    let mut tag = |s: &mut String, d: &Written, indent: &str| {
        let mut attrs = format!("type=\"{}\" Name=\"{}\"", d.ty, xml_escape(d.name));
        if d.ncomp != 1 {
            attrs.push_str(&format!(" NumberOfComponents=\"{}\"", d.ncomp));
        }
        if d.section == "FieldData" {
            attrs.push_str(&format!(" NumberOfTuples=\"{}\"", d.tuples));
        }
        match &d.packed {
            Some(p) => {
                s.push_str(&format!("{indent}<DataArray {attrs} format=\"appended\" offset=\"{offset}\"/>\n"));
                offset += p.encoded_len();
            }
            // meshio 5.3.5 cannot read an empty compressed array; empty text it reads
            None => s.push_str(&format!("{indent}<DataArray {attrs} format=\"ascii\"> </DataArray>\n")),
        }
    };
    let of = |section: &'static str| arrays.iter().filter(move |d| d.section == section);
    if !a.field.is_empty() {
        s.push_str("    <FieldData>\n");
        of("FieldData").for_each(|d| tag(&mut s, d, "      "));
        s.push_str("    </FieldData>\n");
    }
    s.push_str(&format!("    <Piece NumberOfPoints=\"{np}\" NumberOfCells=\"{nc}\">\n"));
    for section in ["PointData", "CellData", "Points", "Cells"] {
        s.push_str(&format!("      <{section}>\n"));
        of(section).for_each(|d| tag(&mut s, d, "        "));
        if section != "Cells" {
            s.push_str(&format!("      </{section}>\n"));
        }
    }
    s.push_str("      </Cells>\n    </Piece>\n  </UnstructuredGrid>\n  <AppendedData encoding=\"base64\">\n   _");
    w.write_all(s.as_bytes())?;
    for p in arrays.iter().filter_map(|d| d.packed.as_ref()) {
        put_base64(w, &p.header)?;
        put_base64(w, &p.blocks)?;
    }
    w.write_all(b"\n  </AppendedData>\n</VTKFile>\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_pieces_decode_back_to_back() {
        use base64::Engine;
        let e = base64::engine::general_purpose::STANDARD;
        let a = [1u8, 2, 3, 4];
        let b = [9u8, 8, 7, 6, 5];
        let joined = format!("{}{}", e.encode(a), e.encode(b));
        assert_eq!(decode_base64(joined.as_bytes()).unwrap(), [&a[..], &b[..]].concat());
        let together = e.encode([&a[..], &b[..]].concat());
        assert_eq!(decode_base64(together.as_bytes()).unwrap(), [&a[..], &b[..]].concat());
        assert!(decode_base64(b"AAAAA").is_err());
        assert!(decode_base64(b"AA*A").is_err());
    }

    #[test]
    fn xml_reader_reads_attributes_text_and_stops_at_appended_data() {
        let doc = b"<?xml version=\"1.0\"?>\n<!-- c -->\n<A x='1 &amp; 2'><B>text</B><C/>\
            <AppendedData encoding=\"raw\">\n _\x00\x01<</AppendedData></A>";
        let x = parse_xml(doc).unwrap();
        assert_eq!(x.root.name, "A");
        assert_eq!(x.root.attr("x"), Some("1 & 2"));
        let b = x.root.child("B").unwrap();
        assert_eq!(&doc[b.text.0..b.text.1], b"text");
        assert!(x.root.child("C").is_some());
        assert_eq!(&doc[x.appended.unwrap()..x.appended.unwrap() + 2], b"\x00\x01");
        assert!(parse_xml(b"<A><B></A>").is_err());
        assert!(parse_xml(b"<A><B>").is_err());
    }
}
