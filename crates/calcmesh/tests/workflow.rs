//! The Snakemake workflow (`workflow/Snakefile`) on 3 phantom cases with `--cores 2`
//! writes the same cohort.csv rows as `calcmesh batch` on the same cases (all columns but
//! the timings and the peak memory).
//!
//! Skipped (with a message) when `snakemake` is not installed, unless
//! `CALCMESH_REQUIRE_SNAKEMAKE=1` (set by `.ci/run`, which installs it from PyPI).

use std::path::Path;
use std::process::Command;

mod common;
use common::{calcmesh_ok, s};

/// The rows of `cohort.csv` without the columns that are measured (run_seconds,
/// wall_seconds, peak_memory_mib).
fn rows(out: &Path) -> Vec<String> {
    let t = std::fs::read_to_string(out.join("cohort.csv")).unwrap();
    let header: Vec<&str> = t.lines().next().unwrap().split(',').collect();
    let measured = ["run_seconds", "wall_seconds", "peak_memory_mib"];
    t.lines()
        .map(|l| {
            let cells = l.split(',').zip(&header).filter(|(_, h)| !measured.contains(h)).map(|(c, _)| c);
            cells.collect::<Vec<_>>().join(",")
        })
        .collect()
}

#[test]
fn the_snakemake_workflow_gives_the_rows_of_batch() {
    if Command::new("snakemake").arg("--version").output().is_err() {
        assert!(
            std::env::var("CALCMESH_REQUIRE_SNAKEMAKE").as_deref() != Ok("1"),
            "snakemake is required but not installed"
        );
        eprintln!("skipped: snakemake is not installed");
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let cases = d.path().join("cases");
    for seed in [1, 2, 3] {
        let p = cases.join(format!("p{seed}"));
        calcmesh_ok(&["phantom", "-q", "--out", s(&p), "--seed", &seed.to_string(), "--size", "96"]);
    }
    let snakefile = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../workflow/Snakefile");
    let exe = env!("CARGO_BIN_EXE_calcmesh");
    let o = Command::new("snakemake")
        .args(["-s", s(&snakefile), "--cores", "2", "--config"])
        .args([format!("cases={}", s(&cases)), format!("out={}", s(&d.path().join("smk"))), format!("calcmesh={exe}")])
        .current_dir(d.path())
        .output()
        .unwrap();
    let log = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "snakemake failed:\n{log}");
    calcmesh_ok(&["batch", "-q", "--cases", s(&cases), "--out", s(&d.path().join("batch")), "--jobs", "2"]);
    let (smk, batch) = (rows(&d.path().join("smk")), rows(&d.path().join("batch")));
    assert_eq!(smk.len(), 4, "a header and 3 rows: {smk:?}");
    assert!(smk[1..].iter().all(|r| r.split(',').nth(1) == Some("success")), "{smk:?}");
    assert_eq!(smk, batch);
}
