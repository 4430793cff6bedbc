//! NRRD images (`.nrrd` with attached data, `.nhdr` with a detached data file): reader.
//!
//! # The format (Teem's NRRD file format specification, NRRD0001–NRRD0005)
//! The first line is the magic `NRRD000X`. Then one field per line, `<field>: <value>`
//! (`#` starts a comment; `<key>:=<value>` is a free key/value pair, ignored here), and
//! a blank line that ends the header; attached data follows right after it. A detached
//! header names its data with `data file: <name>` (relative to the header's folder).
//!
//! Fields used:
//! - `dimension`, `sizes` (fastest axis first: the order of [`Volume`]), `type`
//!   (`uchar`/`uint8`, `short`/`int16`, `float`, `double`, … in all the spec's spellings),
//!   `encoding` (`raw`, `gzip`/`gz`, `ascii`/`text`/`txt`), `endian` (`little`/`big`,
//!   required for multi-byte raw or gzip data), `byte skip` (after decompression; −1 for
//!   raw means "the data are the last bytes of the file"), `line skip`, `data file`;
//! - orientation: `space` (`right-anterior-superior` / `RAS`, `left-anterior-superior` /
//!   `LAS`, `left-posterior-superior` / `LPS`, `scanner-xyz`, `3D-right-handed`) or
//!   `space dimension: 3`; `space directions` — one vector `(x,y,z)` per axis, the world
//!   step of one voxel along it (`none` for a non-spatial axis); `space origin` — world
//!   position of the centre of voxel (0,0,0). Without `space`, `spacings` give an
//!   axis-aligned grid at the origin.
//!
//! Voxel→world in the file's space: `p = origin + Σ_a index_a · direction_a`. calcmesh's
//! world is RAS+: `LPS` negates x and y, `LAS` negates x; `scanner-xyz`,
//! `3D-right-handed` and a bare `space dimension` are taken as they are. A 4-D file is
//! read when its one non-spatial axis has size 1. `bzip2`, `hex`, `block` data, more
//! than one value per voxel and data-file lists are refused with
//! [`IoError::Unsupported`]. The data size must equal `sizes` × the type's size exactly.

use crate::image_common::{
    check_not_empty, data_size, inflate_exact, lps_to_ras, make_volume, orientation_code, split_text_header,
};
use crate::image_common::{DataType, Image, ImageFormat, ImageHeader};
use crate::limits::Limits;
use crate::IoError;
use calcmesh_mesh::{Affine, Volume};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Reads a NRRD file (`.nrrd`, or a `.nhdr` header with its data file) into RAS+.
pub fn read_nrrd(path: &Path) -> Result<Image, IoError> {
    let limits = Limits::default();
    nrrd_from_bytes(path, &crate::limits::read_file(path, &limits)?, &limits)
}

/// Decodes the bytes of a NRRD header (+ attached data) as [`read_nrrd`] does; `path` names the file in errors
/// (and locates a detached data file).
pub fn nrrd_from_bytes(path: &Path, bytes: &[u8], limits: &Limits) -> Result<Image, IoError> {
    check_not_empty(path, bytes)?;
    check_magic(path, bytes)?;
    let (lines, data_start) = split_text_header(bytes, true, |_| false);
    let f = Fields::parse(path, &lines)?;
    let header_lines = lines.len() + 1;
    let (dt, dim, sizes) = type_and_sizes(&f)?;
    let geo = geometry(&f, dim, &sizes)?;
    let layout = data_layout(&f, dt)?;
    let detached = data_file(&f, limits)?;
    let (data_path, payload): (&Path, &[u8]) = match &detached {
        Some((b, p)) => (p.as_path(), &b[..]),
        None => match data_start {
            Some(s) => (path, &bytes[s..]),
            None => {
                return Err(IoError::parse(
                    path,
                    Some(header_lines),
                    "the header has no blank line ending it and no \"data file\": no voxel data",
                ))
            }
        },
    };
    let payload = skip_lines(data_path, payload, layout.line_skip)?;
    let values = decode_voxels(path, data_path, payload, geo.dims, dt, &layout, limits)?;
    let volume = make_volume(path, "space directions / space origin", geo.dims, geo.affine, values)?;
    let header = nrrd_header(&f, dt, geo, layout.encoding, &volume);
    Ok(Image { volume, header })
}

