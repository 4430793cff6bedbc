//! Image I/O: fixtures written by nibabel, pynrrd and SimpleITK (see
//! `fixtures/make_image_fixtures.py`), NIfTI write→read round trips, the files calcmesh
//! wrote for nibabel to check, and bad input.

use calcmesh_io::image::{orientation_code, read_image, read_image_bytes, ImageFormat};
use calcmesh_io::nifti::{write_nifti, NiftiKind, NiftiWritable};
use calcmesh_io::IoError;
use calcmesh_mesh::{Affine, Volume};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/images")
}

fn expected() -> Vec<Value> {
    let text = std::fs::read_to_string(fixture_dir().join("expected.json")).unwrap();
    serde_json::from_str::<Value>(&text).unwrap().as_array().unwrap().clone()
}

fn affine_of(v: &Value) -> Affine {
    let mut m = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            m[r][c] = v[r][c].as_f64().unwrap();
        }
    }
    Affine(m)
}

fn max_diff(a: &Affine, b: &Affine) -> f64 {
    (0..4).flat_map(|r| (0..4).map(move |c| (a.0[r][c] - b.0[r][c]).abs())).fold(0.0, f64::max)
}

// ----------------------------------------------------------------------------------------
// Fixtures written by independent tools

#[test]
fn every_fixture_reads_as_its_tool_reads_it() {
    let list = expected();
    assert!(list.len() >= 20, "expected.json lists {} fixtures", list.len());
    for e in &list {
        let file = e["file"].as_str().unwrap();
        let img = read_image(&fixture_dir().join(file)).unwrap_or_else(|err| panic!("{file}: {err}"));
        let dims: Vec<usize> = e["dims"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        assert_eq!(img.volume.dims.to_vec(), dims, "{file}: dims");
        let want = affine_of(&e["affine"]);
        let d = max_diff(img.volume.affine(), &want);
        assert!(d < 1e-6, "{file}: affine differs by {d}:\n{:?}\nvs\n{:?}", img.volume.affine().0, want.0);
        assert_eq!(img.header.datatype, e["datatype"].as_str().unwrap(), "{file}: datatype");
        assert_eq!(img.header.orientation, e["orientation"].as_str().unwrap(), "{file}: orientation code");
        let fmt = match e["format"].as_str().unwrap() {
            "NIfTI-1" => ImageFormat::Nifti1,
            "NRRD" => ImageFormat::Nrrd,
            _ => ImageFormat::MetaImage,
        };
        assert_eq!(img.header.format, fmt, "{file}: format");
        for s in e["samples"].as_array().unwrap() {
            let [i, j, k] = [0, 1, 2].map(|n| s[n].as_u64().unwrap() as usize);
            let want = s[3].as_f64().unwrap();
            let got = img.volume.get(i, j, k) as f64;
            assert!(
                (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                "{file}: voxel ({i},{j},{k}) is {got}, expected {want}"
            );
        }
        let sum: f64 = img.volume.data.iter().map(|&v| v as f64).sum();
        let want_sum = e["sum"].as_f64().unwrap();
        assert!((sum - want_sum).abs() <= 1e-6 * want_sum.abs().max(1.0), "{file}: sum {sum} vs {want_sum}");
        if fmt == ImageFormat::Nifti1 {
            assert_eq!(img.header.sform_code as i64, e["sform_code"].as_i64().unwrap(), "{file}");
            assert_eq!(img.header.qform_code as i64, e["qform_code"].as_i64().unwrap(), "{file}");
            assert_eq!(img.header.affine_source, e["affine_source"].as_str().unwrap(), "{file}");
            let (slope, inter) = (e["scl_slope"].as_f64().unwrap(), e["scl_inter"].as_f64().unwrap());
            assert!((img.header.scl_slope - slope).abs() < 1e-12, "{file}: scl_slope");
            assert!((img.header.scl_inter - inter).abs() < 1e-9, "{file}: scl_inter");
        }
    }
}

#[test]
fn fixtures_cover_the_cases_they_are_meant_to() {
    let list = expected();
    let has = |f: &dyn Fn(&Value) -> bool| list.iter().any(f);
    assert!(has(&|e| e["affine_source"] == "sform" && e["qform_code"].as_i64() > Some(0)), "sform over qform");
    assert!(has(&|e| e["affine_source"] == "qform" && e["sform_code"] == 0), "qform only");
    assert!(has(&|e| e["affine_source"] == "pixdim (no sform/qform)"), "no transform");
    assert!(has(&|e| e["scl_slope"].as_f64().is_some_and(|s| s != 1.0)), "scl_slope");
    for dt in ["uint8", "int8", "int16", "uint16", "int32", "uint32", "int64", "float32", "float64"] {
        assert!(has(&|e| e["format"] == "NIfTI-1" && e["datatype"] == dt), "NIfTI {dt}");
    }
    assert!(has(&|e| e["format"] == "NRRD" && e["encoding"] == "gzip"), "NRRD gzip");
    assert!(has(&|e| e["format"] == "NRRD" && e["encoding"] == "raw"), "NRRD raw");
    assert!(has(&|e| e["format"] == "MetaImage" && e["compressed"] == true), "MHA compressed");
    // In the sform-over-qform fixture the two transforms really differ: with sform_code
    // zeroed, the same bytes give another affine (from the qform).
    let gz = std::fs::read(fixture_dir().join("nib_i16_sform_over_qform.nii.gz")).unwrap();
    let mut raw = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&gz[..]), &mut raw).unwrap();
    let with_sform = read_image_bytes(Path::new("s.nii"), &raw, &Default::default()).unwrap();
    raw[254..256].copy_from_slice(&0i16.to_le_bytes());
    let qform_only = read_image_bytes(Path::new("q.nii"), &raw, &Default::default()).unwrap();
    assert_eq!(
        (with_sform.header.affine_source.as_str(), qform_only.header.affine_source.as_str()),
        ("sform", "qform")
    );
    assert!(max_diff(with_sform.volume.affine(), qform_only.volume.affine()) > 1.0);
}

