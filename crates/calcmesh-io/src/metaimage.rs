//! MetaImage images (`.mha` with the data in the same file, `.mhd` with a separate data
//! file): reader.
//!
//! # The format (Kitware MetaIO, as ITK reads and writes it)
//! A text header of `Key = Value` lines, ended by the `ElementDataFile` line; with
//! `ElementDataFile = LOCAL` the voxels follow right after that line, otherwise the value
//! names the data file (relative to the header's folder). Keys used (case-insensitive):
//!
//! | key | meaning |
//! |---|---|
//! | `ObjectType` | must be `Image` |
//! | `NDims` | 3 (or 4 with a last size of 1) |
//! | `DimSize` | voxels per axis, fastest first (the order of [`Volume`]) |
//! | `ElementType` | `MET_UCHAR`, `MET_CHAR`, `MET_USHORT`, `MET_SHORT`, `MET_UINT`, `MET_INT`, `MET_ULONG`, `MET_LONG` (4 bytes), `MET_ULONG_LONG`, `MET_LONG_LONG`, `MET_FLOAT`, `MET_DOUBLE` |
//! | `ElementSpacing` | voxel size per axis (mm) |
//! | `Offset` (`Position`, `Origin`) | world position of the centre of voxel (0,0,0) |
//! | `TransformMatrix` (`Rotation`, `Orientation`) | the direction cosines, axis by axis: values 1–3 are the world direction of axis i, 4–6 of j, 7–9 of k (ITK writes `direction[ii][jj]`… as `GetDirection(ii)[jj]`, i.e. column `ii` of ITK's direction matrix) |
//! | `BinaryDataByteOrderMSB` (`ElementByteOrderMSB`) | `True` for big-endian data |
//! | `CompressedData` | `True`: the data is one zlib stream (`CompressedDataSize` bytes) |
//! | `BinaryData` | `False`: the data is ASCII numbers |
//! | `HeaderSize` | bytes to skip in a separate data file; −1: the data are its last bytes |
//! | `ElementNumberOfChannels` | must be 1 |
//! | `AnatomicalOrientation` | informative only (ITK ignores it on reading; so do we) |
//!
//! Voxel→world (ITK's LPS world): `p = Offset + D · diag(ElementSpacing) · index`, where
//! the columns of `D` are the three direction vectors above. calcmesh's world is RAS+:
//! x and y are negated. Data lists, multi-channel and array element types are refused
//! with [`IoError::Unsupported`]; the data size must equal `DimSize` × the type's size.

use crate::image_common::{
    check_not_empty, data_size, inflate_exact, lps_to_ras, make_volume, orientation_code, split_text_header,
};
use crate::image_common::{DataType, Image, ImageFormat, ImageHeader};
use crate::limits::Limits;
use crate::IoError;
use calcmesh_mesh::{Affine, Volume};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Reads a MetaImage `.mha` / `.mhd` file into RAS+.
pub fn read_metaimage(path: &Path) -> Result<Image, IoError> {
    let limits = Limits::default();
    metaimage_from_bytes(path, &crate::limits::read_file(path, &limits)?, &limits)
}

/// Decodes the bytes of a MetaImage header (+ attached data) as [`read_metaimage`] does; `path` names the file in errors
/// (and locates a detached data file).
pub fn metaimage_from_bytes(path: &Path, bytes: &[u8], limits: &Limits) -> Result<Image, IoError> {
    check_not_empty(path, bytes)?;
    check_first_line(path, bytes)?;
    let is_data_line =
        |t: &str| t.split_once('=').is_some_and(|(k, _)| k.trim().eq_ignore_ascii_case("ElementDataFile"));
    let (lines, data_start) = split_text_header(bytes, false, is_data_line);
    let keys = Keys::parse(path, &lines)?;
    let Some(data_start) = data_start else {
        return Err(IoError::parse(
            path,
            Some(lines.len()),
            "missing required key ElementDataFile (it ends the header)",
        ));
    };
    let (dt, ndims, dims) = type_and_sizes(&keys)?;
    let affine = geometry(&keys, ndims)?;
    let storage = Storage {
        big_endian: keys.boolean("BinaryDataByteOrderMSB")?,
        compressed: keys.boolean("CompressedData")?,
        binary: match keys.get("BinaryData") {
            None => true,
            Some(_) => keys.boolean("BinaryData")?,
        },
    };
    let detached = data_file(&keys, limits)?;
    let (data_path, payload): (&Path, &[u8]) = match &detached {
        Some((b, p)) => (p.as_path(), &b[..]),
        None => (path, &bytes[data_start..]),
    };
    let values = decode_voxels(&keys, data_path, payload, dims, dt, &storage, limits)?;
    let volume = make_volume(path, "TransformMatrix / ElementSpacing / Offset", dims, affine, values)?;
    let header = metaimage_header(&keys, dt, storage.compressed, &volume);
    Ok(Image { volume, header })
}

