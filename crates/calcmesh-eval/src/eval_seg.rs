//! `calcmesh eval-seg`: the paper's Table 1 columns (Dice, HD95, CD, CD_heart, false
//! positives on empty targets) for each segmenter, without and with post-processing, over
//! a phantom cohort.
//!
//! Cohort: phantom `i` (0-based) has seed `seed_base + i`, preset `none, mild, moderate,
//! severe, default` cycled (`i mod 5`; `none` gives the empty targets) and the artefact
//! flags (streaks + motion) on for odd `i` — so every preset is seen with and without
//! artefacts.
//!
//! Per case and segmenter: `y0` is compared with the phantom's truth on the image grid;
//! with post-processing, `y_ca2 = postprocess(y0)` (3× grid) is compared with the truth on
//! the 3× grid. CD_heart is measured to the heart mesh's boundary surface. Means (± SD)
//! are over the non-empty targets for Dice, HD95, CD and CD_heart (distances only where
//! both masks are non-empty; the count of cases without them is reported) and over the
//! empty targets for the false positives. A target is non-empty when the truth on the
//! image grid is (a voxel ≥ 50 % calcium), empty when the phantom has no calcium at all;
//! a phantom with only sub-voxel calcium (small `mild` nodules) is in neither mean, and
//! the tables count such cases. The same split holds for both rows of a segmenter.
//!
//! A segmenter is a [`Segmenter`]: a name and a function from a phantom to a mask on its
//! image grid: the adaptive threshold ([`threshold_segmenter`], the `[segment]` table of
//! `--config`), and in a CLI built with the `unet` feature the U-Net (`--model`, default the
//! built-in phantom model) run inside the heart mesh's box. Post-processing uses the
//! `[postprocess]` table of `--config`.

use anyhow::{Context, Result};
use calcmesh_mesh::spatial::TriangleBvh;
use calcmesh_mesh::topology::boundary_surface;
use calcmesh_mesh::Volume;
use calcmesh_phantom::{generate, Phantom, PhantomParams, Preset};
use calcmesh_pipeline::config::Config;
use calcmesh_pipeline::parts::PartMap;
use calcmesh_pipeline::postprocess::{postprocess, PostprocessParams};
use calcmesh_pipeline::seg_metrics::{dice, evaluate, SegMetrics};
use calcmesh_pipeline::segment::{threshold, ThresholdParams};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `calcmesh eval-seg` (a build with the U-Net adds `--model`).
#[derive(Clone, Debug, clap::Args)]
pub struct EvalSegArgs {
    /// Number of generated phantoms (presets none, mild, moderate, severe, default cycled;
    /// streaks + motion on every second one).
    #[arg(long, default_value_t = 30)]
    pub phantoms: usize,
    /// First phantom seed.
    #[arg(long, default_value_t = 1000)]
    pub seed_base: u64,
    /// Image voxels along each axis of the phantoms (1.25 mm spacing).
    #[arg(long, default_value_t = 128)]
    pub size: usize,
    /// Output folder for cases.csv, summary.csv and summary.json.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Configuration (TOML, as for `calcmesh run --config`): the threshold segmenter's
    /// `[segment]` fields and `[postprocess]`; defaults otherwise.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// The segmentation function of a [`Segmenter`].
pub type SegmentFn = Box<dyn Fn(&Phantom) -> Result<Volume<u8>>>;

/// A segmenter under evaluation: `run` maps a phantom to a binary mask on its image grid.
pub struct Segmenter {
    /// Name in the tables.
    pub name: &'static str,
    /// The segmentation.
    pub run: SegmentFn,
}

/// The adaptive threshold with `params` (the `[segment]` table), named `threshold`: the
/// first row of every table, so other segmenters are read against it.
pub fn threshold_segmenter(params: ThresholdParams) -> Segmenter {
    Segmenter {
        name: "threshold",
        run: Box::new(move |p: &Phantom| Ok(threshold(&p.image, &p.heart, &PartMap::default(), &params)?.y0)),
    }
}

/// One row of cases.csv.
#[derive(Clone, Debug, Serialize)]
pub struct CaseRow {
    /// Segmenter name.
    pub segmenter: String,
    /// With post-processing.
    pub post: bool,
    /// Phantom seed.
    pub seed: u64,
    /// Phantom preset.
    pub preset: String,
    /// Streaks + motion on.
    pub artefacts: bool,
    /// `nonempty` (calcium on the image grid), `empty` (no calcium at all) or `subvoxel`
    /// (calcium, but no image voxel ≥ 50 % calcium: left out of the means).
    pub target: &'static str,
    /// The metrics (`dice` etc.; `None` where undefined).
    pub metrics: SegMetrics,
    /// Dice against the 3× truth on the post-processing's 3× grid: of `y0` upsampled
    /// (nearest) for the row without post-processing, of `y_ca2` for the row with it — the
    /// same grid for both, so the difference is what post-processing does.
    pub dice_fine: f64,
    /// Seconds of the segmenter (and of the post-processing, for `post`).
    pub seconds: f64,
}

/// Mean and SD of the defined values, and how many there were.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MeanSd {
    /// Mean (NaN when `n` = 0).
    pub mean: f64,
    /// Sample SD (0 for one value).
    pub sd: f64,
    /// Values averaged.
    pub n: usize,
}

