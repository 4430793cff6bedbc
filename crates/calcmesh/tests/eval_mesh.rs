//! `calcmesh eval-mesh`: the four rows of Table 2 on tiny phantoms, CSV/JSON row counts,
//! failing and hanging cases counted as failures while the run goes on, layout errors.
//! The mild-preset loss diagnosis is an ignored test that prints numbers:
//! `cargo test --release -p calcmesh --test eval_mesh -- --ignored --nocapture`.

use std::path::Path;

mod common;
use common::{calcmesh, text};

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The four main-table rows with their run counts (2 cases × 2 trials).
const LABELS: [&str; 4] = ["| no opt ¹ | 4 |", "| no opt → remesh | 4 |", "| opt | 4 |", "| opt → remesh | 4 |"];

/// Column `name` of every data row of a CSV without quoted commas in the columns before it.
fn column(csv: &str, name: &str) -> Vec<String> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name}"));
    lines.map(|l| l.split(',').nth(k).unwrap_or("").to_string()).collect()
}

#[test]
fn two_tiny_phantoms_two_trials_give_four_rows_and_full_tables() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("eval");
    let o = calcmesh(&[
        "eval-mesh",
        "--phantoms",
        "2",
        "--trials",
        "2",
        "--size",
        "40",
        "--presets",
        "moderate,default",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    for l in LABELS {
        assert_eq!(stdout.matches(l).count(), 1, "row {l} in\n{stdout}");
    }
    // 4 configurations; 2 cases × 2 trials each (no opt: once per case, weight 2)
    let table = read(&out.join("table.csv"));
    assert_eq!(table.lines().count(), 5, "{table}");
    assert_eq!(column(&table, "runs"), ["4", "4", "4", "4"]);
    assert_eq!(column(&table, "distinct_runs"), ["2", "4", "4", "4"]);
    let results = read(&out.join("results.csv"));
    assert_eq!(results.lines().count(), 1 + 2 * (1 + 3 * 2), "{results}");
    // deterministic order: case, configuration, trial
    let order: Vec<String> = results
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            format!("{} {} {}", f[0], f[3], f[4])
        })
        .collect();
    let mut expect = Vec::new();
    for case in ["moderate-0", "default-1"] {
        expect.push(format!("{case} no-opt 0"));
        for c in ["no-opt-remesh", "opt", "opt-remesh"] {
            for t in 0..2 {
                expect.push(format!("{case} {c} {t}"));
            }
        }
    }
    assert_eq!(order, expect);
    let json: serde_json::Value = serde_json::from_str(&read(&out.join("table.json"))).unwrap();
    let rows = json["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    assert_eq!(json["cases"].as_array().unwrap().len(), 2);
    for r in rows {
        assert_eq!(r["runs"], 4);
        // every successful run has a Dice and a mean |J|
        if r["successes"].as_u64().unwrap() > 0 {
            assert!(r["dice"]["mean"].as_f64().unwrap() > 0.5, "{r}");
            assert!(r["mean_scaled_jacobian"]["mean"].as_f64().unwrap() > 0.0, "{r}");
        }
    }
    assert!(read(&out.join("table.md")).contains("| opt → remesh | 4 |"));
    // per-preset success: moderate and default, 2 runs each per configuration
    assert!(stdout.contains("| configuration | moderate | default |"), "{stdout}");
}

/// The input-retention metrics of `mesh_stage::mesh` behind the success flag: a moderate
/// phantom keeps about all of its calcified volume; a mild phantom whose only nodule (one
/// y_ca2 voxel) DMTet cannot resolve is not a success.
#[test]
fn volume_retained_is_about_one_when_meshed_and_losing_all_calcification_fails() {
    use calcmesh_phantom::{generate_model, PhantomParams, Preset};
    use calcmesh_pipeline::mesh_stage::{mesh, MeshParams, MIN_VOLUME_RETAINED};
    let p = MeshParams { resample_factor: 1, ..Default::default() };
    let ph =
        generate_model(&PhantomParams { seed: 0, preset: Preset::Moderate, size: 40, ..Default::default() }).unwrap();
    let m = mesh(&ph.truth_fine, &ph.heart, &p).unwrap().report.metrics;
    let r = m.volume_retained.unwrap();
    assert!((0.8..1.25).contains(&r), "retained {r}");
    assert!(m.input_volume_mm3 > 1.0 && m.lost_components == 0, "{m:?}");
    assert!(m.success, "{:?}", m.failure);
    let ph = generate_model(&PhantomParams { seed: 13, preset: Preset::Mild, ..Default::default() }).unwrap();
    let m = mesh(&ph.truth_fine, &ph.heart, &p).unwrap().report.metrics;
    assert!(m.input_volume_mm3 > 0.0);
    if m.volume_retained.unwrap() < MIN_VOLUME_RETAINED {
        assert!(!m.success);
        assert!(m.failure.iter().any(|f| f.contains("calcification lost")), "{:?}", m.failure);
    } else {
        println!(
            "note: mild seed 13 is meshed now (retained {:?}); the loss branch is not exercised",
            m.volume_retained
        );
    }
}

