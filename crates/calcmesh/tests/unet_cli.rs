//! The U-Net in the CLI (issue 7): `segment --method unet` with the built-in and with a
//! given model, `train` with resume, bad model files, `[segment] method = "unet"` in `run`;
//! and, in a build without the `unet` feature, the rebuild hint instead of a U-Net.

use std::path::Path;
use std::process::Output;

mod common;
use common::{calcmesh, s, text};

/// `calcmesh segment --method unet` on the phantom in `dir`, writing `out`, with `extra`
/// arguments (e.g. `--model FILE`).
fn segment_unet(dir: &Path, out: &Path, extra: &[&str]) -> Output {
    let (image, heart) = (dir.join("image.nii.gz"), dir.join("heart.inp"));
    let mut args = vec!["segment", "--image", s(&image), "--heart", s(&heart), "--method", "unet", "--out", s(out)];
    args.extend_from_slice(extra);
    calcmesh(&args)
}

/// A phantom with calcium written to `dir` (image.nii.gz, heart.inp, calcification_truth.nii.gz).
fn write_phantom(dir: &Path, size: &str) {
    let o = calcmesh(&["-q", "phantom", "--out", s(dir), "--preset", "severe", "--seed", "3", "--size", size]);
    assert!(o.status.success(), "{}", text(&o));
}

#[cfg(feature = "unet")]
fn read_mask(p: &Path) -> Vec<bool> {
    calcmesh_io::image::read_image(p).unwrap().volume.data.iter().map(|&v| v >= 0.5).collect()
}

#[cfg(feature = "unet")]
#[test]
fn segment_unet_with_the_built_in_model_finds_the_phantom_calcium() {
    let d = tempfile::tempdir().unwrap();
    write_phantom(d.path(), "64");
    let out = d.path().join("y0.nii.gz");
    let o = segment_unet(d.path(), &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("built in"), "names the model: {}", text(&o));
    let y = read_mask(&out);
    let truth = read_mask(&d.path().join("calcification_truth.nii.gz"));
    assert_eq!(y.len(), truth.len(), "y0 is on the image grid");
    let inter = y.iter().zip(&truth).filter(|(a, b)| **a && **b).count();
    let (np, nt) = (y.iter().filter(|v| **v).count(), truth.iter().filter(|v| **v).count());
    assert!(nt > 0 && inter > 0, "U-Net y0 ({np} voxels) misses the truth ({nt} voxels)");
    assert!(2.0 * inter as f64 / (np + nt) as f64 > 0.3, "Dice {inter}/{np}/{nt}");
}

#[cfg(feature = "unet")]
#[test]
fn train_writes_model_and_curve_resumes_and_the_model_segments() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("m").join("tiny.safetensors");
    let train = |extra: &[&str]| {
        let mut args = vec![
            "-q",
            "train",
            "--phantoms",
            "2",
            "--phantom-size",
            "40",
            "--steps",
            "2",
            "--crop",
            "16",
            "--base",
            "2",
            "--val-fraction",
            "0.5",
            "--out",
            s(&model),
        ];
        args.extend_from_slice(extra);
        calcmesh(&args)
    };
    let o = train(&["--epochs", "1"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(model.is_file() && model.with_extension("json").is_file());
    let csv = d.path().join("m").join("tiny.loss.csv");
    let png = d.path().join("m").join("tiny.loss.png");
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 2, "header + epoch 1");
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    // a resumed run refuses options its checkpoint would override, and touches nothing
    let before = std::fs::read(&model).unwrap();
    let o = train(&["--epochs", "2", "--resume", "--lr", "0.5", "--augment", "none"]);
    assert!(!o.status.success(), "{}", text(&o));
    let e = text(&o);
    assert!(e.contains("--lr 0.5 (the checkpoint's: 0.0001)") && e.contains("--augment none"), "{e}");
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 2, "the curve is untouched");
    assert_eq!(std::fs::read(&model).unwrap(), before, "the model is untouched");
    // resume to 2 epochs: the curve continues from the checkpoint
    let o = train(&["--epochs", "2", "--resume"]);
    assert!(o.status.success(), "{}", text(&o));
    let lines: Vec<String> = std::fs::read_to_string(&csv).unwrap().lines().map(String::from).collect();
    assert_eq!(lines.len(), 3, "{lines:?}");
    assert!(lines[1].starts_with("1,") && lines[2].starts_with("2,"), "{lines:?}");
    // the trained model is usable by `segment --model`
    write_phantom(d.path(), "40");
    let out = d.path().join("y0.nii.gz");
    let o = segment_unet(d.path(), &out, &["-q", "--model", s(&model)]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(read_mask(&out).len(), 40 * 40 * 40);
}