#[test]
fn nibabel_fixtures_we_must_refuse_say_why() {
    let e = read_image(&fixture_dir().join("bad_nib_4d_two_volumes.nii")).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, IoError::Unsupported { .. }), "{msg}");
    assert!(msg.contains("bad_nib_4d_two_volumes.nii") && msg.contains("dim[4] = 2"), "{msg}");
    let e = read_image(&fixture_dir().join("bad_nib_complex64.nii")).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, IoError::Unsupported { .. }), "{msg}");
    assert!(msg.contains("bad_nib_complex64.nii") && msg.contains("complex64"), "{msg}");
}

// ----------------------------------------------------------------------------------------
// Writing

/// An oblique affine: rotation from three angles (degrees), spacing, origin; `mirror`
/// negates the k axis (det < 0).
fn oblique(angles: [f64; 3], spacing: [f64; 3], origin: [f64; 3], mirror: bool) -> Affine {
    let rot = |axis: usize, deg: f64| {
        let (s, c) = deg.to_radians().sin_cos();
        let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut m = [[0.0; 3]; 3];
        m[axis][axis] = 1.0;
        m[a][a] = c;
        m[b][b] = c;
        m[a][b] = -s;
        m[b][a] = s;
        Affine::from_parts(m, [0.0; 3])
    };
    let mut s = spacing;
    if mirror {
        s[2] = -s[2];
    }
    let lin = rot(2, angles[2]).compose(&rot(1, angles[1])).compose(&rot(0, angles[0])).compose(&Affine::scaling(s));
    Affine::from_parts(lin.linear(), origin)
}

fn assert_round_trip<T: NiftiWritable>(name: &str, v: &Volume<T>, kind: NiftiKind, datatype: &str) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    write_nifti(&p, v, kind).unwrap();
    let img = read_image(&p).unwrap();
    assert_eq!(img.volume.dims, v.dims, "{name}");
    let want: Vec<f32> = v.data.iter().map(|x| x.to_f64() as f32).collect();
    assert!(img.volume.data == want, "{name}: voxels differ");
    // The affine is stored as float32: equal to within its rounding.
    let a = v.affine();
    for r in 0..3 {
        for c in 0..4 {
            let (x, y) = (img.volume.affine().0[r][c], a.0[r][c]);
            assert!((x - y).abs() <= 1e-7 * y.abs().max(1.0), "{name}: affine[{r}][{c}] {x} vs {y}");
        }
    }
    assert_eq!(img.header.datatype, datatype);
    assert_eq!((img.header.sform_code, img.header.qform_code), (1, 1));
    assert_eq!(img.header.orientation, orientation_code(a));
    assert_eq!(img.header.units, "mm");
    assert_eq!(img.header.compressed, name.ends_with(".gz"));
}

