//! `calcmesh`: the command-line tool. Thin glue over the library crates: it parses
//! arguments, calls the library, prints and maps errors to exit codes. No geometry here.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

mod convert;
mod inspect;
mod logging;

/// Calcified heart meshes from cardiac CTA (the C-MAC method).
#[derive(Parser, Debug)]
#[command(name = "calcmesh", version, about, long_about = None, after_help = EXAMPLES)]
struct Cli {
    /// More log output (-v: debug, -vv: trace).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Only errors.
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

const EXAMPLES: &str = "Examples:
  calcmesh demo                              # built-in phantom through the whole pipeline
  calcmesh inspect heart.inp                 # counts, sets, surface checks, quality
  calcmesh convert heart.inp heart.vtu       # any mesh format to any";

#[derive(Subcommand, Debug)]
enum Command {
    /// Describe an image (dims, spacing, affine, orientation, value range), a mesh
    /// (counts, cell kinds, sets, bounding box, boundary-surface checks, quality) or a
    /// surface.
    Inspect {
        /// .nii/.nii.gz/.nrrd/.mha image, .inp/.vtu/.vtk/.msh mesh or .stl/.obj/.ply surface.
        file: PathBuf,
    },
    /// Convert a mesh between .inp, .vtu, .vtk and .msh (ids and sets kept), or a mesh or
    /// surface to .stl/.obj/.ply.
    Convert {
        /// Input file.
        input: PathBuf,
        /// Output file; the format follows its extension.
        output: PathBuf,
    },
    /// Run the built-in phantom through every stage that exists; outputs in a folder.
    Demo {
        /// Output folder.
        #[arg(long, default_value = "calcmesh-demo")]
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    logging::init(cli.verbose, cli.quiet);
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Inspect { file } => inspect::inspect(&file)?,
        Command::Convert { input, output } => convert::convert(&input, &output)?,
        Command::Demo { out } => {
            std::fs::create_dir_all(&out)?;
            println!("calcmesh demo: the pipeline stages are not built yet; nothing was run.");
            println!("outputs would be in {}", out.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