/// MetaIO has no magic number: refuses a first line that is not a known MetaIO key.
fn check_first_line(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    let first_end = bytes.iter().position(|&b| b == b'\n').unwrap_or(bytes.len()).min(200);
    let first = String::from_utf8_lossy(&bytes[..first_end]);
    let looks_like_key = first.split_once('=').is_some_and(|(k, _)| is_known_key(k.trim()));
    if !looks_like_key {
        return Err(IoError::parse(
            path,
            Some(1),
            format!(
                "wrong magic: first line is {:?}, not a MetaImage \"Key = Value\" line (e.g. \"ObjectType = Image\")",
                first.trim_end()
            ),
        ));
    }
    Ok(())
}

/// The header's keys in canonical spelling, each with its line and value.
struct Keys<'p> {
    path: &'p Path,
    map: BTreeMap<String, (usize, String)>,
}

impl<'p> Keys<'p> {
    /// The `Key = Value` lines; a key given twice is an error.
    fn parse(path: &'p Path, lines: &[(usize, std::borrow::Cow<'_, str>)]) -> Result<Keys<'p>, IoError> {
        let mut fields: BTreeMap<String, (usize, String)> = BTreeMap::new();
        for (no, text) in lines {
            let t = text.trim();
            if t.is_empty() {
                continue;
            }
            let Some((k, v)) = t.split_once('=') else {
                return Err(IoError::parse(path, Some(*no), format!("{t:?} is not a \"Key = Value\" line")));
            };
            let key = canonical_key(k.trim());
            if let Some((prev, _)) = fields.insert(key.clone(), (*no, v.trim().to_string())) {
                return Err(IoError::parse(path, Some(*no), format!("{key} given twice (also on line {prev})")));
            }
        }
        Ok(Keys { path, map: fields })
    }

    fn get(&self, k: &str) -> Option<(usize, &str)> {
        self.map.get(k).map(|(l, v)| (*l, v.as_str()))
    }

    fn need(&self, k: &str) -> Result<(usize, &str), IoError> {
        self.get(k).ok_or_else(|| IoError::parse(self.path, None, format!("missing required key {k}")))
    }

    /// A `True` / `False` key (`1` / `0` too); false when absent.
    fn boolean(&self, k: &str) -> Result<bool, IoError> {
        match self.get(k) {
            None => Ok(false),
            Some((_, v)) if v.eq_ignore_ascii_case("true") || v == "1" => Ok(true),
            Some((_, v)) if v.eq_ignore_ascii_case("false") || v == "0" => Ok(false),
            Some((l, v)) => Err(IoError::parse(self.path, Some(l), format!("{k}: {v:?} (expected True or False)"))),
        }
    }

    /// `count` finite numbers, or `default` when the key is absent.
    fn numbers(&self, k: &str, count: usize, default: Vec<f64>, ndims: usize) -> Result<Vec<f64>, IoError> {
        let path = self.path;
        let Some((l, s)) = self.get(k) else { return Ok(default) };
        let v: Vec<f64> = s
            .split_whitespace()
            .map(|t| t.parse::<f64>().map_err(|_| IoError::parse(path, Some(l), format!("{k}: {t:?} is not a number"))))
            .collect::<Result<_, _>>()?;
        if v.len() != count {
            return Err(IoError::parse(
                path,
                Some(l),
                format!("{k}: {} values (expected {count} for NDims = {ndims})", v.len()),
            ));
        }
        if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
            return Err(IoError::parse(path, Some(l), format!("{k}: {bad} is not finite")));
        }
        Ok(v)
    }
}

