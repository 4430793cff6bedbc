//! Child processes with limits: the isolation of `eval-mesh` and `batch`. A child leads
//! its own process group (TetGen runs in forked grandchildren), so a time limit kills
//! the whole group; an address-space limit (`RLIMIT_AS`) makes an allocation past it
//! fail in the child, which then stops, alone.

use std::io::Read;
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// How a child ended.
#[derive(Debug)]
pub struct Finished {
    /// Its exit status; `None` when it ran past the time limit and was killed.
    pub status: Option<ExitStatus>,
    /// What it printed.
    pub stdout: Vec<u8>,
    /// See `stdout`.
    pub stderr: Vec<u8>,
    /// Wall time, s.
    pub seconds: f64,
}

/// Runs `cmd` (stdin closed, stdout and stderr captured) with a time limit and, when
/// given, an address-space limit in bytes. Errors: the child could not be started or
/// waited for (it is killed then).
pub fn run_limited(cmd: &mut Command, timeout: Duration, max_bytes: Option<u64>) -> std::io::Result<Finished> {
    let t0 = Instant::now();
    cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
        if let Some(limit) = max_bytes {
            // SAFETY: setrlimit(2) is async-signal-safe and touches no memory of the
            // parent; the closure runs in the forked child before exec.
            unsafe {
                cmd.pre_exec(move || {
                    let r = libc::rlimit { rlim_cur: limit as libc::rlim_t, rlim_max: limit as libc::rlim_t };
                    if libc::setrlimit(libc::RLIMIT_AS, &r) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
        }
    }
    #[cfg(not(unix))]
    let _ = max_bytes;
    let mut child = cmd.spawn()?;
    let drain = |r: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            if let Some(mut r) = r {
                let _ = r.read_to_end(&mut buf);
            }
            buf
        })
    };
    let out = drain(child.stdout.take().map(|s| Box::new(s) as Box<dyn Read + Send>));
    let err = drain(child.stderr.take().map(|s| Box::new(s) as Box<dyn Read + Send>));
    let status = loop {
        match child.try_wait() {
            Ok(Some(s)) => break Some(s),
            Ok(None) if t0.elapsed() > timeout => {
                kill_group(&mut child);
                let _ = child.wait();
                break None;
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => {
                kill_group(&mut child);
                let _ = child.wait();
                return Err(e);
            }
        }
    };
    let stdout = out.join().unwrap_or_default();
    let stderr = err.join().unwrap_or_default();
    Ok(Finished { status, stdout, stderr, seconds: t0.elapsed().as_secs_f64() })
}

#[cfg(unix)]
fn kill_group(child: &mut std::process::Child) {
    let pid = child.id() as libc::pid_t;
    // SAFETY: kill(2) with a negative pid signals that process group; no memory involved.
    unsafe {
        libc::kill(-pid, libc::SIGKILL);
    }
    let _ = child.kill();
}

#[cfg(not(unix))]
fn kill_group(child: &mut std::process::Child) {
    let _ = child.kill();
}

/// `exit status N` or `killed by signal N`.
pub fn describe_status(s: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = s.signal() {
            return format!("killed by signal {sig}");
        }
    }
    match s.code() {
        Some(c) => format!("exit status {c}"),
        None => "abnormal exit".into(),
    }
}

/// The last non-empty lines of a child's stderr (its panic message), at most 400 chars.
pub fn tail(stderr: &[u8]) -> String {
    let text = String::from_utf8_lossy(stderr);
    let lines: Vec<&str> = text.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    let t = lines[lines.len().saturating_sub(3)..].join(" | ");
    if t.is_empty() {
        return "no message".into();
    }
    if t.chars().count() > 400 {
        let s: String = t.chars().rev().take(400).collect::<Vec<_>>().into_iter().rev().collect();
        return format!("…{s}");
    }
    t
}
