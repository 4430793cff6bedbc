//! The `calcmesh train` / `calcmesh segment --method unet` commands before they are wired into
//! the CLI: this example compiles `crates/calcmesh/src/unet_cmd.rs` itself.
//!
//! ```text
//! cargo run -p calcmesh-unet --release --example train -- train --phantoms 40 --epochs 20 --out m.safetensors
//! cargo run -p calcmesh-unet --release --example train -- segment --image ct.nii.gz --heart heart.vtu \
//!     --model m.safetensors --out y0.nii.gz
//! ```

#[path = "../../calcmesh/src/unet_cmd.rs"]
#[allow(dead_code)]
mod unet_cmd;

use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
struct Cli {
    /// No progress output.
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Subcommand)]
enum Command {
    /// Train a U-Net.
    Train(unet_cmd::TrainArgs),
    /// Segment a CTA with a U-Net.
    Segment {
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        heart: PathBuf,
        /// Model file (default: the shipped phantom model).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Train(args) => unet_cmd::train(&args, cli.quiet),
        Command::Segment { image, heart, model, out } => unet_cmd::segment_unet(&image, &heart, model.as_deref(), &out),
    }
}