/// `ObjectType`, `NDims`, `DimSize`, `ElementNumberOfChannels` and `ElementType`: the voxel
/// type, the number of dimensions and the three spatial sizes.
fn type_and_sizes(keys: &Keys<'_>) -> Result<(DataType, usize, [usize; 3]), IoError> {
    let path = keys.path;
    if let Some((l, o)) = keys.get("ObjectType") {
        if !o.eq_ignore_ascii_case("Image") {
            return Err(IoError::unsupported(path, format!("line {l}: ObjectType = {o}: only images are read")));
        }
    }
    let (nl, nd) = keys.need("NDims")?;
    let ndims: usize = nd
        .parse()
        .ok()
        .filter(|n| (1..=10).contains(n))
        .ok_or_else(|| IoError::parse(path, Some(nl), format!("NDims: {nd:?} is not a number 1..10")))?;
    let (dl, ds) = keys.need("DimSize")?;
    let sizes: Vec<usize> = ds
        .split_whitespace()
        .map(|s| s.parse::<usize>().ok().filter(|&v| v >= 1))
        .collect::<Option<Vec<_>>>()
        .filter(|v| v.len() == ndims)
        .ok_or_else(|| IoError::parse(path, Some(dl), format!("DimSize: {ds:?} must be {ndims} whole numbers >= 1")))?;
    if ndims < 3 || sizes[3..].iter().any(|&s| s != 1) {
        return Err(IoError::unsupported(
            path,
            format!("line {dl}: DimSize = {ds}: calcmesh reads 3-D images (NDims = 3, or 4 with a last size of 1)"),
        ));
    }
    if let Some((l, c)) = keys.get("ElementNumberOfChannels") {
        if c.trim() != "1" {
            return Err(IoError::unsupported(
                path,
                format!("line {l}: ElementNumberOfChannels = {c}: calcmesh reads scalar images; extract one channel"),
            ));
        }
    }
    let (tl, ts) = keys.need("ElementType")?;
    let dt = met_type(path, tl, ts)?;
    Ok((dt, ndims, [sizes[0], sizes[1], sizes[2]]))
}

/// The RAS+ voxel→world affine from `ElementSpacing`, `Offset` and `TransformMatrix`
/// (ITK's LPS world).
fn geometry(keys: &Keys<'_>, ndims: usize) -> Result<Affine, IoError> {
    let spacing = keys.numbers("ElementSpacing", ndims, vec![1.0; ndims], ndims)?;
    let offset = keys.numbers("Offset", ndims, vec![0.0; ndims], ndims)?;
    let eye: Vec<f64> = (0..ndims * ndims).map(|n| if n / ndims == n % ndims { 1.0 } else { 0.0 }).collect();
    let matrix = keys.numbers("TransformMatrix", ndims * ndims, eye, ndims)?;
    // Column c of the 3×3 linear part = direction of axis c (values c·n .. c·n+2) × spacing.
    let mut lin = [[0.0; 3]; 3];
    for c in 0..3 {
        for r in 0..3 {
            lin[r][c] = matrix[c * ndims + r] * spacing[c];
        }
    }
    let lps = Affine::from_parts(lin, [offset[0], offset[1], offset[2]]);
    Ok(lps_to_ras(&lps))
}

/// How the voxel data is stored.
struct Storage {
    /// `BinaryDataByteOrderMSB`.
    big_endian: bool,
    /// `CompressedData`: one zlib stream.
    compressed: bool,
    /// `BinaryData` (true when absent); false: ASCII numbers.
    binary: bool,
}

/// The detached data file named by `ElementDataFile` (relative to the header's folder),
/// read within the budget: its bytes and path; `None` for `LOCAL` data.
fn data_file(keys: &Keys<'_>, limits: &Limits) -> Result<Option<(Vec<u8>, PathBuf)>, IoError> {
    let path = keys.path;
    let (fl, file) = keys.need("ElementDataFile")?;
    if file.eq_ignore_ascii_case("LOCAL") {
        return Ok(None);
    }
    if file.starts_with("LIST") || file.contains('%') || file.split_whitespace().count() > 1 {
        return Err(IoError::unsupported(
            path,
            format!("line {fl}: ElementDataFile = {file}: multi-file data is not supported; save as one .mha"),
        ));
    }
    let p = path.parent().unwrap_or(Path::new(".")).join(file);
    Ok(Some((crate::limits::read_file(&p, limits)?, p)))
}

