//! SIGINT, SIGTERM and SIGHUP: the temporary files of the writes in progress are removed
//! before the process exits, so an interrupted run leaves no `.NAME.tmp-PID` behind
//! (what SIGKILL leaves is removed by the next run into the same folder).
//!
//! The signals are blocked in every thread (the mask is set before any other thread
//! starts, and threads inherit it) and taken by one thread that waits for them with
//! `sigwait`: no code runs in a signal handler.

/// The signals handled.
const SIGNALS: [libc::c_int; 3] = [libc::SIGINT, libc::SIGTERM, libc::SIGHUP];

fn signal_set() -> libc::sigset_t {
    // SAFETY: sigemptyset/sigaddset initialise and fill a local set.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in SIGNALS {
            libc::sigaddset(&mut set, s);
        }
        set
    }
}

/// Blocks the signals and starts the thread that handles them. Call first in `main`,
/// before any other thread exists.
pub fn install() {
    let set = signal_set();
    // SAFETY: changes this thread's signal mask; threads started later inherit it.
    let r = unsafe { libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
    if r != 0 {
        return; // signals keep their default action: no cleanup, but nothing breaks
    }
    let spawned = std::thread::Builder::new().name("signals".into()).spawn(move || loop {
        let mut sig: libc::c_int = 0;
        // SAFETY: waits for one of the blocked signals of `set`.
        if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
            continue;
        }
        let removed = calcmesh_io::atomic::remove_live_temps();
        let name = match sig {
            libc::SIGINT => "SIGINT",
            libc::SIGTERM => "SIGTERM",
            _ => "SIGHUP",
        };
        // (not through the progress bars' lock: the interrupted thread may hold it)
        eprintln!(
            "\ncalcmesh: interrupted ({name}){}; files already written are complete",
            if removed > 0 { format!(", {removed} temporary file(s) removed") } else { String::new() }
        );
        std::process::exit(128 + sig);
    });
    if spawned.is_err() {
        // no handler thread: give the signals their default action back
        // SAFETY: as above.
        unsafe { libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut()) };
    }
}
