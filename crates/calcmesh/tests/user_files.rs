//! A user's files are never destroyed, and bad parameters are refused before any work
//! (issue 20, items 1–4, 7 and 8). Every case compares the inputs' hashes before and
//! after the command.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

mod common;
use common::{calcmesh, s, text};

/// A 48³ phantom and one `run` on it, written once per test binary.
struct Fixture {
    phantom: PathBuf,
    run: PathBuf,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("calcmesh-user-files-fixture");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let phantom = dir.join("phantom");
        let o = calcmesh(&["phantom", "-q", "--out", s(&phantom), "--size", "48", "--seed", "2"]);
        assert!(o.status.success(), "{}", text(&o));
        let run = dir.join("run");
        let o = calcmesh(&[
            "run",
            "-q",
            "--image",
            s(&phantom.join("image.nii.gz")),
            "--heart",
            s(&phantom.join("heart.inp")),
            "--out",
            s(&run),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        Fixture { phantom, run }
    })
}

/// FNV-1a of every file in `dir` (not descending), by name.
fn hashes(dir: &Path) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() || e.file_type().unwrap().is_symlink() {
            let bytes = std::fs::read(e.path()).unwrap_or_default();
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for b in bytes {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
            out.insert(e.file_name().to_string_lossy().into_owned(), h);
        }
    }
    out
}

/// A copy of the fixture's run folder: the outputs of an earlier run, which a user now
/// gives as inputs.
fn earlier_run(into: &Path) -> PathBuf {
    let d = into.join("D");
    std::fs::create_dir_all(&d).unwrap();
    for e in std::fs::read_dir(&fixture().run).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
    }
    d
}

/// Exit 1 with an error naming `needle`, no panic.
fn assert_refused(o: &Output, needle: &str) {
    let t = text(o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains(needle), "the error names {needle:?}: {t}");
    assert!(!t.contains("panicked"), "{t}");
    assert_eq!(t.matches("error:").count(), 1, "the error is printed once: {t}");
}

#[test]
fn mesh_and_run_refuse_an_output_folder_holding_their_inputs_and_delete_nothing() {
    let t = tempfile::tempdir().unwrap();
    let d = earlier_run(t.path());
    let before = hashes(&d);
    let heart = fixture().phantom.join("heart.inp");
    let image = fixture().phantom.join("image.nii.gz");
    // the case: the y_ca2 and the mesh of an earlier run, meshed into that folder
    let o = calcmesh(&[
        "mesh",
        "--fine",
        "--seg",
        s(&d.join("y_ca2.nii.gz")),
        "--heart",
        s(&d.join("calcified.inp")),
        "--out",
        s(&d),
    ]);
    assert_refused(&o, "calcified.inp");
    assert!(text(&o).contains("never overwrites"), "{}", text(&o));
    // run with the earlier y0
    let o = calcmesh(&[
        "run",
        "--image",
        s(&image),
        "--heart",
        s(&heart),
        "--seg",
        s(&d.join("y0.nii.gz")),
        "--out",
        s(&d),
    ]);
    assert_refused(&o, "y0.nii.gz");
    // --heart a symlink into OUT, and a hard link of a file in OUT
    let link = t.path().join("heart-link.inp");
    std::os::unix::fs::symlink(d.join("calcified.inp"), &link).unwrap();
    let o = calcmesh(&[
        "mesh",
        "--seg",
        s(&fixture().phantom.join("calcification_truth.nii.gz")),
        "--heart",
        s(&link),
        "--out",
        s(&d),
    ]);
    assert_refused(&o, "heart mesh");
    let hard = t.path().join("heart-hard.inp");
    std::fs::hard_link(d.join("calcified.inp"), &hard).unwrap();
    let o = calcmesh(&[
        "mesh",
        "--seg",
        s(&fixture().phantom.join("calcification_truth.nii.gz")),
        "--heart",
        s(&hard),
        "--out",
        s(&d),
    ]);
    assert_refused(&o, "heart mesh");
    // OUT reached through a symlinked folder
    let dlink = t.path().join("D-link");
    std::os::unix::fs::symlink(&d, &dlink).unwrap();
    let o = calcmesh(&[
        "run",
        "--image",
        s(&image),
        "--heart",
        s(&heart),
        "--seg",
        s(&d.join("y0.nii.gz")),
        "--out",
        s(&dlink),
    ]);
    assert_refused(&o, "y0.nii.gz");
    assert_eq!(hashes(&d), before, "no file of the folder was deleted or changed");
}