#[test]
fn write_read_round_trip_is_identical_for_u8_i16_f32_with_oblique_affines() {
    let dims = [9, 7, 5];
    let a1 = oblique([15.0, -25.0, 40.0], [0.6, 0.7, 1.3], [-73.25, 41.5, 12.0], false);
    let a2 = oblique([-5.0, 170.0, 33.0], [1.1, 0.4, 2.5], [100.5, -20.0, -300.75], true);
    let u8v = Volume::from_fn(dims, a1, |i, j, k| ((i * 31 + j * 7 + k * 3) % 256) as u8);
    let i16v = Volume::from_fn(dims, a2, |i, j, k| (i as i16 - 4) * 1000 + (j as i16) * 17 - (k as i16) * 300);
    let f32v = Volume::from_fn(dims, a1, |i, j, k| ((i as f32) * 0.1 - (j as f32) * 3.7).sin() * 1e3 + k as f32 * 1e-4);
    for ext in [".nii", ".nii.gz"] {
        assert_round_trip(&format!("u8{ext}"), &u8v, NiftiKind::Label, "uint8");
        assert_round_trip(&format!("i16{ext}"), &i16v, NiftiKind::Image, "int16");
        assert_round_trip(&format!("f32{ext}"), &f32v, NiftiKind::Image, "float32");
    }
    // Extremes of each type survive too.
    let ext_i16 = Volume::from_fn([3, 1, 1], a2, |i, _, _| [i16::MIN, 0, i16::MAX][i]);
    assert_round_trip("ext.nii", &ext_i16, NiftiKind::Image, "int16");
    let ext_f32 = Volume::from_fn([3, 1, 1], a1, |i, _, _| [f32::MIN_POSITIVE, -0.0, f32::MAX][i]);
    assert_round_trip("ext.nii.gz", &ext_f32, NiftiKind::Image, "float32");
    let mask = Volume::from_fn([4, 4, 4], a1, |i, j, k| (i + j + k) % 3 == 0);
    assert_round_trip("mask.nii.gz", &mask, NiftiKind::Label, "uint8");
}

#[test]
fn writing_is_deterministic_and_atomic_and_refuses_other_extensions() {
    let dir = tempfile::tempdir().unwrap();
    let a = oblique([1.0, 2.0, 3.0], [1.0, 1.0, 1.0], [0.0; 3], false);
    let v = Volume::from_fn([16, 16, 16], a, |i, j, k| (i * j + k) as f32);
    let (p1, p2) = (dir.path().join("a.nii.gz"), dir.path().join("b.nii.gz"));
    write_nifti(&p1, &v, NiftiKind::Image).unwrap();
    write_nifti(&p2, &v, NiftiKind::Image).unwrap();
    let bytes = std::fs::read(&p1).unwrap();
    assert_eq!(bytes, std::fs::read(&p2).unwrap());
    // gzip header (RFC 1952): no FNAME/FCOMMENT/FEXTRA flags, MTIME = 0, so the bytes
    // cannot depend on the file name or the clock.
    assert_eq!(&bytes[..3], &[0x1f, 0x8b, 8]);
    assert_eq!(bytes[3], 0, "FLG");
    assert_eq!(&bytes[4..8], &[0, 0, 0, 0], "MTIME");
    // No temporary file is left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
    let e = write_nifti(&dir.path().join("a.png"), &v, NiftiKind::Image).unwrap_err();
    assert!(matches!(e, IoError::UnknownFormat { .. }), "{e}");
    // A folder that does not exist: an OS error naming the file, nothing written.
    let e = write_nifti(&dir.path().join("no/such/dir/x.nii"), &v, NiftiKind::Image).unwrap_err();
    assert!(e.to_string().contains("x.nii"), "{e}");
}