impl MeanSd {
    fn of(v: &[f64]) -> MeanSd {
        let n = v.len();
        if n == 0 {
            return MeanSd { mean: f64::NAN, sd: f64::NAN, n };
        }
        let mean = v.iter().sum::<f64>() / n as f64;
        let sd = if n > 1 { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
        MeanSd { mean, sd, n }
    }

    fn cell(&self, digits: usize) -> String {
        if self.n == 0 {
            "—".into()
        } else {
            format!("{:.*} ± {:.*}", digits, self.mean, digits, self.sd)
        }
    }
}

/// One row of the summary table.
#[derive(Clone, Debug, Serialize)]
pub struct SummaryRow {
    /// Segmenter name.
    pub segmenter: String,
    /// With post-processing.
    pub post: bool,
    /// `all`, `artefacts off` or `artefacts on`.
    pub subset: String,
    /// Non-empty targets.
    pub nonempty: usize,
    /// Empty targets.
    pub empty: usize,
    /// Cases whose calcium fills no image voxel to 50 % (in neither mean).
    pub subvoxel: usize,
    /// Dice over the non-empty targets.
    pub dice: MeanSd,
    /// Dice on the 3× grid (see [`CaseRow::dice_fine`]).
    pub dice_fine: MeanSd,
    /// HD95 (mm) over the non-empty targets with a non-empty prediction.
    pub hd95: MeanSd,
    /// CD (mm), same cases.
    pub cd: MeanSd,
    /// CD_heart (mm), same cases.
    pub cd_heart: MeanSd,
    /// Non-empty targets whose prediction was empty (no distances).
    pub missed: usize,
    /// False-positive voxels over the empty targets.
    pub false_positives: MeanSd,
    /// Mean seconds per case.
    pub seconds: f64,
}

fn summarise(rows: &[&CaseRow], segmenter: &str, post: bool, subset: &str) -> SummaryRow {
    let ne: Vec<&&CaseRow> = rows.iter().filter(|r| r.target == "nonempty").collect();
    let em: Vec<&&CaseRow> = rows.iter().filter(|r| r.target == "empty").collect();
    let pick =
        |f: &dyn Fn(&SegMetrics) -> Option<f64>| -> Vec<f64> { ne.iter().filter_map(|r| f(&r.metrics)).collect() };
    SummaryRow {
        segmenter: segmenter.to_string(),
        post,
        subset: subset.to_string(),
        nonempty: ne.len(),
        empty: em.len(),
        dice: MeanSd::of(&pick(&|m| Some(m.dice))),
        dice_fine: MeanSd::of(&ne.iter().map(|r| r.dice_fine).collect::<Vec<_>>()),
        hd95: MeanSd::of(&pick(&|m| m.hd95)),
        cd: MeanSd::of(&pick(&|m| m.cd)),
        cd_heart: MeanSd::of(&pick(&|m| m.cd_heart)),
        missed: ne.iter().filter(|r| r.metrics.pred_voxels == 0).count(),
        false_positives: MeanSd::of(&em.iter().map(|r| r.metrics.pred_voxels as f64).collect::<Vec<_>>()),
        subvoxel: rows.iter().filter(|r| r.target == "subvoxel").count(),
        seconds: rows.iter().map(|r| r.seconds).sum::<f64>() / rows.len().max(1) as f64,
    }
}

/// The cohort's phantom parameters, in order.
pub fn cohort(args: &EvalSegArgs) -> Vec<PhantomParams> {
    (0..args.phantoms)
        .map(|i| PhantomParams {
            seed: args.seed_base + i as u64,
            preset: Preset::ALL[i % Preset::ALL.len()],
            size: args.size,
            streaks: i % 2 == 1,
            motion: i % 2 == 1,
            ..Default::default()
        })
        .collect()
}

/// Segments and post-processes every phantom of the cohort with every segmenter: two
/// rows per case and segmenter (without, with post-processing), in cohort order.
fn case_rows(
    args: &EvalSegArgs,
    post_params: &PostprocessParams,
    segs: &[Segmenter],
    quiet: bool,
) -> Result<Vec<CaseRow>> {
    let mut cases: Vec<CaseRow> = Vec::new();
    for params in cohort(args) {
        let label =
            format!("seed {} {} artefacts {}", params.seed, params.preset, if params.streaks { "on" } else { "off" });
        let p = generate(&params).with_context(|| format!("phantom {label}"))?;
        let bvh = TriangleBvh::new(&boundary_surface(&p.heart, |_| true));
        let target = if p.truth.data.iter().any(|&v| v != 0) {
            "nonempty"
        } else if p.truth_fine.data.iter().all(|&v| v == 0) {
            "empty"
        } else {
            "subvoxel"
        };
        for s in segs {
            let t = Instant::now();
            let y0 = (s.run)(&p).with_context(|| format!("{} on phantom {label}", s.name))?;
            let t_seg = t.elapsed().as_secs_f64();
            let m0 = evaluate(&y0, &p.truth, Some(&bvh))?;
            let t = Instant::now();
            let post = postprocess(&y0, &p.heart, &PartMap::default(), post_params)
                .with_context(|| format!("post-processing the {} segmentation of phantom {label}", s.name))?;
            let t_post = t.elapsed().as_secs_f64();
            let m1 = evaluate(&post.y_ca2, &p.truth_fine, Some(&bvh))?;
            let y = &post.y_ca2;
            let d0_fine = dice(&y0.resample_nearest(y.dims, *y.affine()), &p.truth_fine)?;
            if !quiet {
                eprintln!(
                    "{label}: {} Dice {:.3} → {:.3} post ({} → {} voxels, truth {}), {:.2} + {:.2} s",
                    s.name, m0.dice, m1.dice, m0.pred_voxels, m1.pred_voxels, m0.truth_voxels, t_seg, t_post
                );
            }
            let d1_fine = m1.dice;
            for (post, metrics, dice_fine, seconds) in
                [(false, m0, d0_fine, t_seg), (true, m1, d1_fine, t_seg + t_post)]
            {
                cases.push(CaseRow {
                    segmenter: s.name.to_string(),
                    post,
                    seed: params.seed,
                    preset: params.preset.name().to_string(),
                    artefacts: params.streaks,
                    target,
                    metrics,
                    dice_fine,
                    seconds,
                });
            }
        }
    }
    Ok(cases)
}

/// Runs the evaluation of `segs` (in table order) with `config`'s `[postprocess]`.
pub fn run(args: &EvalSegArgs, config: &Config, segs: &[Segmenter], quiet: bool) -> Result<()> {
    anyhow::ensure!(args.phantoms > 0, "--phantoms must be at least 1");
    let t0 = Instant::now();
    let cases = case_rows(args, &config.postprocess.params, segs, quiet)?;
    let mut summary = Vec::new();
    for s in segs {
        for post in [false, true] {
            let rows: Vec<&CaseRow> = cases.iter().filter(|r| r.segmenter == s.name && r.post == post).collect();
            summary.push(summarise(&rows, s.name, post, "all"));
            for art in [false, true] {
                let sub: Vec<&CaseRow> = rows.iter().copied().filter(|r| r.artefacts == art).collect();
                summary.push(summarise(&sub, s.name, post, if art { "artefacts on" } else { "artefacts off" }));
            }
        }
    }
    print!("{}", markdown(&summary, args, t0.elapsed().as_secs_f64()));
    if let Some(dir) = &args.out {
        write_outputs(dir, &cases, &summary)?;
        println!("\ncases.csv, summary.csv and summary.json in {}", dir.display());
    }
    Ok(())
}

/// The Markdown tables: Table 1's columns over the whole cohort, then split by artefacts.
pub fn markdown(summary: &[SummaryRow], args: &EvalSegArgs, seconds: f64) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "## Segmentation (paper Table 1 columns): {} phantoms, seeds {}–{}, {}³ at 1.25 mm, presets cycled, streaks + motion on every second phantom ({:.0} s)\n\n",
        args.phantoms,
        args.seed_base,
        args.seed_base + args.phantoms as u64 - 1,
        args.size,
        seconds
    ));
    let header = "| Segmenter | Post | Cases (non-empty / empty / sub-voxel) | Dice ↑ | HD95 (mm) ↓ | CD (mm) ↓ | CD_heart (mm) ↓ | Missed | False pos (vx) ↓ | Dice on the 3× grid ↑ |\n|---|---|---|---|---|---|---|---|---|---|\n";
    let row = |r: &SummaryRow| {
        format!(
            "| {} | {} | {} / {} / {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.segmenter,
            if r.post { "✓" } else { "✗" },
            r.nonempty,
            r.empty,
            r.subvoxel,
            r.dice.cell(3),
            r.hd95.cell(3),
            r.cd.cell(3),
            r.cd_heart.cell(3),
            r.missed,
            r.false_positives.cell(1),
            r.dice_fine.cell(3)
        )
    };
    s.push_str(header);
    for r in summary.iter().filter(|r| r.subset == "all") {
        s.push_str(&row(r));
    }
    s.push_str("\nBy artefacts (streaks + motion):\n\n");
    s.push_str(&header.replacen("| Segmenter |", "| Segmenter | Artefacts |", 1).replacen("|---|", "|---|---|", 1));
    for r in summary.iter().filter(|r| r.subset != "all") {
        let line = row(r);
        let art = if r.subset == "artefacts on" { "on" } else { "off" };
        s.push_str(&line.replacen(&format!("| {} |", r.segmenter), &format!("| {} | {} |", r.segmenter, art), 1));
    }
    s.push_str("\nMeans ± SD over the non-empty targets (distances over those with a non-empty prediction; Missed: non-empty targets predicted empty) and over the empty targets (false positives: predicted voxels on a phantom without calcium); sub-voxel: phantoms whose calcium fills no image voxel to 50 %, in neither mean. Post ✓: y0 → postprocess → y_ca2 against the 3× truth. Dice on the 3× grid: y0 upsampled (✗) or y_ca2 (✓) against the 3× truth, so both rows are on one grid (an image-resolution mask loses Dice to the finer truth by resolution alone).\n");
    s
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.4}")).unwrap_or_default()
}