#[test]
fn segment_postprocess_and_convert_refuse_to_write_over_their_input() {
    let t = tempfile::tempdir().unwrap();
    let d = earlier_run(t.path());
    let p = t.path().join("phantom");
    std::fs::create_dir_all(&p).unwrap();
    for f in ["image.nii.gz", "heart.inp"] {
        std::fs::copy(fixture().phantom.join(f), p.join(f)).unwrap();
    }
    let (before_d, before_p) = (hashes(&d), hashes(&p));
    let image = p.join("image.nii.gz");
    let heart = p.join("heart.inp");
    let o = calcmesh(&["segment", "--image", s(&image), "--heart", s(&heart), "--out", s(&image)]);
    assert_refused(&o, "the image");
    let o =
        calcmesh(&["segment", "--image", s(&image), "--heart", s(&heart), "--out", s(&p.join("../phantom/heart.inp"))]);
    assert_refused(&o, "the heart mesh");
    let y0 = d.join("y0.nii.gz");
    let o = calcmesh(&["postprocess", "--seg", s(&y0), "--heart", s(&heart), "--out", s(&y0)]);
    assert_refused(&o, "the segmentation");
    let o = calcmesh(&["convert", s(&d.join("calcified.inp")), s(&d.join("./calcified.inp"))]);
    assert_refused(&o, "the input");
    let sym = t.path().join("out.vtu");
    std::os::unix::fs::symlink(d.join("calcified.vtu"), &sym).unwrap();
    let o = calcmesh(&["convert", s(&d.join("calcified.vtu")), s(&sym)]);
    assert_refused(&o, "the input");
    assert_eq!((hashes(&d), hashes(&p)), (before_d, before_p), "inputs untouched");
}

#[test]
fn a_rerun_with_the_config_of_the_output_folder_keeps_that_file() {
    let t = tempfile::tempdir().unwrap();
    let d = earlier_run(t.path());
    let cfg = d.join("config.toml");
    let mut text_before = std::fs::read_to_string(&cfg).unwrap();
    text_before.push_str("# my own note, which calcmesh must keep\n");
    std::fs::write(&cfg, &text_before).unwrap();
    let o = calcmesh(&[
        "run",
        "-q",
        "--image",
        s(&fixture().phantom.join("image.nii.gz")),
        "--heart",
        s(&fixture().phantom.join("heart.inp")),
        "--config",
        s(&cfg),
        "--out",
        s(&d),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), text_before, "config.toml is byte-identical");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("report.json")).unwrap()).unwrap();
    assert!(r["warnings"].as_array().unwrap().iter().any(|w| w["code"] == "config_kept"), "{r}");
    assert!(!r["outputs"].as_array().unwrap().iter().any(|o| o == "config.toml"));
}

/// A 300 k-hex box mesh as `.inp`: big enough that writing it takes a while.
fn big_mesh(dir: &Path) -> PathBuf {
    let n = 67usize; // 67³ = 300 763 hexes
    let mut t = String::from("*NODE\n");
    let id = |i: usize, j: usize, k: usize| 1 + i + (n + 1) * (j + (n + 1) * k);
    for k in 0..=n {
        for j in 0..=n {
            for i in 0..=n {
                t.push_str(&format!("{}, {i}, {j}, {k}\n", id(i, j, k)));
            }
        }
    }
    t.push_str("*ELEMENT, TYPE=C3D8, ELSET=BOX\n");
    let mut e = 1;
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let c = [
                    id(i, j, k),
                    id(i + 1, j, k),
                    id(i + 1, j + 1, k),
                    id(i, j + 1, k),
                    id(i, j, k + 1),
                    id(i + 1, j, k + 1),
                    id(i + 1, j + 1, k + 1),
                    id(i, j + 1, k + 1),
                ];
                t.push_str(&format!("{e}, {}\n", c.map(|v| v.to_string()).join(", ")));
                e += 1;
            }
        }
    }
    let p = dir.join("big.inp");
    std::fs::write(&p, t).unwrap();
    p
}