/// The files calcmesh writes for nibabel to check (`make_image_fixtures.py`). With
/// `CALCMESH_REGEN_FIXTURES=1` they are rewritten; otherwise this test fails when the
/// writer's output has changed (rerun the script after regenerating).
#[test]
fn committed_calcmesh_written_files_are_what_the_writer_writes_now() {
    let a_u8 = oblique([10.0, 20.0, -30.0], [0.8, 0.9, 1.7], [-12.5, 33.25, -7.0], false);
    let a_i16 = oblique([0.0, 180.0, 15.0], [0.35, 0.35, 0.6], [88.0, -41.5, 20.25], true);
    let a_f32 = oblique([-45.0, 5.0, 95.0], [1.5, 1.25, 1.0], [3.0, -4.0, 5.0], false);
    let dims = [5, 6, 7];
    let u8v = Volume::from_fn(dims, a_u8, |i, j, k| (i + 5 * j + 30 * k) as u8);
    let i16v = Volume::from_fn(dims, a_i16, |i, j, k| (i as i16 + 5 * j as i16 + 30 * k as i16) * 97 - 10000);
    let f32v = Volume::from_fn(dims, a_f32, |i, j, k| (i + 5 * j + 30 * k) as f32 * 0.731 - 50.5);
    let dir = tempfile::tempdir().unwrap();
    let regen = std::env::var("CALCMESH_REGEN_FIXTURES").is_ok_and(|v| v == "1");
    let out = if regen { fixture_dir() } else { dir.path().to_path_buf() };
    let mut json = Vec::new();
    let mut entry = |file: &str, a: &Affine, dt: &str, values: Vec<f64>| {
        let rows: Vec<String> = a.0.iter().map(|r| format!("[{}]", r.map(|x| format!("{x:?}")).join(", "))).collect();
        let vals: Vec<String> = values.iter().map(|v| format!("{v:?}")).collect();
        json.push(format!(
            "{{\"file\": \"{file}\", \"dims\": [5, 6, 7], \"datatype\": \"{dt}\", \"orientation\": \"{}\", \"affine\": [{}], \"values\": [{}]}}",
            orientation_code(a),
            rows.join(", "),
            vals.join(", ")
        ));
    };
    write_nifti(&out.join("calcmesh_u8.nii"), &u8v, NiftiKind::Label).unwrap();
    entry("calcmesh_u8.nii", &a_u8, "uint8", u8v.data.iter().map(|&v| v as f64).collect());
    write_nifti(&out.join("calcmesh_i16.nii.gz"), &i16v, NiftiKind::Image).unwrap();
    entry("calcmesh_i16.nii.gz", &a_i16, "int16", i16v.data.iter().map(|&v| v as f64).collect());
    write_nifti(&out.join("calcmesh_f32.nii.gz"), &f32v, NiftiKind::Image).unwrap();
    entry("calcmesh_f32.nii.gz", &a_f32, "float32", f32v.data.iter().map(|&v| v as f64).collect());
    let json = format!("[\n{}\n]\n", json.join(",\n"));
    if regen {
        std::fs::write(fixture_dir().join("calcmesh_written.json"), json).unwrap();
        return;
    }
    for f in ["calcmesh_u8.nii", "calcmesh_i16.nii.gz", "calcmesh_f32.nii.gz"] {
        let now = std::fs::read(out.join(f)).unwrap();
        let committed = std::fs::read(fixture_dir().join(f)).unwrap();
        assert!(now == committed, "{f}: the writer's output changed; regenerate and rerun make_image_fixtures.py");
    }
    let committed = std::fs::read_to_string(fixture_dir().join("calcmesh_written.json")).unwrap();
    assert_eq!(json, committed, "calcmesh_written.json is stale");
}

/// CPU time of the calling thread (the writer and reader are single-threaded), seconds.
fn thread_cpu_seconds() -> f64 {
    // /proc/thread-self/schedstat: first field = nanoseconds on CPU.
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|t| t.parse::<f64>().ok()))
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

