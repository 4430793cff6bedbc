//! A call that runs past its time limit returns TimedOut promptly and leaves no child process
//! behind. (Its own test binary: no other test forks children here, so "no child left" is
//! checked with waitpid(-1).)

mod common;

use std::time::{Duration, Instant};

use calcmesh_tetgen::{tetrahedralize, Options, TetgenError};
use common::*;

fn no_children_left() -> bool {
    let mut status = 0;
    // SAFETY: waitpid with WNOHANG on any child only queries.
    let r = unsafe { libc::waitpid(-1, &mut status, libc::WNOHANG) };
    r == -1 && std::io::Error::last_os_error().raw_os_error() == Some(libc::ECHILD)
}

#[test]
fn a_call_past_its_time_limit_times_out_and_the_child_is_reaped() {
    let mut s = icosphere(3, 2.0, [0.0; 3]);
    s.append(&icosphere(5, 1.0, [0.0; 3]));
    let plc = calcmesh_tetgen::Plc { holes: vec![[0.0; 3]], ..s.plc() };
    let opts = Options::new("pYq1.2a0.0005").with_timeout(Duration::from_millis(1));
    let t = Instant::now();
    let err = tetrahedralize(&plc, &opts).unwrap_err();
    let took = t.elapsed();
    assert_eq!(err, TetgenError::TimedOut { seconds: 0.001 });
    assert!(took < Duration::from_secs(2), "returned after {took:?}");
    assert!(no_children_left(), "the TetGen child was not reaped");
    eprintln!("timed out after {:.1} ms: {err}", took.as_secs_f64() * 1e3);

    // A later call works normally.
    let out = tetrahedralize(&grid_cube(0.0, 1.0, 1).plc(), &Options::new("pq")).unwrap();
    assert!(!out.tets.is_empty());
    assert!(no_children_left());
}