fn temps_in(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect()
}

#[test]
fn sigint_and_sigterm_during_a_write_leave_no_temporary_file() {
    let t = tempfile::tempdir().unwrap();
    let input = big_mesh(t.path());
    for (sig, name) in [(libc::SIGTERM, "term"), (libc::SIGINT, "int")] {
        let out_dir = t.path().join(name);
        std::fs::create_dir_all(&out_dir).unwrap();
        let out = out_dir.join("big.msh");
        let mut child = Command::new(env!("CARGO_BIN_EXE_calcmesh"))
            .args(["convert", s(&input), s(&out)])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // wait until the temporary file exists: the write is under way
        let t0 = Instant::now();
        while temps_in(&out_dir).is_empty() {
            assert!(t0.elapsed() < Duration::from_secs(60), "the write never started");
            assert!(child.try_wait().unwrap().is_none(), "convert ended before it was interrupted");
            std::thread::sleep(Duration::from_micros(200));
        }
        // SAFETY: signals our own child
        unsafe { libc::kill(child.id() as i32, sig) };
        let o = child.wait_with_output().unwrap();
        assert_eq!(o.status.code(), Some(128 + sig), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stderr).contains("interrupted"));
        assert_eq!(temps_in(&out_dir), Vec::<String>::new(), "{name}: a temporary file is left");
        assert!(!out.exists(), "the output was never complete, so it does not exist");
    }
}