/// `cargo test -p calcmesh-io --test images -- --ignored --nocapture write_speed`
///
/// Prints wall and CPU time; asserts on CPU time (< 0.3 s for the gzip write), which a
/// busy shared machine does not inflate.
#[test]
#[ignore = "timing"]
fn write_speed_128_cubed_f32() {
    let dir = tempfile::tempdir().unwrap();
    let a = oblique([3.0, 4.0, 5.0], [0.5, 0.5, 0.5], [0.0; 3], false);
    // CT-like: smooth structure plus noise, so that gzip has real work to do.
    let v = Volume::from_fn([128, 128, 128], a, |i, j, k| {
        let h = ((i * 73856093) ^ (j * 19349663) ^ (k * 83492791)) % 1000;
        ((i + j) as f32 * 0.07).sin() * 400.0 + k as f32 + h as f32 * 0.05
    });
    for name in ["speed.nii.gz", "speed.nii"] {
        let p = dir.path().join(name);
        let (t, c) = (std::time::Instant::now(), thread_cpu_seconds());
        write_nifti(&p, &v, NiftiKind::Image).unwrap();
        let (w, wc) = (t.elapsed().as_secs_f64(), thread_cpu_seconds() - c);
        let (t, c) = (std::time::Instant::now(), thread_cpu_seconds());
        let img = read_image(&p).unwrap();
        let (r, rc) = (t.elapsed().as_secs_f64(), thread_cpu_seconds() - c);
        assert_eq!(img.volume.data, v.data);
        let size = std::fs::metadata(&p).unwrap().len();
        println!(
            "{name}: 128³ f32 write {w:.3} s wall / {wc:.3} s CPU, read {r:.3} s wall / {rc:.3} s CPU, {:.1} MB",
            size as f64 / 1e6
        );
        if name.ends_with(".gz") && wc.is_finite() {
            assert!(wc < 0.3, "gzip write took {wc:.3} s of CPU");
        }
    }
}

// ----------------------------------------------------------------------------------------
// Bad input: each error names the file and the field.

fn small_nifti(dir: &Path, name: &str) -> PathBuf {
    let a = oblique([10.0, 0.0, 20.0], [0.5, 0.6, 0.7], [1.0, 2.0, 3.0], false);
    let v = Volume::from_fn([6, 5, 4], a, |i, j, k| (i * 100 + j * 10 + k) as i16);
    let p = dir.join(name);
    write_nifti(&p, &v, NiftiKind::Image).unwrap();
    p
}

fn patched(dir: &Path, src: &Path, name: &str, at: usize, bytes: &[u8]) -> PathBuf {
    let mut b = std::fs::read(src).unwrap();
    b[at..at + bytes.len()].copy_from_slice(bytes);
    let p = dir.join(name);
    std::fs::write(&p, b).unwrap();
    p
}

fn err_text(p: &Path) -> String {
    match read_image(p) {
        Ok(_) => panic!("{}: read succeeded, expected an error", p.display()),
        Err(e) => {
            let s = e.to_string();
            let name = p.file_name().unwrap().to_string_lossy();
            assert!(s.contains(&*name), "error does not name the file {name}: {s}");
            s
        }
    }
}

#[test]
fn wrong_magic_is_named_for_every_format() {
    let dir = tempfile::tempdir().unwrap();
    let nii = small_nifti(dir.path(), "ok.nii");
    let s = err_text(&patched(dir.path(), &nii, "magic.nii", 344, b"n+2\0"));
    assert!(s.contains("wrong magic") && s.contains("344"), "{s}");
    let s = err_text(&patched(dir.path(), &nii, "sizeof.nii", 0, &[0, 0, 0, 0]));
    assert!(s.contains("wrong magic") && s.contains("sizeof_hdr"), "{s}");
    let p = dir.path().join("x.nrrd");
    std::fs::write(&p, b"NRRD0009\ntype: short\n\n").unwrap();
    let s = err_text(&p);
    assert!(s.contains("wrong magic") && s.contains("line 1"), "{s}");
    let p = dir.path().join("x.mha");
    std::fs::write(&p, b"\x89PNG\r\n\x1a\n....").unwrap();
    let s = err_text(&p);
    assert!(s.contains("wrong magic"), "{s}");
}