fn write_outputs(dir: &std::path::Path, cases: &[CaseRow], summary: &[SummaryRow]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    calcmesh_io::atomic::write_atomic(&dir.join("cases.csv"), |w| {
        writeln!(w, "segmenter,post,seed,preset,artefacts,target,pred_voxels,truth_voxels,dice,dice_fine,hd95_mm,cd_mm,cd_heart_mm,false_positive_voxels,seconds")?;
        for r in cases {
            let m = &r.metrics;
            writeln!(
                w,
                "{},{},{},{},{},{},{},{},{:.4},{:.4},{},{},{},{},{:.3}",
                r.segmenter,
                r.post,
                r.seed,
                r.preset,
                r.artefacts,
                r.target,
                m.pred_voxels,
                m.truth_voxels,
                m.dice,
                r.dice_fine,
                opt(m.hd95),
                opt(m.cd),
                opt(m.cd_heart),
                if r.target == "empty" { m.pred_voxels.to_string() } else { String::new() },
                r.seconds
            )?;
        }
        Ok(())
    })?;
    calcmesh_io::atomic::write_atomic(&dir.join("summary.csv"), |w| {
        writeln!(w, "segmenter,post,subset,nonempty,empty,subvoxel,dice_mean,dice_sd,dice_fine_mean,dice_fine_sd,hd95_mean,hd95_sd,cd_mean,cd_sd,cd_heart_mean,cd_heart_sd,missed,false_pos_mean,false_pos_sd,seconds")?;
        for r in summary {
            let ms = |m: &MeanSd| if m.n == 0 { ",".to_string() } else { format!("{:.4},{:.4}", m.mean, m.sd) };
            writeln!(
                w,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{:.3}",
                r.segmenter,
                r.post,
                r.subset,
                r.nonempty,
                r.empty,
                r.subvoxel,
                ms(&r.dice),
                ms(&r.dice_fine),
                ms(&r.hd95),
                ms(&r.cd),
                ms(&r.cd_heart),
                r.missed,
                ms(&r.false_positives),
                r.seconds
            )?;
        }
        Ok(())
    })?;
    let json = serde_json::to_string_pretty(&serde_json::json!({ "summary": summary, "cases": cases }))?;
    calcmesh_io::atomic::write_atomic(&dir.join("summary.json"), |w| w.write_all(json.as_bytes()))?;
    Ok(())
}