#[test]
fn a_later_run_removes_what_a_killed_run_left_behind() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    // as SIGKILL leaves them: a dead process's temporary files, and a live one's
    let dead = out.join(".calcified.inp.tmp-4194304");
    let alive = out.join(".calcified.vtu.tmp-1");
    let users = out.join(".notes.tmp-4194304");
    for f in [&dead, &alive, &users] {
        std::fs::write(f, b"").unwrap();
    }
    let o = calcmesh(&[
        "mesh",
        "-q",
        "--seg",
        s(&fixture().phantom.join("calcification_truth.nii.gz")),
        "--heart",
        s(&fixture().phantom.join("heart.inp")),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(!dead.exists(), "the dead run's temporary file is removed");
    assert!(alive.exists() && users.exists(), "a live process's file and a file of another name are kept");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(r["warnings"].as_array().unwrap().iter().any(|w| w["code"] == "stale_temporary_files"), "{r}");
}

#[test]
fn bad_ranges_and_non_finite_values_are_refused_before_anything_is_written() {
    let t = tempfile::tempdir().unwrap();
    let image = fixture().phantom.join("image.nii.gz");
    let heart = fixture().phantom.join("heart.inp");
    let run = |extra: &[&str], out: &Path| {
        let mut a = vec!["run", "--image", s(&image), "--heart", s(&heart), "--out", s(out)];
        a.extend_from_slice(extra);
        calcmesh(&a)
    };
    for (i, flag) in ["NaN", "inf", "-5"].iter().enumerate() {
        let out = t.path().join(format!("flag{i}"));
        let o = run(&[&format!("--offset-voxels={flag}")], &out);
        assert_refused(&o, "offset_voxels");
        assert!(!out.exists(), "--offset-voxels {flag}: nothing written");
    }
    for (i, (table, key, value)) in [
        ("mesh.background", "offset_voxels", "nan"),
        ("mesh.tetrahedralize", "timeout_s", "-1.0"),
        ("mesh.opt", "iterations", "1000000000"),
        ("mesh.background", "tetgen_timeout_s", "0.0"),
        ("mesh.remesh", "max_sweeps", "100000000"),
        ("limits", "max_memory", "\"lots\""),
    ]
    .iter()
    .enumerate()
    {
        let cfg = t.path().join(format!("c{i}.toml"));
        std::fs::write(&cfg, format!("[{table}]\n{key} = {value}\n")).unwrap();
        let out = t.path().join(format!("cfg{i}"));
        let o = run(&["--config", s(&cfg)], &out);
        assert_refused(&o, key);
        assert!(text(&o).contains(&format!("c{i}.toml")), "the file is named: {}", text(&o));
        assert!(!out.exists(), "{table}.{key} = {value}: nothing written");
    }
}

#[test]
fn a_segmentation_of_mostly_calcium_is_refused_at_once_saying_why() {
    let t = tempfile::tempdir().unwrap();
    let seg = calcmesh_io::image::read_image(&fixture().phantom.join("calcification_truth.nii.gz")).unwrap().volume;
    let ones = seg.map(|_| 1u8);
    let p = t.path().join("ones.nii.gz");
    calcmesh_io::nifti::write_nifti(&p, &ones, calcmesh_io::nifti::NiftiKind::Label).unwrap();
    let out = t.path().join("out");
    let t0 = Instant::now();
    let o = calcmesh(&["mesh", "--seg", s(&p), "--heart", s(&fixture().phantom.join("heart.inp")), "--out", s(&out)]);
    assert!(t0.elapsed() < Duration::from_secs(30), "refused in {:?}", t0.elapsed());
    assert_refused(&o, "is this a segmentation?");
    assert!(text(&o).contains("% of the region around the valve is calcium"), "{}", text(&o));
    assert!(!out.join("calcified.inp").exists());
}

#[test]
fn a_zero_voxel_size_is_refused_and_a_missing_transform_is_a_reported_warning() {
    let t = tempfile::tempdir().unwrap();
    let image = std::fs::read(fixture().phantom.join("image.nii.gz")).unwrap();
    let mut raw = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&image[..]), &mut raw).unwrap();
    // no sform, no qform: nibabel's fallback affine, with a warning
    let mut none = raw.clone();
    none[252..256].copy_from_slice(&[0, 0, 0, 0]);
    let p_none = t.path().join("no_transform.nii");
    std::fs::write(&p_none, &none).unwrap();
    let out = t.path().join("none");
    let o =
        calcmesh(&["run", "--image", s(&p_none), "--heart", s(&fixture().phantom.join("heart.inp")), "--out", s(&out)]);
    assert!(text(&o).contains("no sform and no qform"), "the warning is on stderr: {}", text(&o));
    assert_eq!(text(&o).matches("no sform and no qform").count(), 1, "once: {}", text(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(r["warnings"].as_array().unwrap().iter().any(|w| w["code"] == "image_header"), "{r}");
    // and pixdim[1] = 0 under it: the voxel size is unknown
    let mut zero = none.clone();
    zero[80..84].copy_from_slice(&0f32.to_le_bytes());
    let p_zero = t.path().join("zero_pixdim.nii");
    std::fs::write(&p_zero, &zero).unwrap();
    let out = t.path().join("zero");
    let o =
        calcmesh(&["run", "--image", s(&p_zero), "--heart", s(&fixture().phantom.join("heart.inp")), "--out", s(&out)]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("zero_pixdim.nii") && text(&o).contains("pixdim[1] = 0"), "{}", text(&o));
}

#[test]
fn the_memory_budget_flag_refuses_a_file_above_it_naming_the_budget() {
    let t = tempfile::tempdir().unwrap();
    let big = big_mesh(t.path());
    let o = calcmesh(&["inspect", "--max-memory", "16M", s(&big)]);
    assert_refused(&o, "16.0 MiB budget");
    assert!(text(&o).contains("big.inp") && text(&o).contains("--max-memory"), "{}", text(&o));
    let o = calcmesh(&["convert", "--max-memory", "16M", s(&big), s(&t.path().join("big.vtu"))]);
    assert_refused(&o, "16.0 MiB budget");
    assert!(!t.path().join("big.vtu").exists());
    let o = calcmesh(&["inspect", "--max-memory", "plenty", s(&big)]);
    assert_refused(&o, "--max-memory");
}
