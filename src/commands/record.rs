//! `pvrkit record`: MetaWorld expert rollouts into an MCAP archive.
//!
//! The simulator lives in Python, so this command checks nothing itself beyond
//! argument types: it hands the parsed options to `python -m pvrkit_collect
//! record` together with the schemas compiled into this binary, and returns the
//! recorder's exit code.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, ValueEnum};
use pvrkit::defaults;

#[derive(Clone, Copy, ValueEnum)]
pub enum RenderQuality {
    /// MetaWorld's own settings (shadows, 4x MSAA).
    Default,
    /// No shadows, no MSAA: several times faster on a CPU renderer.
    Fast,
}

#[derive(Args)]
pub struct RecordArgs {
    /// Archive directory to write (created if missing; complete episodes already
    /// there are kept and skipped).
    #[arg(long)]
    pub out: PathBuf,
    /// Comma-separated MetaWorld v3 task names, without `-v3` [default: the
    /// paper's ten tasks].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Successful expert demonstrations per task in `train` (seeds 0, 1, ...).
    #[arg(long, default_value_t = defaults::TRAIN_EPISODES)]
    pub train_episodes: u32,
    /// Held-out episodes per task in `test` (seeds from 1000000).
    #[arg(long, default_value_t = defaults::TEST_EPISODES)]
    pub test_episodes: u32,
    /// Comma-separated camera names; `corner*` cameras are flipped upright.
    #[arg(long, value_delimiter = ',', default_value = defaults::CAMERA)]
    pub cameras: Vec<String>,
    /// Square image size in pixels.
    #[arg(long, default_value_t = defaults::IMAGE_SIZE)]
    pub image_size: u32,
    /// Step budget per episode.
    #[arg(long, default_value_t = defaults::MAX_STEPS)]
    pub max_steps: u32,
    /// Steps to keep recording after the first success.
    #[arg(long, default_value_t = defaults::POST_SUCCESS_STEPS)]
    pub post_success_steps: u32,
    /// Put failed expert episodes in `train` instead of `failed`.
    #[arg(long)]
    pub keep_failed: bool,
    /// Render quality, recorded in each episode's metadata.
    #[arg(long, value_enum, default_value = defaults::RENDER)]
    pub render: RenderQuality,
    /// Worker processes [default: one per core].
    #[arg(long)]
    pub workers: Option<u32>,
}

impl RecordArgs {
    /// The recorder's command line (`python -m pvrkit_collect record ...`).
    fn to_collect_args(&self, descriptor_set: &std::path::Path) -> Vec<String> {
        let mut args = vec![
            "record".to_string(),
            "--out".into(),
            self.out.display().to_string(),
            "--train-episodes".into(),
            self.train_episodes.to_string(),
            "--test-episodes".into(),
            self.test_episodes.to_string(),
            "--cameras".into(),
            self.cameras.join(","),
            "--image-size".into(),
            self.image_size.to_string(),
            "--max-steps".into(),
            self.max_steps.to_string(),
            "--post-success-steps".into(),
            self.post_success_steps.to_string(),
            "--render".into(),
            match self.render {
                RenderQuality::Default => "default".into(),
                RenderQuality::Fast => "fast".into(),
            },
            "--descriptor-set".into(),
            descriptor_set.display().to_string(),
        ];
        args.push("--tasks".into());
        args.push(if self.tasks.is_empty() {
            defaults::TASKS.join(",")
        } else {
            self.tasks.join(",")
        });
        if self.keep_failed {
            args.push("--keep-failed".into());
        }
        if let Some(workers) = self.workers {
            args.push("--workers".into());
            args.push(workers.to_string());
        }
        args
    }
}

pub fn run(args: RecordArgs) -> anyhow::Result<ExitCode> {
    let descriptor_file = pvrkit::proto::descriptor_set_file()?;
    let status = pvrkit::python::run_collect(&args.to_collect_args(descriptor_file.path()), &[])?;
    Ok(ExitCode::from(pvrkit::python::exit_code(
        status,
        "the Python recorder",
    )?))
}
