//! `calcmesh batch` end to end: phantom cases in folders, one broken; a failed case is a
//! row while the others succeed; a rerun skips the unchanged cases and writes the same
//! cohort.csv; a case past its time limit is a timeout row.

use std::path::Path;

mod common;
use common::{calcmesh, calcmesh_ok, s, text};

fn phantoms(dir: &Path, seeds: &[u64]) {
    for seed in seeds {
        let p = dir.join(format!("p{seed}"));
        calcmesh_ok(&["phantom", "-q", "--out", s(&p), "--seed", &seed.to_string(), "--size", "96"]);
    }
}

fn rows(out: &Path) -> Vec<Vec<String>> {
    let t = std::fs::read_to_string(out.join("cohort.csv")).unwrap();
    t.lines().skip(1).map(|l| l.split(',').map(str::to_string).collect()).collect()
}

#[test]
fn a_broken_case_is_a_failed_row_and_a_rerun_skips_the_others() {
    let d = tempfile::tempdir().unwrap();
    let cases = d.path().join("cases");
    phantoms(&cases, &[1, 2]);
    let bad = cases.join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::copy(cases.join("p1/image.nii.gz"), bad.join("image.nii.gz")).unwrap();
    std::fs::write(bad.join("heart.inp"), "*NODE\n1, 0, 0, 0\n").unwrap();
    let out = d.path().join("out");
    let o = calcmesh(&["batch", "--cases", s(&cases), "--out", s(&out), "--jobs", "2"]);
    assert_eq!(o.status.code(), Some(2), "a failed case: exit 2\n{}", text(&o));
    let r = rows(&out);
    let names: Vec<&str> = r.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(names, ["bad", "p1", "p2"], "one row per case, in folder order");
    assert_eq!((r[0][1].as_str(), r[0][2].as_str()), ("failed", "read_inputs"), "{:?}", r[0]);
    assert!(r[0][3].contains("heart"), "the reason names the heart mesh: {:?}", r[0]);
    for row in &r[1..] {
        assert_eq!(row[1], "success", "{row:?}");
        assert!(row[4].parse::<f64>().unwrap() > 0.5, "a Dice: {row:?}");
        assert!(out.join(&row[14]).is_file(), "the link to the report");
    }
    let html = std::fs::read_to_string(out.join("cohort.html")).unwrap();
    assert!(html.contains("2 of 3 cases succeeded") && html.contains("href=\"p1/report.html\""));
    let first = std::fs::read_to_string(out.join("cohort.csv")).unwrap();
    let report = std::fs::metadata(out.join("p1/report.json")).unwrap().modified().unwrap();
    let o = calcmesh(&["batch", "--cases", s(&cases), "--out", s(&out), "--jobs", "2"]);
    assert!(text(&o).contains("(2 skipped as unchanged)"), "{}", text(&o));
    let rerun = std::fs::read_to_string(out.join("cohort.csv")).unwrap();
    let strip = |t: &str| t.lines().filter(|l| !l.starts_with("bad,")).map(str::to_string).collect::<Vec<_>>();
    assert_eq!(strip(&rerun), strip(&first), "the skipped cases keep their rows");
    assert_eq!(std::fs::metadata(out.join("p1/report.json")).unwrap().modified().unwrap(), report, "p1 did not rerun");
}

#[test]
fn a_case_past_its_time_limit_is_a_timeout_row() {
    let d = tempfile::tempdir().unwrap();
    let cases = d.path().join("cases");
    phantoms(&cases, &[3]);
    let csv = d.path().join("cohort.csv");
    std::fs::write(&csv, "case,image,heart\nslow,cases/p3/image.nii.gz,cases/p3/heart.inp\n").unwrap();
    let out = d.path().join("out");
    let o = calcmesh(&["batch", "-q", "--csv", s(&csv), "--out", s(&out), "--timeout", "0.2"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let r = rows(&out);
    assert_eq!(r[0][1], "timeout", "{:?}", r[0]);
    assert!(r[0][3].contains("0.2 s time limit"), "{:?}", r[0]);
}
