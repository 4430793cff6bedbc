//! Runs a job in a forked child process with a time limit.
//!
//! The child gets two pipes: its stdout and stderr go to one (TetGen's messages, assertion
//! failures), and the job writes its result frame to the other. The parent reads both with
//! `poll`, so neither can fill up and block the child; it stops when the frame is complete,
//! when the child exits, or at the deadline, when it kills the child (SIGKILL). The child is
//! always reaped before returning (also when the caller's thread unwinds: see `Child`).
//!
//! Other threads may fork at the same time (parallel calls), and a child forked elsewhere can
//! inherit copies of our pipe ends. The parent therefore never waits for end-of-file alone: it
//! knows the frame's length from its header and watches its own child with `waitpid`. On
//! Linux the child also closes every inherited descriptor it does not own (`close_range`).

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::time::{Duration, Instant};

use crate::ffi::{self, Sink};

/// How the child ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum End {
    /// Exited with this status.
    Exited(i32),
    /// Killed by this signal (not by us).
    Signaled(i32),
    /// We killed it at the deadline.
    TimedOut,
    /// Its status could not be collected (e.g. SIGCHLD is ignored in this process).
    Unknown,
}

/// Result of one child run.
pub(crate) struct ChildRun {
    /// The complete frame, if the child wrote one.
    pub frame: Option<Vec<u8>>,
    /// What the child printed (stdout and stderr), at most the last `LOG_KEEP` bytes.
    pub log: Vec<u8>,
    pub end: End,
}

/// Exit status of a child whose frame could not be written (or whose job panicked).
pub(crate) const EXIT_WRITE_FAILED: i32 = 71;
/// Exit status of a child that could not set up its descriptors.
pub(crate) const EXIT_SETUP_FAILED: i32 = 72;

const LOG_KEEP: usize = 1 << 20;

struct FdSink(RawFd);

impl Sink for FdSink {
    fn put(&mut self, mut bytes: &[u8]) -> bool {
        while !bytes.is_empty() {
            // SAFETY: writing from a valid slice to a descriptor we own.
            let n = unsafe { libc::write(self.0, bytes.as_ptr().cast(), bytes.len()) };
            if n < 0 {
                if io::Error::last_os_error().kind() == io::ErrorKind::Interrupted {
                    continue;
                }
                return false;
            }
            bytes = &bytes[n as usize..];
        }
        true
    }
}

fn cvt(r: libc::c_int) -> io::Result<libc::c_int> {
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(r)
    }
}

fn pipe() -> io::Result<(OwnedFd, OwnedFd)> {
    let mut fds = [0 as libc::c_int; 2];
    #[cfg(any(target_os = "linux", target_os = "android", target_os = "freebsd", target_os = "netbsd"))]
    // SAFETY: fds has room for two descriptors.
    cvt(unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) })?;
    #[cfg(not(any(target_os = "linux", target_os = "android", target_os = "freebsd", target_os = "netbsd")))]
    {
        // SAFETY: as above; then mark both ends close-on-exec.
        cvt(unsafe { libc::pipe(fds.as_mut_ptr()) })?;
        for fd in fds {
            // SAFETY: fd was just created.
            unsafe { libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC) };
        }
    }
    // SAFETY: both descriptors were just created and are owned by nobody else.
    Ok(unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) })
}

fn set_nonblocking(fd: RawFd) -> io::Result<()> {
    // SAFETY: fcntl on a valid descriptor.
    let flags = cvt(unsafe { libc::fcntl(fd, libc::F_GETFL) })?;
    // SAFETY: as above.
    cvt(unsafe { libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) })?;
    Ok(())
}

/// Reads what is available from a non-blocking descriptor. Returns true at end of file.
fn read_available(fd: RawFd, buf: &mut Vec<u8>, keep_tail: Option<usize>) -> bool {
    let mut chunk = [0u8; 65536];
    loop {
        // SAFETY: reading into a valid local buffer.
        let n = unsafe { libc::read(fd, chunk.as_mut_ptr().cast(), chunk.len()) };
        if n == 0 {
            return true;
        }
        if n < 0 {
            let e = io::Error::last_os_error();
            match e.kind() {
                io::ErrorKind::Interrupted => continue,
                io::ErrorKind::WouldBlock => return false,
                _ => return true,
            }
        }
        buf.extend_from_slice(&chunk[..n as usize]);
        if let Some(keep) = keep_tail {
            if buf.len() > 2 * keep {
                buf.drain(..buf.len() - keep);
            }
        }
    }
}

fn decode(status: libc::c_int) -> End {
    if libc::WIFEXITED(status) {
        End::Exited(libc::WEXITSTATUS(status))
    } else if libc::WIFSIGNALED(status) {
        End::Signaled(libc::WTERMSIG(status))
    } else {
        End::Unknown
    }
}

/// A forked child that is killed and reaped if dropped before `wait`.
struct Child {
    pid: libc::pid_t,
    reaped: bool,
}