/// The voxels of `payload` (from `data_path`) as `f32`, checked against the budget and
/// against the size `DimSize` × the type's size exactly.
fn decode_voxels(
    keys: &Keys<'_>,
    data_path: &Path,
    payload: &[u8],
    dims: [usize; 3],
    dt: DataType,
    storage: &Storage,
    limits: &Limits,
) -> Result<Vec<f32>, IoError> {
    let path = keys.path;
    let (n, nbytes) = data_size(path, "DimSize", dims, dt, limits)?;
    let shape = format!("{} × {} × {} {}", dims[0], dims[1], dims[2], dt.name());
    let header_size =
        match keys.get("HeaderSize") {
            None => 0i64,
            Some((l, s)) => s.parse::<i64>().ok().filter(|&v| v >= -1).ok_or_else(|| {
                IoError::parse(path, Some(l), format!("HeaderSize: {s:?} is not a whole number >= -1"))
            })?,
        };
    let big_endian = storage.big_endian;
    Ok(if storage.compressed {
        let mut stream = payload;
        if let Some((l, s)) = keys.get("CompressedDataSize") {
            let size: usize = s
                .parse()
                .map_err(|_| IoError::parse(path, Some(l), format!("CompressedDataSize: {s:?} is not a byte count")))?;
            if size > stream.len() {
                return Err(IoError::parse(
                    data_path,
                    None,
                    format!("truncated: CompressedDataSize is {size} bytes, found {}", stream.len()),
                ));
            }
            stream = &stream[..size];
        }
        let raw = inflate_exact(data_path, "voxel data", stream, nbytes, false)?;
        dt.decode(&raw, big_endian, 1.0, 0.0)
    } else if !storage.binary {
        dt.decode_ascii(data_path, &String::from_utf8_lossy(payload), n)?
    } else {
        let raw = if header_size == -1 {
            if payload.len() < nbytes {
                return Err(truncated(data_path, nbytes, payload.len(), &shape));
            }
            &payload[payload.len() - nbytes..]
        } else {
            let skip = (header_size as usize).min(payload.len());
            let rest = &payload[skip..];
            if rest.len() < nbytes {
                return Err(truncated(data_path, nbytes, rest.len(), &shape));
            }
            if rest.len() > nbytes {
                return Err(IoError::parse(
                    data_path,
                    None,
                    format!("data size: DimSize × ElementType = {nbytes} bytes ({shape}), but the file holds {} bytes of data", rest.len()),
                ));
            }
            rest
        };
        dt.decode(raw, big_endian, 1.0, 0.0)
    })
}

/// What the header said besides the voxels, and the warning for a file without a voxel
/// size.
fn metaimage_header(keys: &Keys<'_>, dt: DataType, compressed: bool, volume: &Volume<f32>) -> ImageHeader {
    let mut header = ImageHeader::new(ImageFormat::MetaImage);
    header.compressed = compressed;
    header.datatype = dt.name().into();
    header.affine_source = "TransformMatrix".into();
    header.source_space = "LPS".into();
    header.orientation = orientation_code(volume.affine());
    header.units = "mm".into();
    header.description = keys.get("Comment").map(|(_, c)| c.to_string()).unwrap_or_default();
    if keys.get("ElementSpacing").is_none() {
        header.warnings.push("no ElementSpacing: 1 mm voxels assumed; write the image with its voxel size".into());
    }
    header
}

fn truncated(path: &Path, expected: usize, found: usize, shape: &str) -> IoError {
    IoError::parse(path, None, format!("truncated: expected {expected} bytes of voxel data ({shape}), found {found}"))
}

/// The MetaIO keys calcmesh knows (the header's first line must be one of them).
const KEYS: [&str; 22] = [
    "ObjectType",
    "ObjectSubType",
    "NDims",
    "DimSize",
    "ElementType",
    "ElementSpacing",
    "ElementSize",
    "Offset",
    "TransformMatrix",
    "CenterOfRotation",
    "AnatomicalOrientation",
    "BinaryData",
    "BinaryDataByteOrderMSB",
    "CompressedData",
    "CompressedDataSize",
    "HeaderSize",
    "ElementNumberOfChannels",
    "ElementDataFile",
    "Comment",
    "Modality",
    "ID",
    "Name",
];

fn synonym(k: &str) -> Option<&'static str> {
    match k.to_ascii_lowercase().as_str() {
        "position" | "origin" => Some("Offset"),
        "rotation" | "orientation" => Some("TransformMatrix"),
        "elementbyteordermsb" => Some("BinaryDataByteOrderMSB"),
        _ => None,
    }
}