#[cfg(feature = "unet")]
#[test]
fn randomised_phantoms_are_saved_once_and_trained_on_again_from_the_folder() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("cases");
    let tiny = ["-q", "train", "--steps", "1", "--epochs", "1", "--crop", "16", "--base", "2", "--val-fraction", "0.5"];
    let run = |extra: &[&str]| {
        let mut args = tiny.to_vec();
        args.extend_from_slice(extra);
        calcmesh(&args)
    };
    // seed 138: both phantoms drawn at ≈ 1.2 mm (fast), the first with a stent
    let first = ["--phantoms", "2", "--randomise", "--seed", "138", "--save-data", s(&data)];
    let o = run(&[&first[..], &["--out", s(&d.path().join("a.safetensors"))]].concat());
    assert!(o.status.success(), "{}", text(&o));
    let listing = |sub: &str| {
        let mut v: Vec<String> = std::fs::read_dir(data.join(sub))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into())
            .collect();
        v.sort();
        v
    };
    let images = listing("imagesTr");
    assert_eq!(images.len(), 2, "{images:?}");
    assert_eq!((listing("labelsTr").len(), listing("roisTr").len()), (2, 2));
    let before = std::fs::read(data.join("imagesTr").join(&images[0])).unwrap();
    // the folder is never written over: refused, naming it, and left as it was
    let o = run(&[&first[..], &["--out", s(&d.path().join("b.safetensors"))]].concat());
    assert!(!o.status.success());
    assert!(text(&o).contains("not empty") && text(&o).contains(s(&data)), "{}", text(&o));
    assert_eq!(std::fs::read(data.join("imagesTr").join(&images[0])).unwrap(), before);
    assert!(!d.path().join("b.safetensors").exists());
    // a later run reads the same cases back, with the domain augmentation per crop
    let out = d.path().join("c.safetensors");
    let o = run(&["--data", s(&data), "--augment", "domain", "--out", s(&out)]);
    assert!(o.status.success(), "{}", text(&o));
    let info = std::fs::read_to_string(out.with_extension("json")).unwrap();
    assert!(info.contains("\"steps\": 1"), "{info}");
}

#[cfg(feature = "unet")]
#[test]
fn missing_or_corrupt_model_is_an_error_naming_the_file() {
    let d = tempfile::tempdir().unwrap();
    write_phantom(d.path(), "32");
    let corrupt = d.path().join("corrupt.safetensors");
    std::fs::write(&corrupt, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}").unwrap();
    let missing = d.path().join("missing.safetensors");
    for model in [&corrupt, &missing] {
        let o = segment_unet(d.path(), &d.path().join("y0.nii.gz"), &["--model", s(model)]);
        let t = text(&o);
        assert_eq!(o.status.code(), Some(1), "{t}");
        assert!(t.contains(s(model)), "the error names {}: {t}", model.display());
        assert!(!t.contains("panicked"), "{t}");
        assert!(!d.path().join("y0.nii.gz").exists());
    }
}

#[cfg(feature = "unet")]
#[test]
fn run_config_selects_the_unet() {
    let d = tempfile::tempdir().unwrap();
    let ph = d.path().join("ph");
    write_phantom(&ph, "48");
    // a config naming a model that does not exist: the segment stage fails and names it
    let cfg = d.path().join("c.toml");
    let bad = d.path().join("nope.safetensors");
    std::fs::write(&cfg, format!("[segment]\nmethod = \"unet\"\nmodel = {:?}\n", s(&bad))).unwrap();
    let run = |out: &Path| {
        let (image, heart) = (ph.join("image.nii.gz"), ph.join("heart.inp"));
        calcmesh(&["-q", "run", "--image", s(&image), "--heart", s(&heart), "--config", s(&cfg), "--out", s(out)])
    };
    let o = run(&d.path().join("out"));
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("segment") && t.contains("nope.safetensors"), "{t}");
    // the built-in model: the run succeeds and its reports say the U-Net made y0
    std::fs::write(&cfg, "[segment]\nmethod = \"unet\"\n").unwrap();
    let out = d.path().join("out2");
    let o = run(&out);
    assert!(o.status.success(), "{}", text(&o));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let seg = &report["segment"];
    let segmenter = seg["segmenter"].as_str().unwrap_or_default();
    assert!(segmenter.starts_with("U-Net") && segmenter.contains("built in"), "{report}");
    assert!(seg["voxels"].as_u64().is_some_and(|v| v > 0) && seg["components"].as_u64().is_some_and(|c| c > 0));
    assert!(seg["threshold"].is_null(), "no threshold report for a U-Net run: {report}");
    assert!(report["inputs"]["segmenter"].as_str().is_some_and(|m| m.starts_with("U-Net")), "{report}");
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("segmented here (U-Net") && !html.contains("adaptive threshold"), "report.html");
}

#[cfg(not(feature = "unet"))]
#[test]
fn without_the_feature_unet_requests_give_the_rebuild_hint() {
    let d = tempfile::tempdir().unwrap();
    write_phantom(d.path(), "32");
    let o = segment_unet(d.path(), &d.path().join("y0.nii.gz"), &[]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("--features unet") && !t.contains("panicked"), "{t}");
    assert!(!d.path().join("y0.nii.gz").exists());
    let o = calcmesh(&["train", "--phantoms", "2", "--out", s(&d.path().join("m.safetensors"))]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("--features unet"), "{}", text(&o));
    // `run` with [segment] method = "unet": the segment stage fails with the same hint
    let cfg = d.path().join("c.toml");
    std::fs::write(&cfg, "[segment]\nmethod = \"unet\"\n").unwrap();
    let o = calcmesh(&[
        "-q",
        "run",
        "--image",
        s(&d.path().join("image.nii.gz")),
        "--heart",
        s(&d.path().join("heart.inp")),
        "--config",
        s(&cfg),
        "--out",
        s(&d.path().join("out")),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("segment") && t.contains("--features unet") && !t.contains("panicked"), "{t}");
}
