//! The memory budget of a read, and the one function that opens an input file.
//!
//! Every reader takes a [`Limits`]. Before it allocates for what a header claims (voxels,
//! nodes, elements, set members, a detached data file), it asks [`Limits::check`]; while
//! it decompresses or parses, what it has actually produced is bounded by the same budget
//! ([`Limits::read_bounded`]). Beyond the budget the read stops with
//! [`IoError::OverBudget`], which names the file, what was claimed, and what to do.
//!
//! Only regular files are read ([`read_file`]): a character device (`/dev/zero`), a FIFO,
//! a socket or a directory is refused before anything is read from it, whether it is
//! named directly, through a symlink, or by an `*INCLUDE`, a NRRD `data file` or a
//! MetaImage `ElementDataFile`.
//!
//! ```
//! use calcmesh_io::limits::Limits;
//! let small = Limits::with_max_bytes(1 << 20);
//! let e = small.check("big.nii".as_ref(), "the voxel data", 3 << 20).unwrap_err().to_string();
//! assert!(e.contains("3.0 MiB") && e.contains("1.0 MiB budget") && e.contains("--max-memory"));
//! ```

use crate::IoError;
use std::io::Read;
use std::path::Path;

/// The default budget: 4 GiB, ample for a 512 × 512 × 600 CTA (a 315 MB int16 file, its
/// 629 MB of `f32` voxels) and the working copies the pipeline makes of its crop.
pub const DEFAULT_MAX_BYTES: u64 = 4 << 30;

/// The smallest budget [`Limits::with_max_bytes`] is meant for (smaller values are
/// accepted, and refuse most files).
pub const MIN_MAX_BYTES: u64 = 1 << 20;

/// How much memory one read may take.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// The most bytes a reader allocates for one file's content (its bytes, the decoded
    /// voxels, the parsed nodes, elements and sets together).
    pub max_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits { max_bytes: DEFAULT_MAX_BYTES }
    }
}

impl Limits {
    /// A budget of `max_bytes`.
    pub fn with_max_bytes(max_bytes: u64) -> Limits {
        Limits { max_bytes }
    }

    /// Refuses `bytes` of `what` (the voxel data, the node table, ...) when they exceed
    /// the budget.
    pub fn check(&self, path: &Path, what: &str, bytes: u64) -> Result<(), IoError> {
        if bytes > self.max_bytes {
            return Err(IoError::OverBudget {
                path: path.to_path_buf(),
                what: what.to_string(),
                bytes,
                budget: self.max_bytes,
            });
        }
        Ok(())
    }

    /// [`Limits::check`] for `count` items of `item_bytes` each, with overflow counted as
    /// over the budget.
    pub fn check_items(&self, path: &Path, what: &str, count: u64, item_bytes: u64) -> Result<(), IoError> {
        self.check(path, what, count.saturating_mul(item_bytes))
    }

    /// Reads `r` to its end, stopping with [`IoError::OverBudget`] as soon as more than
    /// the budget has come out of it (a decompression bomb stops there, not at the
    /// end of the stream).
    pub fn read_bounded(&self, path: &Path, what: &str, r: &mut dyn Read) -> Result<Vec<u8>, IoError> {
        let mut buf = Vec::new();
        let mut take = r.take(self.max_bytes.saturating_add(1));
        take.read_to_end(&mut buf).map_err(|e| IoError::parse(path, None, format!("{what}: {e}")))?;
        if buf.len() as u64 > self.max_bytes {
            return Err(IoError::OverBudget {
                path: path.to_path_buf(),
                what: format!("{what} (decompressed, at least)"),
                bytes: buf.len() as u64,
                budget: self.max_bytes,
            });
        }
        Ok(buf)
    }
}

/// A byte count for people: `512 B`, `3.0 MiB`, `10.0 GiB`.
pub fn format_bytes(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

/// Refuses anything but a regular file (after following symlinks): a directory, a
/// device such as `/dev/zero`, a FIFO or a socket.
pub fn check_regular_file(path: &Path) -> Result<std::fs::Metadata, IoError> {
    let meta = std::fs::metadata(path).map_err(|e| IoError::os(path, e))?;
    if meta.is_file() {
        return Ok(meta);
    }
    let what = if meta.is_dir() {
        "is a directory, not a file: give the path of the file itself".to_string()
    } else {
        use std::os::unix::fs::FileTypeExt;
        let ft = meta.file_type();
        let kind = if ft.is_char_device() {
            "a character device"
        } else if ft.is_block_device() {
            "a block device"
        } else if ft.is_fifo() {
            "a FIFO (named pipe)"
        } else if ft.is_socket() {
            "a socket"
        } else {
            "not a regular file"
        };
        format!("is {kind}, not a regular file: calcmesh reads only regular files; copy the data into a file")
    };
    Err(IoError::os(path, std::io::Error::new(std::io::ErrorKind::InvalidInput, what)))
}

/// Reads a whole regular file whose size is within the budget (see
/// [`check_regular_file`]).
pub fn read_file(path: &Path, limits: &Limits) -> Result<Vec<u8>, IoError> {
    let meta = check_regular_file(path)?;
    limits.check(path, "the file", meta.len())?;
    let mut f = std::fs::File::open(path).map_err(|e| IoError::os(path, e))?;
    // a file that grows while it is read is still cut at the budget
    let mut buf = Vec::with_capacity(meta.len() as usize);
    (&mut f).take(limits.max_bytes.saturating_add(1)).read_to_end(&mut buf).map_err(|e| IoError::os(path, e))?;
    limits.check(path, "the file", buf.len() as u64)?;
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_read_as_people_write_them() {
        assert_eq!(format_bytes(512), "512 B");
        assert_eq!(format_bytes(3 << 20), "3.0 MiB");
        assert_eq!(format_bytes(10 << 30), "10.0 GiB");
        assert_eq!(format_bytes(1536), "1.5 KiB");
    }

    #[test]
    fn devices_fifos_and_directories_are_refused_by_kind() {
        let e = read_file(Path::new("/dev/zero"), &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("/dev/zero") && e.contains("character device"), "{e}");
        let d = tempfile::tempdir().unwrap();
        let e = read_file(d.path(), &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("directory"), "{e}");
        let fifo = d.path().join("pipe.inp");
        assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
        let e = read_file(&fifo, &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("pipe.inp") && e.contains("FIFO"), "{e}");
        // a symlink to a device is the device
        let link = d.path().join("zero.nii");
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        let e = read_file(&link, &Limits::default()).unwrap_err().to_string();
        assert!(e.contains("character device"), "{e}");
    }

    #[test]
    fn a_file_over_the_budget_is_refused_before_it_is_read() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("big.inp");
        std::fs::write(&p, vec![b'x'; 4096]).unwrap();
        let e = read_file(&p, &Limits::with_max_bytes(1000)).unwrap_err().to_string();
        assert!(e.contains("big.inp") && e.contains("4.0 KiB") && e.contains("budget"), "{e}");
        assert_eq!(read_file(&p, &Limits::with_max_bytes(4096)).unwrap().len(), 4096);
    }

    #[test]
    fn a_bounded_read_stops_just_past_the_budget() {
        let mut zeros = std::io::repeat(0).take(1 << 30);
        let e = Limits::with_max_bytes(1 << 16).read_bounded(Path::new("b.gz"), "the data", &mut zeros);
        let e = e.unwrap_err().to_string();
        assert!(e.contains("b.gz") && e.contains("64.0 KiB budget"), "{e}");
    }
}