/// Refuses a first line other than the magic `NRRD0001` … `NRRD0005`.
fn check_magic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    let first_end = bytes.iter().position(|&b| b == b'\n').unwrap_or(bytes.len()).min(64);
    let first = String::from_utf8_lossy(&bytes[..first_end]);
    let first = first.trim_end();
    let magic_ok = first.len() == 8
        && first.starts_with("NRRD000")
        && first.as_bytes().get(7).is_some_and(|d| (b'1'..=b'5').contains(d));
    if !magic_ok {
        return Err(IoError::parse(
            path,
            Some(1),
            format!("wrong magic: first line is {first:?} (expected \"NRRD0001\" … \"NRRD0005\"): not a NRRD file"),
        ));
    }
    Ok(())
}

/// The header's fields by canonical name, each with its line and value.
struct Fields<'p> {
    path: &'p Path,
    map: BTreeMap<String, (usize, String)>,
}

impl<'p> Fields<'p> {
    /// The `field: value` lines after the magic; comments and `key:=value` pairs are
    /// skipped, a field given twice is an error.
    fn parse(path: &'p Path, lines: &[(usize, std::borrow::Cow<'_, str>)]) -> Result<Fields<'p>, IoError> {
        let mut fields: BTreeMap<String, (usize, String)> = BTreeMap::new();
        for (no, text) in lines.iter().skip(1) {
            let t = text.trim();
            if t.starts_with('#') || t.is_empty() {
                continue;
            }
            if let Some(kv) = t.find(":=") {
                if t[..kv].find(": ").is_none() {
                    continue; // key/value pair
                }
            }
            let Some(colon) = t.find(": ").or_else(|| t.strip_suffix(':').map(|s| s.len())) else {
                return Err(IoError::parse(path, Some(*no), format!("{t:?} is not a \"field: value\" line")));
            };
            let key = canonical_field(&t[..colon]);
            let value = t[colon + 1..].trim().to_string();
            if let Some((prev, _)) = fields.insert(key.clone(), (*no, value)) {
                return Err(IoError::parse(
                    path,
                    Some(*no),
                    format!("field \"{key}\" given twice (also on line {prev})"),
                ));
            }
        }
        Ok(Fields { path, map: fields })
    }

    fn get(&self, k: &str) -> Option<(usize, &str)> {
        self.map.get(k).map(|(l, v)| (*l, v.as_str()))
    }

    fn need(&self, k: &str) -> Result<(usize, &str), IoError> {
        self.get(k).ok_or_else(|| IoError::parse(self.path, None, format!("missing required field \"{k}\"")))
    }
}

/// `type`, `dimension` and `sizes` (one per axis, fastest first).
fn type_and_sizes(f: &Fields<'_>) -> Result<(DataType, usize, Vec<usize>), IoError> {
    let path = f.path;
    let (tline, tname) = f.need("type")?;
    let dt = nrrd_type(path, tline, tname)?;
    let (dline, dstr) = f.need("dimension")?;
    let dim: usize = dstr
        .parse()
        .ok()
        .filter(|d| (1..=16).contains(d))
        .ok_or_else(|| IoError::parse(path, Some(dline), format!("dimension: {dstr:?} is not a number 1..16")))?;
    let (sline, sstr) = f.need("sizes")?;
    let sizes: Vec<usize> = sstr
        .split_whitespace()
        .map(|s| s.parse::<usize>().ok().filter(|&v| v >= 1))
        .collect::<Option<Vec<_>>>()
        .filter(|v| v.len() == dim)
        .ok_or_else(|| {
            IoError::parse(
                path,
                Some(sline),
                format!("sizes: {sstr:?} must be {dim} whole numbers >= 1 (dimension is {dim})"),
            )
        })?;
    Ok((dt, dim, sizes))
}

