//! `calcmesh deck`: a simulation deck for a mesh calcmesh wrote (the same deck `run
//! --deck` writes), from the `[deck]`, `[mesh.parts]` and `[mesh.assemble]` tables of a
//! configuration.

use crate::mesh_cmd::{checked_config, Config};
use anyhow::{Context, Result};
use calcmesh_pipeline::deck::{write_deck, Deck, DeckFormat, DeckSummary};
use std::path::{Path, PathBuf};

/// Arguments of `calcmesh deck`.
#[derive(Clone, Debug, clap::Args)]
pub struct DeckArgs {
    /// The mesh, e.g. the calcified.inp of a run (any mesh format is read; the deck
    /// includes an .inp).
    #[arg(long)]
    pub mesh: PathBuf,
    /// The configuration: [deck] (materials, pressure, increments), [mesh.parts] and
    /// [mesh.assemble] (e.g. the config.toml of the run).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The solver: calculix or abaqus (default: [deck] format, or calculix when that is
    /// "none").
    #[arg(long, value_name = "SOLVER", value_parser = ["calculix", "abaqus"])]
    pub solver: Option<String>,
    /// The deck to write (default: simulation.inp next to the mesh).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The deck for `mesh`, which the deck includes as `include`.
pub fn deck_for(mesh: &calcmesh_mesh::VolumeMesh, include: &str, format: DeckFormat, config: &Config) -> Result<Deck> {
    let d = write_deck(mesh, include, format, &config.deck, &config.mesh.parts, &config.mesh.assemble)
        .context("writing the simulation deck")?;
    Ok(d)
}

/// One line saying what the deck holds.
pub fn summary_line(s: &DeckSummary) -> String {
    let sections: Vec<String> = s.sections.iter().map(|(set, _, n)| format!("{set} {n}")).collect();
    format!(
        "deck: sections {}; DECK_INLET {} nodes, DECK_OUTLET {} nodes; DECK_PRESSURE {} faces",
        sections.join(", "),
        s.inlet.len(),
        s.outlet.len(),
        s.pressure_faces.len()
    )
}

/// `calcmesh deck`.
pub fn run(a: &DeckArgs, max_memory: Option<&str>, quiet: bool) -> Result<()> {
    let config = checked_config(a.config.as_deref(), None, max_memory)?;
    let format = match (a.solver.as_deref(), config.deck.format) {
        (Some(s), _) => crate::mesh_cmd::deck_format(s),
        (None, DeckFormat::None) => DeckFormat::Calculix,
        (None, f) => f,
    };
    let out = a.out.clone().unwrap_or_else(|| a.mesh.with_file_name(crate::job::DECK_FILE));
    crate::job::check_output(&out, &[("mesh", Some(&a.mesh)), ("configuration", a.config.as_deref())])?;
    let limits = crate::mesh_cmd::read_limits(&config.limits, max_memory)?;
    let mesh = calcmesh_io::mesh_io::read_mesh_with(&a.mesh, &limits).context("reading the mesh")?;
    let deck = deck_for(&mesh, &include_path(&a.mesh, &out)?, format, &config)?;
    calcmesh_io::atomic::write_atomic(&out, |w| w.write_all(deck.text.as_bytes()))
        .with_context(|| format!("writing {}", out.display()))?;
    if !quiet {
        println!("{}", summary_line(&deck.summary));
        println!("deck written to {}", out.display());
    }
    Ok(())
}

/// The mesh as the deck's `*INCLUDE` names it: its file name when both are in one
/// folder, else its absolute path.
fn include_path(mesh: &Path, deck: &Path) -> Result<String> {
    let parent = |p: &Path| {
        let d = p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
        d.canonicalize().with_context(|| format!("the folder of {}", p.display()))
    };
    let name = mesh.file_name().with_context(|| format!("{} names no file", mesh.display()))?;
    let path = if parent(mesh)? == parent(deck)? { PathBuf::from(name) } else { parent(mesh)?.join(name) };
    let text = path.to_str().with_context(|| format!("{} is not UTF-8", path.display()))?.to_string();
    anyhow::ensure!(!text.contains(','), "{text}: a path with a comma cannot be *INCLUDEd; move the mesh");
    Ok(text)
}
