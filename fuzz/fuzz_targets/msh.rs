//! `cargo fuzz run msh`: the msh reader on arbitrary bytes must return Ok or an error,
//! never panic, and never allocate beyond its 64 MiB budget (libFuzzer's `-rss_limit_mb`
//! and `-malloc_limit_mb`, set in fuzz/README.md, turn an allocation above it into a
//! crash).
#![no_main]

use calcmesh_io::limits::Limits;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // detached data files and *INCLUDEs are looked up beside this (absent) path
    let path = std::path::Path::new("/nonexistent/fuzz.msh");
    let _ = calcmesh_io::mesh_io::mesh_from_bytes(path, data, &Limits::with_max_bytes(64 << 20));
});
