//! Work beside the pipeline.
//!
//! [`beside`] runs a job on a helper thread of lowered priority while the caller goes on.
//! A run leaves cores idle: TetGen meshes the background on one core in a child process
//! while the others wait, and every stage has serial parts. The helper runs in those
//! gaps, so on a machine with idle cores a job that needs only what is known already (the
//! post-processing's metrics, the heart's part of the report's pictures) no longer adds
//! its own time to the run; at its lowered priority it takes little from the stages
//! running beside it.
//!
//! When the caller is done first and the helper has not begun the job (it got no core:
//! every core busy), the caller runs the job itself, as it would have without a helper.
//! Only a job the helper has begun is waited for; on a machine whose cores are all busy
//! with other work, that wait can be longer than the job would have taken the caller.
//!
//! Results do not depend on any of it: the job computes the same value wherever and
//! whenever it runs, and nothing else reads what it works on. It must never wait for
//! anything the caller's work holds. Each call has its own helper: a one-thread rayon
//! pool, so the job's parallel loops run on it, one after another, and never wait for
//! the workers the pipeline is using (nor hold one: `--threads 1` keeps its one worker).

use std::sync::Mutex;

/// Nice value of the helper thread (Linux; elsewhere it keeps the default priority).
const HELPER_NICE: i32 = 10;

fn helper() -> Option<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "calcmesh-side".into())
        .start_handler(|_| lower_priority())
        .build()
        .map_err(|e| tracing::debug!("no helper thread ({e}); the side job runs after the main work"))
        .ok()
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

/// `side()` on a helper thread while `main()` runs on this one; both values, when both
/// are done. When `main` ends before the helper has begun `side`, or no helper thread
/// could be made, `side` runs here after `main`. A panic in either is raised here once
/// both have ended.
pub fn beside<A: Send, B>(side: impl FnOnce() -> A + Send, main: impl FnOnce() -> B) -> (A, B) {
    let job = Mutex::new(Some(side));
    let value = Mutex::new(None);
    // whoever takes the job first runs it: the helper, or this thread after `main`
    let run = || {
        let taken = job.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(f) = taken {
            let a = f();
            *value.lock().unwrap_or_else(|e| e.into_inner()) = Some(a);
        }
    };
    let main_then_run = || {
        let b = main();
        run();
        b
    };
    let b = match helper() {
        Some(pool) => pool.in_place_scope(|s| {
            s.spawn(|_| run());
            main_then_run()
        }),
        None => main_then_run(),
    };
    let a = value.into_inner().unwrap_or_else(|e| e.into_inner());
    (a.expect("the side job ran"), b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

    #[test]
    fn both_values_come_back_and_main_runs_on_the_callers_thread() {
        let here = std::thread::current().id();
        let (side, main) = beside(|| std::thread::current().id(), || std::thread::current().id());
        assert_eq!(main, here);
        // the helper may not have begun before main ended: then the job ran here
        let _ = side;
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
        assert!(waited, "the side job did not run beside main");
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
    fn the_side_job_runs_exactly_once_whoever_takes_it() {
        // main returns at once: the helper or the caller takes the job, never both
        for k in 0..200u64 {
            let runs = AtomicUsize::new(0);
            let (v, ()) = beside(
                || {
                    runs.fetch_add(1, Ordering::SeqCst);
                    k * k
                },
                || (),
            );
            assert_eq!((runs.load(Ordering::SeqCst), v), (1, k * k));
        }
    }

    #[test]
    fn a_panic_in_the_side_job_reaches_the_caller() {
        let r = std::panic::catch_unwind(|| beside(|| panic!("side"), || 1));
        assert!(r.is_err());
    }
}