/// Where the voxels are: the RAS+ affine, the three spatial sizes, and where they came
/// from.
struct Geometry {
    affine: Affine,
    dims: [usize; 3],
    source_space: String,
    affine_source: &'static str,
}

/// The geometry from `space` / `space dimension` with `space directions` and `space
/// origin`, else from `spacings`; converted to RAS+.
fn geometry(f: &Fields<'_>, dim: usize, sizes: &[usize]) -> Result<Geometry, IoError> {
    let space = f.get("space");
    let space_dim = f.get("space dimension");
    let (affine_file, source_space, flip, affine_source, dims) = if space.is_some() || space_dim.is_some() {
        space_geometry(f, space, space_dim, dim, sizes)?
    } else {
        spacings_geometry(f, dim, sizes)?
    };
    let affine = if flip { lps_flip(&affine_file, &source_space) } else { affine_file };
    Ok(Geometry { affine, dims, source_space, affine_source })
}

/// The affine in the file's space, the space's name, whether x/y are to be negated, the
/// affine's source and the spatial sizes.
type FileGeometry = (Affine, String, bool, &'static str, [usize; 3]);

/// The geometry of a file with a `space` or a `space dimension` field.
fn space_geometry(
    f: &Fields<'_>,
    space: Option<(usize, &str)>,
    space_dim: Option<(usize, &str)>,
    dim: usize,
    sizes: &[usize],
) -> Result<FileGeometry, IoError> {
    let path = f.path;
    let (name, flip) = match space {
        Some((l, s)) => space_frame(path, l, s)?,
        None => {
            let (l, s) = space_dim.unwrap_or((0, ""));
            if s.trim() != "3" {
                return Err(IoError::unsupported(
                    path,
                    format!("line {l}: space dimension {s}: only 3-D space is read"),
                ));
            }
            ("unspecified".to_string(), false)
        }
    };
    let (dirline, dirs) = f.need("space directions")?;
    let dirs = parse_directions(path, dirline, dirs, dim)?;
    let spatial: Vec<usize> = (0..dim).filter(|&a| dirs[a].is_some()).collect();
    if spatial.len() != 3 {
        return Err(IoError::unsupported(
            path,
            format!("line {dirline}: space directions: {} spatial axes; calcmesh reads 3-D images", spatial.len()),
        ));
    }
    for a in 0..dim {
        if dirs[a].is_none() && sizes[a] != 1 {
            return Err(IoError::unsupported(
                path,
                format!("axis {a} is non-spatial with {} samples (a vector or time axis); calcmesh reads scalar 3-D images: extract one component first", sizes[a]),
            ));
        }
    }
    let origin = match f.get("space origin") {
        Some((l, s)) => parse_vector(path, l, "space origin", s)?,
        None => [0.0; 3],
    };
    let mut lin = [[0.0; 3]; 3];
    for (c, &a) in spatial.iter().enumerate() {
        let v = dirs[a].unwrap_or([0.0; 3]);
        for r in 0..3 {
            lin[r][c] = v[r];
        }
    }
    let dims = [sizes[spatial[0]], sizes[spatial[1]], sizes[spatial[2]]];
    Ok((Affine::from_parts(lin, origin), name, flip, "space directions", dims))
}

/// The geometry of a file without `space`: an axis-aligned grid of `spacings` (1 mm when
/// absent) at the origin.
fn spacings_geometry(f: &Fields<'_>, dim: usize, sizes: &[usize]) -> Result<FileGeometry, IoError> {
    let path = f.path;
    if dim != 3 {
        return Err(IoError::unsupported(
            path,
            format!("dimension {dim} without a \"space\" field; calcmesh reads 3-D images"),
        ));
    }
    let spacing = match f.get("spacings") {
        Some((l, s)) => {
            let v = parse_numbers(path, l, "spacings", s)?;
            if v.len() != 3 {
                return Err(IoError::parse(path, Some(l), format!("spacings: {} values for dimension 3", v.len())));
            }
            if let Some(bad) = v.iter().find(|x| !x.is_finite() || **x == 0.0) {
                return Err(IoError::parse(path, Some(l), format!("spacings: {bad} is not a usable voxel size")));
            }
            [v[0], v[1], v[2]]
        }
        None => [1.0; 3],
    };
    Ok((Affine::scaling(spacing), "unspecified".to_string(), false, "spacings", [sizes[0], sizes[1], sizes[2]]))
}

/// How the voxel data is stored: `encoding`, `endian`, `byte skip`, `line skip`.
struct DataLayout {
    encoding: Encoding,
    big_endian: bool,
    /// Bytes before the data (after decompression); −1: the data are the last bytes.
    byte_skip: i64,
    line_skip: usize,
}

fn data_layout(f: &Fields<'_>, dt: DataType) -> Result<DataLayout, IoError> {
    let path = f.path;
    let (eline, enc) = f.need("encoding")?;
    let enc = enc.to_ascii_lowercase();
    let encoding = match enc.as_str() {
        "raw" => Encoding::Raw,
        "gzip" | "gz" => Encoding::Gzip,
        "ascii" | "text" | "txt" => Encoding::Ascii,
        "bzip2" | "bz2" | "hex" => {
            return Err(IoError::unsupported(
                path,
                format!("line {eline}: encoding {enc}: calcmesh reads raw, gzip and ascii NRRD; re-save with gzip"),
            ))
        }
        _ => return Err(IoError::parse(path, Some(eline), format!("encoding: {enc:?} is not a NRRD encoding"))),
    };
    let big_endian = match f.get("endian") {
        Some((_, e)) if e.eq_ignore_ascii_case("little") => false,
        Some((_, e)) if e.eq_ignore_ascii_case("big") => true,
        Some((l, e)) => return Err(IoError::parse(path, Some(l), format!("endian: {e:?} (expected little or big)"))),
        None if dt.size() > 1 && encoding != Encoding::Ascii => {
            return Err(IoError::parse(
                path,
                None,
                format!("missing field \"endian\" (required for {} data)", dt.name()),
            ))
        }
        None => false,
    };
    let int_field = |k: &str, min: i64| -> Result<i64, IoError> {
        match f.get(k) {
            None => Ok(0),
            Some((l, s)) => s
                .parse::<i64>()
                .ok()
                .filter(|&v| v >= min)
                .ok_or_else(|| IoError::parse(path, Some(l), format!("{k}: {s:?} is not a whole number >= {min}"))),
        }
    };
    let byte_skip = int_field("byte skip", -1)?;
    let line_skip = int_field("line skip", 0)? as usize;
    Ok(DataLayout { encoding, big_endian, byte_skip, line_skip })
}

/// The detached data file named by `data file` (relative to the header's folder), read
/// within the budget: its bytes and path; `None` for attached data.
fn data_file(f: &Fields<'_>, limits: &Limits) -> Result<Option<(Vec<u8>, PathBuf)>, IoError> {
    let path = f.path;
    let Some((l, name)) = f.get("data file") else { return Ok(None) };
    if name.starts_with("LIST") || name.contains('%') || name.split_whitespace().count() > 1 {
        return Err(IoError::unsupported(
            path,
            format!("line {l}: data file {name:?}: multi-file data is not supported; join into one file"),
        ));
    }
    let p = path.parent().unwrap_or(Path::new(".")).join(name);
    Ok(Some((crate::limits::read_file(&p, limits)?, p)))
}

/// `payload` without its first `line_skip` lines.
fn skip_lines<'a>(data_path: &Path, mut payload: &'a [u8], line_skip: usize) -> Result<&'a [u8], IoError> {
    for _ in 0..line_skip {
        match payload.iter().position(|&b| b == b'\n') {
            Some(e) => payload = &payload[e + 1..],
            None => {
                return Err(IoError::parse(
                    data_path,
                    None,
                    format!("line skip: the data has fewer than {line_skip} lines"),
                ))
            }
        }
    }
    Ok(payload)
}

