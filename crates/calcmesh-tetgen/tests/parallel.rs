//! Calls from several rayon threads at once: every call succeeds with the same mesh as a
//! call made alone (TetGen's global state lives in each call's own process).

mod common;

use calcmesh_tetgen::{tetrahedralize, Options, Plc};
use common::*;
use rayon::prelude::*;

#[test]
fn concurrent_calls_from_rayon_threads_all_succeed() {
    let mut s = grid_cube(0.0, 4.0, 4);
    s.append(&grid_cube(1.5, 2.5, 4));
    let hole = Plc { holes: vec![[2.0; 3]], ..s.plc() };
    let cube = grid_cube(0.0, 1.0, 3).plc();
    // Different inputs and switches, so that shared global state would show as a wrong mesh.
    let jobs: Vec<(&Plc, &str)> =
        (0..16).map(|i| if i % 2 == 0 { (&hole, "pYq") } else { (&cube, "pq1.3a0.002") }).collect();
    let alone: Vec<_> = [(&hole, "pYq"), (&cube, "pq1.3a0.002")]
        .iter()
        .map(|(p, s)| tetrahedralize(p, &Options::new(*s)).unwrap())
        .collect();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(8).build().unwrap();
    let results: Vec<_> = pool.install(|| jobs.par_iter().map(|(p, s)| tetrahedralize(p, &Options::new(*s))).collect());
    for (i, r) in results.into_iter().enumerate() {
        let out = r.unwrap_or_else(|e| panic!("job {i}: {e}"));
        assert_eq!(out, alone[i % 2], "job {i} differs from the call made alone");
    }
}