impl Child {
    /// Non-blocking status check.
    fn try_wait(&mut self) -> Option<End> {
        let mut status = 0;
        loop {
            // SAFETY: waitpid on our own child.
            let r = unsafe { libc::waitpid(self.pid, &mut status, libc::WNOHANG) };
            if r == 0 {
                return None;
            }
            if r < 0 && io::Error::last_os_error().kind() == io::ErrorKind::Interrupted {
                continue;
            }
            self.reaped = true;
            return Some(if r < 0 { End::Unknown } else { decode(status) });
        }
    }

    /// Blocking wait.
    fn wait(&mut self) -> End {
        let mut status = 0;
        loop {
            // SAFETY: waitpid on our own child.
            let r = unsafe { libc::waitpid(self.pid, &mut status, 0) };
            if r < 0 && io::Error::last_os_error().kind() == io::ErrorKind::Interrupted {
                continue;
            }
            self.reaped = true;
            return if r < 0 { End::Unknown } else { decode(status) };
        }
    }

    fn kill(&mut self) {
        // SAFETY: the pid is our unreaped child, so it cannot have been recycled.
        unsafe { libc::kill(self.pid, libc::SIGKILL) };
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        if !self.reaped {
            self.kill();
            self.wait();
        }
    }
}

/// In the child: wire the descriptors, run the job, exit without running any destructor.
fn child_main(parent: libc::pid_t, res_w: RawFd, log_w: RawFd, job: &dyn Fn(&mut dyn Sink) -> bool) -> ! {
    // SAFETY: plain descriptor and signal calls on this process; `_exit` never returns.
    unsafe {
        // The parent may block signals for a handler thread (the CLI does): the child
        // takes them by default, and dies with its parent (an interrupted run leaves no
        // TetGen running).
        let mut none: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut none);
        libc::pthread_sigmask(libc::SIG_SETMASK, &none, std::ptr::null_mut());
        #[cfg(target_os = "linux")]
        {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            if libc::getppid() != parent {
                libc::_exit(EXIT_SETUP_FAILED);
            }
        }
        // Move both ends above 2 first, so that dup2 onto 1, 2, 3 cannot clobber them.
        let r = libc::fcntl(res_w, libc::F_DUPFD, 10);
        let l = libc::fcntl(log_w, libc::F_DUPFD, 10);
        if r < 0 || l < 0 || libc::dup2(l, 1) < 0 || libc::dup2(l, 2) < 0 || libc::dup2(r, 3) < 0 {
            libc::_exit(EXIT_SETUP_FAILED);
        }
        // Close everything else we inherited (other children's pipes above all). Best effort.
        #[cfg(target_os = "linux")]
        libc::syscall(libc::SYS_close_range, 4u32, u32::MAX, 0u32);
    }
    ffi::line_buffer_stdout();
    let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(&mut FdSink(3)))).unwrap_or(false);
    ffi::flush_stdio();
    // SAFETY: terminates the child immediately (no atexit handlers, no Rust destructors).
    unsafe { libc::_exit(if ok { 0 } else { EXIT_WRITE_FAILED }) }
}