/// The voxels of `payload` (from `data_path`) as `f32`, checked against the budget and
/// against the size `dims` × the type's size exactly.
fn decode_voxels(
    path: &Path,
    data_path: &Path,
    payload: &[u8],
    dims: [usize; 3],
    dt: DataType,
    layout: &DataLayout,
    limits: &Limits,
) -> Result<Vec<f32>, IoError> {
    let (big_endian, byte_skip) = (layout.big_endian, layout.byte_skip);
    let (n, nbytes) = data_size(path, "sizes", dims, dt, limits)?;
    let shape = format!("{} × {} × {} {}", dims[0], dims[1], dims[2], dt.name());
    Ok(match layout.encoding {
        Encoding::Raw => {
            let raw = if byte_skip == -1 {
                if payload.len() < nbytes {
                    return Err(truncated(data_path, nbytes, payload.len(), &shape));
                }
                &payload[payload.len() - nbytes..]
            } else {
                let skip = byte_skip as usize;
                if payload.len() < skip {
                    return Err(truncated(data_path, nbytes, 0, &shape));
                }
                let rest = &payload[skip..];
                check_size(data_path, nbytes, rest.len(), &shape)?;
                rest
            };
            dt.decode(raw, big_endian, 1.0, 0.0)
        }
        Encoding::Gzip => {
            if byte_skip < 0 {
                return Err(IoError::parse(path, None, "byte skip: -1 is only allowed with raw encoding"));
            }
            let skip = byte_skip as usize;
            let total = nbytes.checked_add(skip).ok_or_else(|| IoError::parse(path, None, "byte skip: too large"))?;
            let raw = inflate_exact(data_path, "voxel data (after byte skip)", payload, total, false)
                .map_err(|e| reword_truncation(e, skip))?;
            dt.decode(&raw[skip..], big_endian, 1.0, 0.0)
        }
        Encoding::Ascii => {
            let text = String::from_utf8_lossy(payload);
            dt.decode_ascii(data_path, &text, n)?
        }
    })
}

