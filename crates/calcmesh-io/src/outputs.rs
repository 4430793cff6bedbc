//! A command's outputs never resolve to one of its inputs.
//!
//! Every command that writes collects its input files in an [`InputFiles`] and checks each
//! path it is about to write with [`InputFiles::check`] before it reads or writes
//! anything. An output is refused when it *is* an input: the same path, a path that
//! resolves to it through symlinks or `..`, or another name of the same file (a hard
//! link: same device and inode). A path that does not exist yet is resolved through its
//! folder, so `OUT/y0.nii.gz` is recognised as the input `D/y0.nii.gz` when `OUT` is a
//! symlink to `D`.
//!
//! ```
//! use calcmesh_io::outputs::InputFiles;
//! let d = tempfile::tempdir().unwrap();
//! let heart = d.path().join("heart.inp");
//! std::fs::write(&heart, "*NODE\n").unwrap();
//! let mut inputs = InputFiles::new();
//! inputs.add("heart mesh", &heart);
//! let e = inputs.check(&d.path().join(".").join("heart.inp")).unwrap_err().to_string();
//! assert!(e.contains("the heart mesh") && e.contains("never overwrites"));
//! assert!(inputs.check(&d.path().join("calcified.inp")).is_ok());
//! ```

use crate::IoError;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// One input file, by every identity an output could share with it.
#[derive(Clone, Debug)]
struct Input {
    role: String,
    path: PathBuf,
    canonical: Option<PathBuf>,
    id: Option<(u64, u64)>,
}

/// The input files of a command.
#[derive(Clone, Debug, Default)]
pub struct InputFiles {
    inputs: Vec<Input>,
}

/// `(canonical path, (device, inode))` of `p`; a path that does not exist is resolved
/// through its parent folder and has no inode.
fn resolve(p: &Path) -> (Option<PathBuf>, Option<(u64, u64)>) {
    if let Ok(m) = std::fs::metadata(p) {
        return (std::fs::canonicalize(p).ok(), Some((m.dev(), m.ino())));
    }
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let canonical = match (std::fs::canonicalize(parent), p.file_name()) {
        (Ok(d), Some(n)) => Some(d.join(n)),
        _ => None,
    };
    (canonical, None)
}

impl InputFiles {
    /// No inputs yet.
    pub fn new() -> InputFiles {
        InputFiles::default()
    }

    /// Records `path` as the input called `role` (`"heart mesh"`, `"image"`, ...). A path
    /// that does not exist is recorded too (its read fails later, with its own error).
    pub fn add(&mut self, role: &str, path: &Path) -> &mut Self {
        let (canonical, id) = resolve(path);
        self.inputs.push(Input { role: role.to_string(), path: path.to_path_buf(), canonical, id });
        self
    }

    /// [`InputFiles::add`] for an optional input.
    pub fn add_opt(&mut self, role: &str, path: Option<&Path>) -> &mut Self {
        if let Some(p) = path {
            self.add(role, p);
        }
        self
    }

    /// The input `out` resolves to, if any: `(role, the input's path as given)`.
    pub fn find(&self, out: &Path) -> Option<(&str, &Path)> {
        let (canonical, id) = resolve(out);
        self.inputs
            .iter()
            .find(|i| {
                (id.is_some() && i.id == id)
                    || (canonical.is_some() && i.canonical == canonical)
                    || (canonical.is_none() && i.path == out)
            })
            .map(|i| (i.role.as_str(), i.path.as_path()))
    }

    /// Refuses `out` when it resolves to an input, naming both.
    pub fn check(&self, out: &Path) -> Result<(), IoError> {
        match self.find(out) {
            None => Ok(()),
            Some((role, input)) => Err(IoError::OutputIsInput {
                path: out.to_path_buf(),
                role: role.to_string(),
                input: input.to_path_buf(),
            }),
        }
    }

    /// [`InputFiles::check`] for each of `names` inside the folder `dir`.
    pub fn check_in(&self, dir: &Path, names: &[&str]) -> Result<(), IoError> {
        names.iter().try_for_each(|n| self.check(&dir.join(n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_file_by_any_name_is_refused_and_others_pass() {
        let d = tempfile::tempdir().unwrap();
        let a = d.path().join("a.nii.gz");
        std::fs::write(&a, b"x").unwrap();
        let sub = d.path().join("sub");
        std::fs::create_dir(&sub).unwrap();
        let mut inputs = InputFiles::new();
        inputs.add("image", &a);
        // the path itself, through `..`, through a symlinked folder, a symlink, a hard link
        let link_dir = d.path().join("linked");
        std::os::unix::fs::symlink(d.path(), &link_dir).unwrap();
        let sym = sub.join("sym.nii.gz");
        std::os::unix::fs::symlink(&a, &sym).unwrap();
        let hard = sub.join("hard.nii.gz");
        std::fs::hard_link(&a, &hard).unwrap();
        for out in [a.clone(), sub.join("../a.nii.gz"), link_dir.join("a.nii.gz"), sym, hard] {
            let e = inputs.check(&out).unwrap_err().to_string();
            assert!(e.contains("the image") && e.contains("a.nii.gz"), "{}: {e}", out.display());
        }
        // a new file beside it, and a missing input, are fine
        assert!(inputs.check(&sub.join("a.nii.gz")).is_ok());
        inputs.add("segmentation", &d.path().join("missing.nii.gz"));
        assert!(inputs.check(&d.path().join("other.nii.gz")).is_ok());
        assert!(inputs.check(&link_dir.join("missing.nii.gz")).is_err(), "a missing input is still an input");
        assert!(inputs.check_in(&link_dir, &["y0.nii.gz", "a.nii.gz"]).is_err());
    }
}
