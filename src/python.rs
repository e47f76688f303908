//! Finding and running the project's Python (the simulator side: MetaWorld,
//! MuJoCo). Subcommands that need the simulator run `python -m pvrkit_collect`
//! from the project's virtual environment.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};

use crate::{Error, Result};

/// Environment variable that names the Python interpreter to use.
pub const PYTHON_ENV: &str = "PVRKIT_PYTHON";

/// The interpreter of the project's virtual environment: `$PVRKIT_PYTHON`, else
/// the `.venv/bin/python` next to (or above) the running binary, else the one
/// under the current directory.
pub fn interpreter() -> Result<PathBuf> {
    if let Some(explicit) = std::env::var_os(PYTHON_ENV) {
        return Ok(PathBuf::from(explicit));
    }
    let mut searched = Vec::new();
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(Path::to_path_buf));
    let starts = exe_dir.into_iter().chain(std::env::current_dir().ok());
    for start in starts {
        for dir in start.ancestors() {
            // The binary installed into the venv itself: .venv/bin/pvrkit.
            let beside = dir.join("python");
            if dir.ends_with(".venv/bin") && beside.exists() {
                return Ok(beside);
            }
            let candidate = dir.join(".venv/bin/python");
            if candidate.exists() {
                return Ok(candidate);
            }
            searched.push(candidate);
        }
    }
    Err(Error::External {
        program: "python".into(),
        reason: format!(
            "no pvrkit virtual environment found (looked for {}); run the README's set-up \
             (scripts/setup.sh) or set {PYTHON_ENV}",
            searched
                .first()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| ".venv/bin/python".into())
        ),
    })
}

/// The exit code a subcommand passes on from a finished `python -m
/// pvrkit_collect` (`what` it was, e.g. "the Python recorder"): its own exit
/// status (1 for one out of range), or an error if a signal killed it.
pub fn exit_code(status: ExitStatus, what: &str) -> Result<u8> {
    match status.code() {
        Some(code) => Ok(u8::try_from(code).unwrap_or(1)),
        None => Err(Error::External {
            program: "python -m pvrkit_collect".into(),
            reason: format!("{what} was killed by a signal ({status})"),
        }),
    }
}

/// Set for every Python pvrkit runs: this binary's version, which the
/// recorder writes into each episode (`pvrkit_version`).
pub const VERSION_ENV: &str = "PVRKIT_VERSION";

/// `python -m pvrkit_collect <args>`, with the environment every run gets.
fn collect_command(python: &Path, args: &[String]) -> Command {
    let mut command = Command::new(python);
    command
        .arg("-m")
        .arg("pvrkit_collect")
        .args(args)
        .env(VERSION_ENV, env!("CARGO_PKG_VERSION"));
    if let Some((key, value)) = crate::parent::child_env() {
        command.env(key, value);
    }
    command
}

/// Runs `python -m pvrkit_collect <args>` with the inherited terminal and
/// returns its exit status.
pub fn run_collect(args: &[String], envs: &[(&str, &Path)]) -> Result<ExitStatus> {
    let python = interpreter()?;
    let mut command = collect_command(&python, args);
    for (key, value) in envs {
        command.env(key, value);
    }
    command.status().map_err(|source| Error::External {
        program: python.display().to_string(),
        reason: format!("could not start the Python recorder: {source}"),
    })
}

/// Runs `python -m pvrkit_collect <args>` for its JSON answer on stdout
/// (stderr inherited); `what` names the question in errors.
pub fn ask_collect(args: &[String], what: &str) -> Result<serde_json::Value> {
    let python = interpreter()?;
    let output = collect_command(&python, args)
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|source| Error::External {
            program: python.display().to_string(),
            reason: format!("could not start Python to ask for {what}: {source}"),
        })?;
    let failed = |reason: String| Error::External {
        program: format!("python -m pvrkit_collect {}", args.join(" ")),
        reason,
    };
    if !output.status.success() {
        return Err(failed(format!(
            "asked for {what}, it exited with {} (its errors are above)",
            output.status
        )));
    }
    serde_json::from_slice(&output.stdout).map_err(|error| {
        failed(format!(
            "asked for {what}, it printed no JSON ({error}): {}",
            String::from_utf8_lossy(&output.stdout).trim()
        ))
    })
}