/// What the header said besides the voxels, and the warning for a file without a world
/// frame.
fn nrrd_header(f: &Fields<'_>, dt: DataType, geo: Geometry, encoding: Encoding, volume: &Volume<f32>) -> ImageHeader {
    let mut header = ImageHeader::new(ImageFormat::Nrrd);
    header.compressed = encoding == Encoding::Gzip;
    header.datatype = dt.name().into();
    header.affine_source = geo.affine_source.into();
    header.source_space = geo.source_space;
    header.orientation = orientation_code(volume.affine());
    header.units = match f.get("space units") {
        Some((_, u)) => {
            let us: Vec<&str> = u.split('"').map(str::trim).filter(|s| !s.is_empty()).collect();
            if !us.is_empty() && us.iter().all(|x| *x == us[0]) {
                us[0].to_string()
            } else {
                u.to_string()
            }
        }
        None => "unknown".into(),
    };
    header.description = f.get("content").map(|(_, c)| c.to_string()).unwrap_or_default();
    if geo.affine_source == "spacings" {
        header.warnings.push(format!(
            "no \"space\" and no \"space directions\": the image has {} and no origin, so its frame is not the \
             scanner's and a heart mesh in patient coordinates will not line up; write it with its real geometry",
            if f.get("spacings").is_some() { "voxel sizes only" } else { "no voxel sizes either (1 mm assumed)" }
        ));
    }
    header
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Raw,
    Gzip,
    Ascii,
}

fn truncated(path: &Path, expected: usize, found: usize, shape: &str) -> IoError {
    IoError::parse(path, None, format!("truncated: expected {expected} bytes of voxel data ({shape}), found {found}"))
}

fn check_size(path: &Path, expected: usize, found: usize, shape: &str) -> Result<(), IoError> {
    if found < expected {
        Err(truncated(path, expected, found, shape))
    } else if found > expected {
        Err(IoError::parse(
            path,
            None,
            format!("data size: sizes × type = {expected} bytes ({shape}), but the file holds {found} bytes of data"),
        ))
    } else {
        Ok(())
    }
}

/// `inflate_exact` counts the skipped bytes; report voxel bytes only.
fn reword_truncation(e: IoError, skip: usize) -> IoError {
    if skip == 0 {
        return e;
    }
    match e {
        IoError::Parse { path, line, message } => {
            IoError::Parse { path, line, message: format!("{message} (including {skip} bytes of byte skip)") }
        }
        other => other,
    }
}