#[test]
fn truncated_nii_gz_says_how_many_voxel_bytes_are_missing() {
    let dir = tempfile::tempdir().unwrap();
    let a = Affine::scaling([0.5, 0.5, 0.5]);
    // Incompressible-ish data, so a cut half way through the file is half way through the voxels.
    let mut x: u32 = 12345;
    let v = Volume::from_fn([20, 20, 20], a, |_, _, _| 0.0f32);
    let data: Vec<f32> = v
        .data
        .iter()
        .map(|_| {
            x = x.wrapping_mul(1664525).wrapping_add(1013904223);
            (x >> 8) as f32
        })
        .collect();
    let v = Volume::from_data([20, 20, 20], a, data).unwrap();
    let full = dir.path().join("full.nii.gz");
    write_nifti(&full, &v, NiftiKind::Image).unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.path().join("cut.nii.gz");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let s = err_text(&cut);
    assert!(s.contains("truncated: expected 32000 bytes of voxel data"), "{s}");
    let found: usize =
        s.split("found ").nth(1).unwrap().split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap();
    assert!(found > 0 && found < 32000, "{s}");
    // Cut inside the header.
    std::fs::write(&cut, &bytes[..40]).unwrap();
    let s = err_text(&cut);
    assert!(s.contains("truncated") && s.contains("header"), "{s}");
    // Cut only the gzip trailer (CRC): all voxels are there, the stream is still bad.
    std::fs::write(&cut, &bytes[..bytes.len() - 4]).unwrap();
    let s = err_text(&cut);
    assert!(s.contains("gzip"), "{s}");
}

#[test]
fn truncated_raw_files_name_expected_and_found_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let nii = small_nifti(dir.path(), "ok.nii");
    let b = std::fs::read(&nii).unwrap();
    let p = dir.path().join("cut.nii");
    std::fs::write(&p, &b[..b.len() - 10]).unwrap();
    let s = err_text(&p);
    assert!(s.contains("truncated: expected 240 bytes of voxel data") && s.contains("found 230"), "{s}");
    for f in ["pynrrd_i16_lps_raw.nrrd", "sitk_i16_oblique.mha"] {
        let b = std::fs::read(fixture_dir().join(f)).unwrap();
        let p = dir.path().join(format!("cut_{f}"));
        std::fs::write(&p, &b[..b.len() - 7]).unwrap();
        let s = err_text(&p);
        assert!(s.contains("truncated: expected 420 bytes of voxel data") && s.contains("found 413"), "{s}");
    }
}

#[test]
fn dims_times_datatype_not_matching_the_data_is_named() {
    let dir = tempfile::tempdir().unwrap();
    // NIfTI: dim[1] 6 -> 7 needs more data than there is.
    let nii = small_nifti(dir.path(), "ok.nii");
    let s = err_text(&patched(dir.path(), &nii, "dims.nii", 42, &7i16.to_le_bytes()));
    assert!(s.contains("expected 280 bytes") && s.contains("found 240"), "{s}");
    // NRRD and MetaImage: extra bytes after the declared data.
    for f in ["pynrrd_i16_lps_raw.nrrd", "sitk_i16_oblique.mha"] {
        let mut b = std::fs::read(fixture_dir().join(f)).unwrap();
        b.extend_from_slice(&[0, 0]);
        let p = dir.path().join(format!("long_{f}"));
        std::fs::write(&p, &b).unwrap();
        let s = err_text(&p);
        assert!(s.contains("data size") && s.contains("420 bytes") && s.contains("422 bytes"), "{s}");
    }
    // gzip NRRD whose stream holds more than declared.
    let text = std::fs::read(fixture_dir().join("pynrrd_f32_ras_gzip.nrrd")).unwrap();
    let s = String::from_utf8_lossy(&text).replace("sizes: 5 6 7", "sizes: 5 6 6");
    let p = dir.path().join("sizes.nrrd");
    let head_len = String::from_utf8_lossy(&text).find("\n\n").unwrap() + 2;
    let mut b = s.as_bytes()[..head_len].to_vec();
    b.extend_from_slice(&text[head_len..]);
    std::fs::write(&p, b).unwrap();
    let s = err_text(&p);
    assert!(s.contains("more than the 720 bytes"), "{s}");
}

