//! Running the `calcmesh` binary from the integration tests (each test file uses some of
//! these, hence the `dead_code` allowance: every file is its own crate).
#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

/// Runs the binary built for the tests with `args`.
pub fn calcmesh(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_calcmesh")).args(args).output().expect("run calcmesh")
}

/// [`calcmesh`], asserting success (the message holds its stdout and stderr).
pub fn calcmesh_ok(args: &[&str]) {
    let o = calcmesh(args);
    assert!(o.status.success(), "{}", text(&o));
}

/// stdout then stderr.
pub fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// A path as an argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