fn canonical_field(k: &str) -> String {
    let k = k.trim().to_ascii_lowercase();
    match k.as_str() {
        "datafile" => "data file".into(),
        "lineskip" => "line skip".into(),
        "byteskip" => "byte skip".into(),
        "centerings" => "centers".into(),
        _ => k,
    }
}

/// The NRRD `type` spellings of the spec.
fn nrrd_type(path: &Path, line: usize, t: &str) -> Result<DataType, IoError> {
    let t = t.trim().to_ascii_lowercase();
    Ok(match t.as_str() {
        "signed char" | "int8" | "int8_t" => DataType::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => DataType::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => DataType::I16,
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => DataType::U16,
        "int" | "signed int" | "int32" | "int32_t" => DataType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => DataType::U32,
        "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t" => DataType::I64,
        "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => DataType::U64,
        "float" => DataType::F32,
        "double" => DataType::F64,
        "block" => {
            return Err(IoError::unsupported(path, format!("line {line}: type block: opaque data is not an image")))
        }
        _ => return Err(IoError::parse(path, Some(line), format!("type: {t:?} is not a NRRD type"))),
    })
}

/// The `space` value: its canonical name and whether x/y must be negated to reach RAS.
fn space_frame(path: &Path, line: usize, s: &str) -> Result<(String, bool), IoError> {
    let l = s.trim().to_ascii_lowercase();
    Ok(match l.as_str() {
        "right-anterior-superior" | "ras" => ("RAS".into(), false),
        "left-anterior-superior" | "las" => ("LAS".into(), true),
        "left-posterior-superior" | "lps" => ("LPS".into(), true),
        "scanner-xyz" | "3d-right-handed" => (l.clone(), false),
        "3d-left-handed" => {
            return Err(IoError::unsupported(path, format!("line {line}: space {s}: a left-handed world frame")))
        }
        _ if l.ends_with("-time") || l.contains("4d") => {
            return Err(IoError::unsupported(path, format!("line {line}: space {s}: calcmesh reads 3-D images")))
        }
        _ => return Err(IoError::parse(path, Some(line), format!("space: {s:?} is not a NRRD space"))),
    })
}

/// Converts an affine in `space` (LPS or LAS) to RAS.
fn lps_flip(a: &Affine, space: &str) -> Affine {
    if space == "LAS" {
        let mut m = *a;
        for c in 0..4 {
            m.0[0][c] = -m.0[0][c];
        }
        m
    } else {
        lps_to_ras(a)
    }
}

fn parse_numbers(path: &Path, line: usize, field: &str, s: &str) -> Result<Vec<f64>, IoError> {
    s.split(|c: char| c.is_ascii_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>().map_err(|_| IoError::parse(path, Some(line), format!("{field}: {t:?} is not a number")))
        })
        .collect()
}

/// A `(x,y,z)` vector with finite entries.
fn parse_vector(path: &Path, line: usize, field: &str, s: &str) -> Result<[f64; 3], IoError> {
    let inner = s.trim();
    let inner = inner
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .ok_or_else(|| IoError::parse(path, Some(line), format!("{field}: {s:?} is not a vector \"(x,y,z)\"")))?;
    let v = parse_numbers(path, line, field, inner)?;
    if v.len() != 3 {
        return Err(IoError::parse(
            path,
            Some(line),
            format!("{field}: {s:?} has {} components (expected 3)", v.len()),
        ));
    }
    if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
        return Err(IoError::parse(path, Some(line), format!("{field}: {s:?} has a non-finite component {bad}")));
    }
    Ok([v[0], v[1], v[2]])
}