#[test]
fn unsupported_datatypes_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let nii = small_nifti(dir.path(), "ok.nii");
    let p = patched(dir.path(), &nii, "rgb.nii", 70, &128i16.to_le_bytes());
    assert!(matches!(read_image(&p), Err(IoError::Unsupported { .. })));
    let s = err_text(&p);
    assert!(s.contains("datatype RGB24 (code 128)"), "{s}");
    let s = err_text(&patched(dir.path(), &nii, "seven.nii", 70, &7i16.to_le_bytes()));
    assert!(s.contains("datatype: code 7"), "{s}");
    let p = dir.path().join("blk.nrrd");
    std::fs::write(&p, b"NRRD0004\ntype: block\nblock size: 4\ndimension: 3\nsizes: 1 1 1\nencoding: raw\n\n1234")
        .unwrap();
    let s = err_text(&p);
    assert!(s.contains("type block"), "{s}");
    let p = dir.path().join("vec.mha");
    std::fs::write(&p, b"NDims = 3\nDimSize = 1 1 1\nElementType = MET_FLOAT_ARRAY\nElementDataFile = LOCAL\n1234")
        .unwrap();
    let s = err_text(&p);
    assert!(s.contains("ElementType = MET_FLOAT_ARRAY"), "{s}");
}

#[test]
fn nan_or_inf_in_the_affine_or_pixdim_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let nii = small_nifti(dir.path(), "ok.nii");
    let nan = f32::NAN.to_le_bytes();
    let inf = f32::INFINITY.to_le_bytes();
    let s = err_text(&patched(dir.path(), &nii, "srow.nii", 280 + 4, &nan));
    assert!(s.contains("srow_x[1] is NaN"), "{s}");
    let s = err_text(&patched(dir.path(), &nii, "srowz.nii", 312 + 12, &inf));
    assert!(s.contains("srow_z[3] is inf"), "{s}");
    let s = err_text(&patched(dir.path(), &nii, "pixdim.nii", 76 + 8, &inf));
    assert!(s.contains("pixdim[2] is inf"), "{s}");
    // qform in use (sform_code 0) with a NaN quaternion / offset
    let q = patched(dir.path(), &nii, "q0.nii", 254, &0i16.to_le_bytes());
    assert!(read_image(&q).is_ok());
    let s = err_text(&patched(dir.path(), &q, "quat.nii", 260, &nan));
    assert!(s.contains("quatern_c is NaN"), "{s}");
    let s = err_text(&patched(dir.path(), &q, "qoff.nii", 276, &inf));
    assert!(s.contains("qoffset_z is inf"), "{s}");
    // NRRD and MetaImage
    let text = std::fs::read_to_string(fixture_dir().join("pynrrd_f64_lps_ascii.nrrd")).unwrap();
    let line = text.lines().position(|l| l.starts_with("space origin")).unwrap() + 1;
    let p = dir.path().join("origin.nrrd");
    let bad: Vec<String> = text
        .lines()
        .map(|l| if l.starts_with("space origin") { "space origin: (0,nan,2)".into() } else { l.into() })
        .collect();
    std::fs::write(&p, bad.join("\n") + "\n").unwrap();
    let s = err_text(&p);
    assert!(s.contains("space origin") && s.contains(&format!("line {line}")), "{s}");
    let b = std::fs::read(fixture_dir().join("sitk_i16_oblique.mha")).unwrap();
    let t = String::from_utf8_lossy(&b);
    let start = t.find("Offset = ").unwrap();
    let end = start + t[start..].find('\n').unwrap();
    let mut nb = b[..start].to_vec();
    nb.extend_from_slice(b"Offset = 1 inf 3");
    nb.extend_from_slice(&b[end..]);
    let p = dir.path().join("offset.mha");
    std::fs::write(&p, nb).unwrap();
    let s = err_text(&p);
    assert!(s.contains("Offset: inf is not finite"), "{s}");
    // A singular sform (a zero column) is refused too.
    let mut zero = patched(dir.path(), &nii, "sing.nii", 280, &0f32.to_le_bytes());
    zero = patched(dir.path(), &zero, "sing.nii", 296, &0f32.to_le_bytes());
    zero = patched(dir.path(), &zero, "sing.nii", 312, &0f32.to_le_bytes());
    let s = err_text(&zero);
    assert!(s.contains("singular") && s.contains("sform"), "{s}");
}