/// Canonical spelling of a MetaIO key, merging the synonyms.
fn canonical_key(k: &str) -> String {
    if let Some(s) = synonym(k) {
        return s.to_string();
    }
    KEYS.iter().find(|c| c.eq_ignore_ascii_case(k)).map(|c| c.to_string()).unwrap_or_else(|| k.to_string())
}

fn is_known_key(k: &str) -> bool {
    synonym(k).is_some() || KEYS.iter().any(|c| c.eq_ignore_ascii_case(k))
}

fn met_type(path: &Path, line: usize, t: &str) -> Result<DataType, IoError> {
    Ok(match t.trim().to_ascii_uppercase().as_str() {
        "MET_UCHAR" => DataType::U8,
        "MET_CHAR" => DataType::I8,
        "MET_USHORT" => DataType::U16,
        "MET_SHORT" => DataType::I16,
        "MET_UINT" | "MET_ULONG" => DataType::U32,
        "MET_INT" | "MET_LONG" => DataType::I32,
        "MET_ULONG_LONG" => DataType::U64,
        "MET_LONG_LONG" => DataType::I64,
        "MET_FLOAT" => DataType::F32,
        "MET_DOUBLE" => DataType::F64,
        u if u.ends_with("_ARRAY") || u.starts_with("MET_") => {
            return Err(IoError::unsupported(
                path,
                format!("line {line}: ElementType = {t}: calcmesh reads scalar integer and float images"),
            ))
        }
        _ => return Err(IoError::parse(path, Some(line), format!("ElementType: {t:?} is not a MetaIO type"))),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HDR: &str = "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\nCompressedData = False\nTransformMatrix = 0 1 0 -1 0 0 0 0 1\nOffset = 1 2 3\nElementSpacing = 0.5 2 3\nDimSize = 2 2 2\nElementType = MET_SHORT\nElementDataFile = LOCAL\n";

    fn write(dir: &Path, name: &str, header: &str, data: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        let mut b = header.as_bytes().to_vec();
        b.extend_from_slice(data);
        std::fs::write(&p, b).unwrap();
        p
    }

    #[test]
    fn transform_matrix_rows_are_axis_directions_and_lps_becomes_ras() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<u8> = (0..8i16).flat_map(|v| v.to_le_bytes()).collect();
        let img = read_metaimage(&write(dir.path(), "a.mha", HDR, &data)).unwrap();
        // axis i runs along LPS +y (posterior) with 0.5 mm, j along LPS −x (= RAS +x... ) with 2 mm.
        let o = img.volume.voxel_to_world([0.0; 3]);
        assert_eq!(o, [-1.0, -2.0, 3.0]);
        let i1 = img.volume.voxel_to_world([1.0, 0.0, 0.0]);
        assert_eq!(i1, [-1.0, -2.5, 3.0]); // LPS (1, 2.5, 3)
        let j1 = img.volume.voxel_to_world([0.0, 1.0, 0.0]);
        assert_eq!(j1, [1.0, -2.0, 3.0]); // LPS (-1, 2, 3)
        assert_eq!(img.header.orientation, "PRS");
        assert_eq!(img.volume.get(1, 1, 1), 7.0);
    }

    #[test]
    fn multi_channel_and_missing_data_file_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let h = HDR.replace("ElementType", "ElementNumberOfChannels = 3\nElementType");
        assert!(matches!(read_metaimage(&write(dir.path(), "c.mha", &h, &[0; 48])), Err(IoError::Unsupported { .. })));
        let h = HDR.replace("ElementDataFile = LOCAL\n", "");
        let e = read_metaimage(&write(dir.path(), "d.mha", &h, &[])).unwrap_err().to_string();
        assert!(e.contains("ElementDataFile"), "{e}");
    }

    #[test]
    fn detached_mhd_reads_its_raw_file() {
        let dir = tempfile::tempdir().unwrap();
        let data: Vec<u8> = (0..8i16).flat_map(|v| (v * 3).to_be_bytes()).collect();
        std::fs::write(dir.path().join("d.raw"), &data).unwrap();
        let h = HDR.replace("LOCAL", "d.raw").replace("MSB = False", "MSB = True");
        let img = read_metaimage(&write(dir.path(), "d.mhd", &h, &[])).unwrap();
        assert_eq!(img.volume.data, (0..8).map(|v| (v * 3) as f32).collect::<Vec<_>>());
    }
}