/// `space directions`: one `(x,y,z)` or `none` per axis.
fn parse_directions(path: &Path, line: usize, s: &str, dim: usize) -> Result<Vec<Option<[f64; 3]>>, IoError> {
    let mut out = Vec::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("none") {
            out.push(None);
            rest = r.trim_start();
        } else if rest.starts_with('(') {
            let end = rest.find(')').ok_or_else(|| {
                IoError::parse(path, Some(line), format!("space directions: unclosed \"(\" in {s:?}"))
            })?;
            out.push(Some(parse_vector(path, line, "space directions", &rest[..=end])?));
            rest = rest[end + 1..].trim_start();
        } else {
            return Err(IoError::parse(path, Some(line), format!("space directions: cannot read {rest:?}")));
        }
    }
    if out.len() != dim {
        return Err(IoError::parse(
            path,
            Some(line),
            format!("space directions: {} entries for dimension {dim}", out.len()),
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, header: &str, data: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        let mut b = header.as_bytes().to_vec();
        b.extend_from_slice(data);
        std::fs::write(&p, b).unwrap();
        p
    }

    const HDR: &str = "NRRD0004\n# comment\ntype: short\ndimension: 3\nspace: left-posterior-superior\nsizes: 2 3 4\nspace directions: (0.5,0,0) (0,0.6,0) (0,0,2)\nspace origin: (10,20,30)\nendian: big\nencoding: raw\nfoo:=bar\n\n";

    #[test]
    fn lps_raw_big_endian_is_flipped_to_ras() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<u8> = (0..24i16).flat_map(|v| (v - 5).to_be_bytes()).collect();
        let p = write(dir.path(), "a.nrrd", HDR, &data);
        let img = read_nrrd(&p).unwrap();
        assert_eq!(img.volume.dims, [2, 3, 4]);
        assert_eq!(img.volume.get(1, 2, 3), (1 + 2 * 2 + 3 * 6 - 5) as f32);
        let w = img.volume.voxel_to_world([1.0, 1.0, 1.0]);
        assert_eq!(w, [-10.5, -20.6, 32.0]);
        assert_eq!(img.header.source_space, "LPS");
        assert_eq!(img.header.orientation, "LPS");
    }

    #[test]
    fn extra_data_bytes_are_an_error_naming_the_sizes() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "a.nrrd", HDR, &[0u8; 50]);
        let e = read_nrrd(&p).unwrap_err().to_string();
        assert!(e.contains("48 bytes") && e.contains("50 bytes"), "{e}");
    }

    #[test]
    fn missing_endian_and_bad_directions_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "a.nrrd", &HDR.replace("endian: big\n", ""), &[0u8; 48]);
        assert!(read_nrrd(&p).unwrap_err().to_string().contains("endian"));
        let p = write(dir.path(), "b.nrrd", &HDR.replace("(0,0,2)", "(0,nan,2)"), &[0u8; 48]);
        let e = read_nrrd(&p).unwrap_err().to_string();
        assert!(e.contains("space directions") && e.contains("line 7"), "{e}");
    }

    #[test]
    fn vector_axis_of_size_one_is_dropped_larger_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let h = HDR
            .replace("dimension: 3", "dimension: 4")
            .replace("sizes: 2 3 4", "sizes: 1 2 3 4")
            .replace("directions: (", "directions: none (");
        let data: Vec<u8> = (0..24i16).flat_map(|v| v.to_be_bytes()).collect();
        let img = read_nrrd(&write(dir.path(), "v.nrrd", &h, &data)).unwrap();
        assert_eq!(img.volume.dims, [2, 3, 4]);
        let h3 = h.replace("sizes: 1 2 3 4", "sizes: 3 2 3 4");
        let e = read_nrrd(&write(dir.path(), "w.nrrd", &h3, &[0u8; 144])).unwrap_err();
        assert!(matches!(e, IoError::Unsupported { .. }), "{e}");
    }

    #[test]
    fn ascii_encoding_and_spacings_without_space() {
        let dir = tempfile::tempdir().unwrap();
        let h = "NRRD0001\ntype: float\ndimension: 3\nsizes: 2 1 2\nspacings: 0.5 1 2\nencoding: ascii\n\n";
        let img = read_nrrd(&write(dir.path(), "t.nrrd", h, b"1 2.5\n-3 4e1\n")).unwrap();
        assert_eq!(img.volume.data, vec![1.0, 2.5, -3.0, 40.0]);
        assert_eq!(img.volume.spacing(), [0.5, 1.0, 2.0]);
    }
}