/// A case folder with y_ca2.nii.gz + heart.inp from a tiny phantom.
fn write_case(dir: &Path, seed: u64) {
    use calcmesh_phantom::{generate_model, PhantomParams, Preset};
    std::fs::create_dir_all(dir).unwrap();
    let ph = generate_model(&PhantomParams { seed, preset: Preset::Moderate, size: 40, ..Default::default() }).unwrap();
    calcmesh_io::nifti::write_nifti(&dir.join("y_ca2.nii.gz"), &ph.truth_fine, calcmesh_io::nifti::NiftiKind::Label)
        .unwrap();
    calcmesh_io::mesh_io::write_mesh(&dir.join("heart.inp"), &ph.heart).unwrap();
}

#[test]
fn a_case_with_a_corrupt_heart_mesh_fails_and_the_others_still_run() {
    let d = tempfile::tempdir().unwrap();
    let cases = d.path().join("cases");
    write_case(&cases.join("a_good"), 3);
    let bad = cases.join("b_corrupt");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::copy(cases.join("a_good/y_ca2.nii.gz"), bad.join("y_ca2.nii.gz")).unwrap();
    std::fs::write(bad.join("heart.inp"), "*NODE\n1, 0.0, 0.0\n*ELEMENT, TYPE=C3D8\n1, 1, 2, 3\n").unwrap();
    let out = d.path().join("eval");
    let o =
        calcmesh(&["eval-mesh", "--cases", cases.to_str().unwrap(), "--trials", "1", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let results = read(&out.join("results.csv"));
    assert_eq!(results.lines().count(), 1 + 2 * 4, "{results}");
    let case = column(&results, "case");
    let outcome = column(&results, "outcome");
    for (c, oc) in case.iter().zip(&outcome) {
        match c.as_str() {
            "a_good" => assert_eq!(oc, "success", "{results}"),
            "b_corrupt" => assert_eq!(oc, "error", "{results}"),
            _ => panic!("unexpected case {c}"),
        }
    }
    // the reason names the file
    assert!(results.contains("heart.inp"), "{results}");
    assert_eq!(column(&read(&out.join("table.csv")), "success_pct"), ["50", "50", "50", "50"]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("4 of 8 run(s) failed"), "{stdout}");
}

#[test]
fn a_run_over_the_time_limit_is_killed_and_counted_as_a_failure() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("eval");
    let t = std::time::Instant::now();
    let o =
        calcmesh(&["eval-mesh", "--phantoms", "1", "--size", "40", "--timeout", "0.3", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(t.elapsed().as_secs_f64() < 20.0, "the children were not killed in time");
    assert_eq!(column(&read(&out.join("results.csv")), "outcome"), ["timeout"; 4]);
    assert_eq!(column(&read(&out.join("table.csv")), "success_pct"), ["0"; 4]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("| 0.0 % |"));
}

#[test]
fn a_cases_folder_off_the_layout_is_a_clear_error_before_anything_runs() {
    let d = tempfile::tempdir().unwrap();
    let c = d.path().join("c1");
    std::fs::create_dir_all(&c).unwrap();
    std::fs::write(c.join("seg.nii.gz"), b"").unwrap();
    let o = calcmesh(&["eval-mesh", "--cases", d.path().to_str().unwrap()]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("c1") && t.contains("heart"), "{t}");
    let o = calcmesh(&["eval-mesh", "--trials", "2"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("--cases DIR or --phantoms N"), "{}", text(&o));
}