/// Forks, runs `job` in the child (it writes one frame to its sink) and collects the result.
///
/// `timeout: None` waits indefinitely. Errors are failures to create pipes or to fork.
pub(crate) fn run_in_child(timeout: Option<Duration>, job: &dyn Fn(&mut dyn Sink) -> bool) -> io::Result<ChildRun> {
    let start = Instant::now();
    let deadline = timeout.and_then(|t| start.checked_add(t));
    let (res_r, res_w) = pipe()?;
    let (log_r, log_w) = pipe()?;
    // SAFETY: getpid has no preconditions.
    let parent = unsafe { libc::getpid() };
    // SAFETY: fork has no preconditions. The child only runs `child_main`, which calls
    // descriptor and signal functions, the job (TetGen + writes) and `_exit`; see the
    // crate docs on fork in multi-threaded processes.
    let pid = unsafe { libc::fork() };
    if pid < 0 {
        return Err(io::Error::last_os_error());
    }
    if pid == 0 {
        child_main(parent, res_w.as_raw_fd(), log_w.as_raw_fd(), job);
    }
    let mut child = Child { pid, reaped: false };
    drop(res_w);
    drop(log_w);
    set_nonblocking(res_r.as_raw_fd())?;
    set_nonblocking(log_r.as_raw_fd())?;

    let mut frame = Vec::new();
    let mut log = Vec::new();
    let (mut res_eof, mut log_eof) = (false, false);
    let mut end: Option<End> = None;
    let complete = |frame: &Vec<u8>| ffi::frame_len(frame).is_some_and(|n| frame.len() >= n);
    loop {
        if complete(&frame) || res_eof || end.is_some() {
            break;
        }
        let wait = match deadline {
            Some(d) => {
                let now = Instant::now();
                if now >= d {
                    child.kill();
                    child.wait();
                    end = Some(End::TimedOut);
                    break;
                }
                (d - now).as_micros().div_ceil(1000).min(100) as libc::c_int
            }
            None => 100,
        };
        let mut fds = [
            libc::pollfd { fd: if res_eof { -1 } else { res_r.as_raw_fd() }, events: libc::POLLIN, revents: 0 },
            libc::pollfd { fd: if log_eof { -1 } else { log_r.as_raw_fd() }, events: libc::POLLIN, revents: 0 },
        ];
        // SAFETY: fds is a valid array of two pollfd.
        let r = unsafe { libc::poll(fds.as_mut_ptr(), 2, wait) };
        if r < 0 && io::Error::last_os_error().kind() != io::ErrorKind::Interrupted {
            return Err(io::Error::last_os_error());
        }
        if fds[0].revents != 0 {
            res_eof = read_available(res_r.as_raw_fd(), &mut frame, None);
            if let Some(n) = ffi::frame_len(&frame) {
                frame.reserve(n.saturating_sub(frame.len()).min(1 << 32));
            }
        }
        if fds[1].revents != 0 {
            log_eof = read_available(log_r.as_raw_fd(), &mut log, Some(LOG_KEEP));
        }
        if !frame.is_empty() && frame.len() >= 16 && ffi::frame_len(&frame).is_none() {
            break; // garbled: not a frame header
        }
        if let Some(e) = child.try_wait() {
            // Everything the child wrote is now in the pipes: collect it.
            read_available(res_r.as_raw_fd(), &mut frame, None);
            end = Some(e);
        }
    }
    let end = match end {
        Some(e) => e,
        None => {
            // The frame is complete or the result pipe closed: the child is exiting.
            // A garbled frame leaves a live child: kill it.
            if !complete(&frame) && !res_eof {
                child.kill();
            }
            child.wait()
        }
    };
    if !log_eof {
        read_available(log_r.as_raw_fd(), &mut log, Some(LOG_KEEP));
    }
    if log.len() > LOG_KEEP {
        log.drain(..log.len() - LOG_KEEP);
    }
    let frame = match ffi::frame_len(&frame) {
        Some(n) if frame.len() >= n && end != End::TimedOut => {
            frame.truncate(n);
            Some(frame)
        }
        _ => None,
    };
    Ok(ChildRun { frame, log, end })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes to a raw descriptor (the test harness captures `println!` per thread, which a
    /// forked child would keep to itself).
    fn raw_print(fd: RawFd, s: &str) {
        FdSink(fd).put(s.as_bytes());
    }

    fn frame_job(sink: &mut dyn Sink) -> bool {
        // A minimal valid error frame: code 7, message "x".
        let magic = u64::from_le_bytes(*b"TETGEN15");
        [magic, 24 + 8 + 1, 7, 1].iter().all(|v| sink.put(&v.to_ne_bytes())) && sink.put(b"x")
    }

    #[test]
    fn child_frame_and_output_are_collected() {
        let run = run_in_child(Some(Duration::from_secs(20)), &|sink| {
            raw_print(1, "hello from the child\n");
            frame_job(sink)
        })
        .unwrap();
        assert_eq!(run.end, End::Exited(0));
        assert_eq!(run.frame.as_ref().map(|f| f.len()), Some(33));
        assert!(String::from_utf8_lossy(&run.log).contains("hello from the child"));
    }

    #[test]
    fn abort_is_reported_as_signal() {
        let run = run_in_child(Some(Duration::from_secs(20)), &|_| {
            raw_print(2, "about to abort\n");
            std::process::abort()
        })
        .unwrap();
        assert_eq!(run.end, End::Signaled(libc::SIGABRT));
        assert!(run.frame.is_none());
        assert!(String::from_utf8_lossy(&run.log).contains("about to abort"));
    }

    #[test]
    fn exit_and_partial_frame_are_not_results() {
        let run = run_in_child(Some(Duration::from_secs(20)), &|sink| {
            let mut full = Vec::new();
            frame_job(&mut full);
            sink.put(&full[..20]);
            // SAFETY: terminates the child.
            unsafe { libc::_exit(3) }
        })
        .unwrap();
        assert_eq!(run.end, End::Exited(3));
        assert!(run.frame.is_none());
    }

    #[test]
    fn a_hanging_child_is_killed_at_the_deadline() {
        let t = Instant::now();
        let run = run_in_child(Some(Duration::from_millis(200)), &|_| loop {
            std::thread::sleep(Duration::from_secs(1));
        })
        .unwrap();
        assert_eq!(run.end, End::TimedOut);
        assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    }

    #[test]
    fn a_large_frame_passes_the_pipe() {
        // 8 MB: far beyond the pipe buffer, so parent and child must interleave.
        let run = run_in_child(Some(Duration::from_secs(30)), &|sink| {
            let magic = u64::from_le_bytes(*b"TETGEN15");
            let n = 8usize << 20;
            [magic, (24 + 8 + n) as u64, 9, n as u64].iter().all(|v| sink.put(&v.to_ne_bytes()))
                && sink.put(&vec![b'a'; n])
        })
        .unwrap();
        assert_eq!(run.end, End::Exited(0));
        assert_eq!(run.frame.map(|f| f.len()), Some(24 + 8 + (8 << 20)));
    }
}
