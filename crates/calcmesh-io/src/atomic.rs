//! Atomic file output: write to a temporary file in the target's folder, then rename.
//!
//! The temporary file is `.NAME.tmp-PID` beside `NAME`. While it exists it is listed in a
//! process-wide registry, so that a signal handler can remove every temporary file of an
//! interrupted write ([`remove_live_temps`]); what a killed process (SIGKILL) left behind
//! is removed by the next run into the same folder ([`remove_stale_temps`]). A file under
//! its final name is always complete: it appears by `rename`.

use crate::IoError;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Temporary files being written now (the only process-wide state of this crate: it
/// exists so that an interrupt can clean up).
static LIVE_TEMPS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn live() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    LIVE_TEMPS.lock().unwrap_or_else(|e| e.into_inner())
}

/// Writes `path` atomically: `body` writes into a buffered temporary file beside `path`,
/// which is flushed, synced and renamed over `path` only when `body` succeeds. On error
/// the temporary file is removed and `path` is left as it was.
pub fn write_atomic<F>(path: &Path, body: F) -> Result<(), IoError>
where
    F: FnOnce(&mut dyn Write) -> std::io::Result<()>,
{
    let tmp = temp_path(path);
    live().push(tmp.clone());
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        body(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    live().retain(|p| p != &tmp);
    result.map_err(|e| IoError::os(path, e))
}

/// Like [`write_atomic`], for bodies that fail with an [`IoError`] of their own.
pub fn write_atomic_with<F>(path: &Path, body: F) -> Result<(), IoError>
where
    F: FnOnce(&mut dyn Write) -> Result<(), IoError>,
{
    let mut inner: Option<IoError> = None;
    let r = write_atomic(path, |w| {
        body(w).map_err(|e| {
            let msg = e.to_string();
            inner = Some(e);
            std::io::Error::other(msg)
        })
    });
    match (r, inner) {
        (_, Some(e)) => Err(e),
        (r, None) => r,
    }
}

/// Removes the temporary file of every write in progress; returns how many were removed.
/// For a signal handler thread, just before the process exits.
pub fn remove_live_temps() -> usize {
    remove_live_temps_where(|_| true)
}

fn remove_live_temps_where(pred: impl Fn(&Path) -> bool) -> usize {
    let mut temps = live();
    let mut n = 0;
    temps.retain(|p| {
        if !pred(p) {
            return true;
        }
        n += usize::from(std::fs::remove_file(p).is_ok());
        false
    });
    n
}

/// Removes from `dir` the temporary files that an interrupted write of one of `names`
/// left behind (`.NAME.tmp-PID` whose process `PID` no longer runs); returns their
/// paths. Files of a write still in progress in another process are left alone.
pub fn remove_stale_temps(dir: &Path, names: &[&str]) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let file_name = e.file_name();
        let Some(n) = file_name.to_str() else { continue };
        let Some((name, pid)) = n.strip_prefix('.').and_then(|r| r.rsplit_once(".tmp-")) else { continue };
        let Ok(pid) = pid.parse::<u32>() else { continue };
        if !names.contains(&name) || process_runs(pid) {
            continue;
        }
        if e.file_type().is_ok_and(|t| t.is_file()) && std::fs::remove_file(e.path()).is_ok() {
            removed.push(e.path());
        }
    }
    removed.sort();
    removed
}

/// Whether process `pid` runs (Linux: `/proc/PID`; where there is no `/proc`, every
/// other process is taken to run, so nothing of theirs is removed).
fn process_runs(pid: u32) -> bool {
    if pid == std::process::id() {
        return false;
    }
    if Path::new("/proc/self").exists() {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = format!(".{name}.tmp-{}", std::process::id());
    path.with_file_name(tmp)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_no_file_and_keeps_the_old_one() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.txt");
        std::fs::write(&p, "old").unwrap();
        let r = write_atomic(&p, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("boom"))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        write_atomic(&p, |w| w.write_all(b"new")).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        assert!(!live().iter().any(|t| t.starts_with(dir.path())), "no temporary file stays registered");
    }

    #[test]
    fn a_write_in_progress_is_registered_and_removed_on_interrupt() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calcified.inp");
        let r = write_atomic(&p, |w| {
            w.write_all(b"half")?;
            w.flush()?;
            let tmp = temp_path(&p);
            assert!(tmp.exists() && live().contains(&tmp));
            // what the signal handler does (here only for this test's folder: other tests
            // of this binary may be writing now)
            assert_eq!(remove_live_temps_where(|t| t.starts_with(dir.path())), 1);
            assert!(!tmp.exists());
            Err(std::io::Error::other("interrupted"))
        });
        assert!(r.is_err() && !p.exists());
    }

    #[test]
    fn stale_temps_of_dead_processes_are_removed_and_others_kept() {
        let dir = tempfile::tempdir().unwrap();
        // pid 1 runs; 4194304 is above Linux's pid_max, so no process has it
        let dead = dir.path().join(".calcified.inp.tmp-4194304");
        let alive = dir.path().join(".calcified.vtu.tmp-1");
        let foreign = dir.path().join(".notes.txt.tmp-4194304");
        let user = dir.path().join("calcified.inp.tmp-4194304");
        for f in [&dead, &alive, &foreign, &user] {
            std::fs::write(f, b"").unwrap();
        }
        let removed = remove_stale_temps(dir.path(), &["calcified.inp", "calcified.vtu"]);
        assert_eq!(removed, vec![dead.clone()]);
        assert!(!dead.exists() && alive.exists() && foreign.exists() && user.exists());
    }
}