#[test]
fn a_directory_and_an_empty_file_are_named_for_every_extension() {
    let dir = tempfile::tempdir().unwrap();
    for ext in ["nii", "nii.gz", "nrrd", "nhdr", "mha", "mhd"] {
        let d = dir.path().join(format!("folder.{ext}"));
        std::fs::create_dir(&d).unwrap();
        let s = err_text(&d);
        assert!(s.contains("directory"), "{s}");
        let f = dir.path().join(format!("empty.{ext}"));
        std::fs::write(&f, b"").unwrap();
        let s = err_text(&f);
        assert!(s.contains("empty file"), "{s}");
    }
    let s = err_text(&dir.path().join("missing.nii"));
    assert!(s.to_lowercase().contains("no such file"), "{s}");
}

// ----------------------------------------------------------------------------------------
// Fuzz-ish: no input panics.

fn valid_inputs(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let nii = small_nifti(dir, "fz.nii");
    out.push(("fz.nii".to_string(), std::fs::read(nii).unwrap()));
    let gz = small_nifti(dir, "fz.nii.gz");
    out.push(("fz.nii.gz".to_string(), std::fs::read(gz).unwrap()));
    for f in [
        "nib_f64_big_endian.nii",
        "pynrrd_i16_lps_raw.nrrd",
        "pynrrd_f32_ras_gzip.nrrd",
        "pynrrd_f64_lps_ascii.nrrd",
        "sitk_i16_oblique.mha",
        "sitk_f32_compressed.mha",
    ] {
        out.push((f.to_string(), std::fs::read(fixture_dir().join(f)).unwrap()));
    }
    out
}

fn read_no_panic(name: &str, bytes: &[u8]) -> Result<(), String> {
    // Detached data files are looked up beside `name`: there are none for these inputs.
    let p = fixture_dir().join(name);
    let r = std::panic::catch_unwind(|| read_image_bytes(&p, bytes, &Default::default()).map(|_| ()));
    match r {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => panic!("{name}: the reader panicked"),
    }
}

#[test]
fn every_truncation_of_a_valid_file_is_an_error_not_a_panic() {
    let src = tempfile::tempdir().unwrap();
    for (name, bytes) in valid_inputs(src.path()) {
        assert!(read_no_panic(&name, &bytes).is_ok(), "{name} itself must read");
        for len in 0..bytes.len() {
            if let Ok(()) = read_no_panic(&name, &bytes[..len]) {
                // Only ASCII data can lose a cut-off last digit or trailing white space
                // and still hold as many values.
                let cut_off = &bytes[len..];
                let inside_last_value =
                    cut_off.iter().rev().skip_while(|b| b.is_ascii_whitespace()).all(|b| !b.is_ascii_whitespace());
                assert!(
                    name.contains("ascii") && inside_last_value,
                    "{name} cut to {len} of {} bytes read without error",
                    bytes.len()
                );
            }
        }
    }
}

#[test]
fn flipped_bytes_never_panic_and_header_damage_is_caught() {
    let src = tempfile::tempdir().unwrap();
    let mut errors = 0usize;
    let mut total = 0usize;
    for (name, bytes) in valid_inputs(src.path()) {
        let mut b = bytes.clone();
        for at in 0..bytes.len() {
            for x in [0xffu8, 0x01, 0x80, 0x20] {
                b[at] ^= x;
                total += 1;
                if read_no_panic(&name, &b).is_err() {
                    errors += 1;
                }
                b[at] ^= x;
            }
        }
        // Damage to the identifying bytes is always an error.
        let magic_at: &[usize] = if name.contains(".nii") { &[0, 1, 344, 345, 346] } else { &[0, 1, 2, 3] };
        for &at in magic_at {
            b[at] ^= 0x55;
            assert!(read_no_panic(&name, &b).is_err(), "{name}: byte {at} flipped still reads");
            b[at] ^= 0x55;
        }
    }
    assert!(errors > total / 10, "only {errors} of {total} flips were caught");
}
