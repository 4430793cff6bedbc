//! Work beside the pipeline.
//!
//! [`beside`] runs a job on a helper thread of lowered priority while the caller goes on.
//! A run leaves cores idle: TetGen meshes the background on one core in a child process
//! while the others wait, and every stage has serial parts. The helper runs in those
//! gaps, so a job that needs only what is known already (the post-processing's metrics,
//! the heart's part of the report's pictures) no longer adds its own time to the run. At a
//! lowered priority it takes little from the stages running beside it on a busy machine.
//!
//! Results do not depend on it: the job computes the same value whenever it runs, and
//! nothing else reads what it works on. The helper is a one-thread rayon pool, so the
//! job's own parallel loops run on it, one after another, and never wait for the workers
//! the pipeline is using (nor hold one: `--threads 1` keeps its one worker).

use std::sync::OnceLock;

/// Nice value of the helper thread (Linux; elsewhere it keeps the default priority).
const HELPER_NICE: i32 = 10;

fn helper() -> Option<&'static rayon::ThreadPool> {
    static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(|_| "calcmesh-side".into())
            .start_handler(|_| lower_priority())
            .build()
            .map_err(|e| tracing::debug!("no helper thread ({e}); side jobs run in turn"))
            .ok()
    })
    .as_ref()
}

#[cfg(target_os = "linux")]
fn lower_priority() {
    // SAFETY: gettid has no preconditions; setpriority on our own thread id changes only
    // this thread's nice value (per thread on Linux). A failure leaves it as it was.
    unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, HELPER_NICE);
    }
}

#[cfg(not(target_os = "linux"))]
fn lower_priority() {
    let _ = HELPER_NICE;
}

/// `side()` on the helper thread while `main()` runs on this one; both values, when both
/// are done. Without a helper (no thread could be made) `side` runs first, then `main`.
/// A panic in either is raised here once both have ended.
pub fn beside<A: Send, B>(side: impl FnOnce() -> A + Send, main: impl FnOnce() -> B) -> (A, B) {
    let Some(pool) = helper() else {
        let a = side();
        return (a, main());
    };
    let mut a = None;
    let b = pool.in_place_scope(|s| {
        s.spawn(|_| a = Some(side()));
        main()
    });
    (a.expect("the scope waited for the side job"), b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;
    use std::sync::atomic::{AtomicBool, Ordering};

    #[test]
    fn both_values_come_back_and_the_side_job_runs_on_another_thread() {
        let here = std::thread::current().id();
        let (side, main) = beside(|| std::thread::current().id(), || std::thread::current().id());
        assert_eq!(main, here);
        if helper().is_some() {
            assert_ne!(side, here, "the side job ran on the caller's thread");
        }
    }

    #[test]
    fn the_side_job_runs_while_main_waits_for_it() {
        // main finishes only once the side job has started: they run at once
        let started = AtomicBool::new(false);
        let (_, waited) = beside(
            || started.store(true, Ordering::SeqCst),
            || {
                let t = std::time::Instant::now();
                while !started.load(Ordering::SeqCst) && t.elapsed().as_secs() < 30 {
                    std::thread::yield_now();
                }
                started.load(Ordering::SeqCst)
            },
        );
        assert!(waited || helper().is_none(), "the side job did not run beside main");
    }

    #[test]
    fn parallel_loops_in_the_side_job_give_the_same_values_with_one_global_worker() {
        // the side job's rayon loop runs on the helper; a one-worker pool busy in main
        // (which joins nothing of the side job) does not hold it up
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let (s, m) = pool.install(|| {
            beside(|| (0..100_000u64).into_par_iter().map(|x| x * x).sum::<u64>(), || (0..1000u64).sum::<u64>())
        });
        assert_eq!(s, (0..100_000u64).map(|x| x * x).sum::<u64>());
        assert_eq!(m, 499_500);
    }

    #[test]
    fn a_panic_in_the_side_job_reaches_the_caller() {
        let r = std::panic::catch_unwind(|| beside(|| panic!("side"), || 1));
        assert!(r.is_err());
    }
}
