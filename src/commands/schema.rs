//! `pvrkit schema`: export the compiled protobuf schemas.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum SchemaCommand {
    /// Write the FileDescriptorSet of pvrkit's schemas (`pvrkit.Step`,
    /// `foxglove.RawImage`) compiled from `schemas/*.proto`.
    Export {
        /// Output file (binary FileDescriptorSet).
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(command: SchemaCommand) -> anyhow::Result<ExitCode> {
    match command {
        SchemaCommand::Export { out } => {
            std::fs::write(&out, pvrkit::proto::DESCRIPTOR_SET)
                .with_context(|| format!("writing {}", out.display()))?;
            Ok(ExitCode::SUCCESS)
        }
    }
}
