//! Dying with the parent process, where asked: a Ray task runs `pvrkit` as a
//! subprocess, and when Ray kills that task's worker (a cancelled or retried
//! task, a lost node) the `pvrkit` under it must not live on, still writing
//! and holding its locks. The task sets [`ENV`] to its own pid; `pvrkit`
//! then asks Linux for SIGKILL when its parent dies (`PR_SET_PDEATHSIG`)
//! and passes the request on to the Python it starts, under its own pid.

/// Environment variable: the pid of the parent to die with.
pub const ENV: &str = "PVRKIT_DIE_WITH_PARENT";

/// Follows the parent named in [`ENV`], if set: SIGKILL when it dies, and an
/// immediate exit if it has died already (before the request could be made).
pub fn follow() {
    let Some(parent) = std::env::var(ENV).ok().and_then(|v| v.parse::<i32>().ok()) else {
        return;
    };
    #[cfg(target_os = "linux")]
    {
        // SAFETY: prctl with PR_SET_PDEATHSIG takes a signal number and
        // touches no memory; getppid cannot fail.
        let (set, current) = unsafe {
            (
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong),
                libc::getppid(),
            )
        };
        if set == 0 && current != parent {
            eprintln!("error: the process that started pvrkit ({parent}) has exited");
            std::process::exit(1);
        }
    }
}

/// The environment a child should get: this process as the parent to die
/// with, where this process follows one itself.
pub fn child_env() -> Option<(&'static str, String)> {
    std::env::var_os(ENV).map(|_| (ENV, std::process::id().to_string()))
}
