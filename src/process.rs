//! Whether the writer of a file still runs, from what the file records of
//! it: a lock's holder text and a temp file's name both give its pid and
//! host (a temp file's name also when the process started, which a pid alone
//! does not tell apart from a later process given the same pid).

/// This machine's name (for lock holders, temp file names and timing records).
pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|name| name.trim().to_string())
        .unwrap_or_else(|_| "unknown-host".into())
}

/// This machine's CPU, as timing records name it: `/proc/cpuinfo`'s model
/// name with its family and model numbers (which tell AMD's Zen generations
/// apart where the name is only "AMD EPYC"), and its AVX-512 support.
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|line| line.split(':').next().is_some_and(|key| key.trim() == name))
            .and_then(|line| line.split_once(':'))
            .map(|(_, value)| value.trim().to_string())
            .unwrap_or_default()
    };
    let avx512 = field("flags").split_whitespace().any(|f| f == "avx512f");
    format!(
        "{} (family {}, model {}, {})",
        field("model name"),
        field("cpu family"),
        field("model"),
        if avx512 { "AVX-512" } else { "no AVX-512" }
    )
}

/// The CPU time (user + system, seconds) of this process so far, and of its
/// children that have ended and been waited for.
pub fn cpu_seconds() -> (f64, f64) {
    let of = |who| {
        // SAFETY: getrusage only writes the struct it is given.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        if unsafe { libc::getrusage(who, &mut usage) } != 0 {
            return 0.0;
        }
        let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        seconds(usage.ru_utime) + seconds(usage.ru_stime)
    };
    (of(libc::RUSAGE_SELF), of(libc::RUSAGE_CHILDREN))
}

/// The fields of `/proc/<pid>/stat` after the command name (which is in
/// parentheses and may hold spaces): the state first, the start time 20th.
fn stat_fields(pid: u32) -> Option<Vec<String>> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let (_, rest) = stat.rsplit_once(')')?;
    Some(rest.split_whitespace().map(String::from).collect())
}

/// When process `pid` of this host started, in clock ticks since boot.
pub fn start_ticks(pid: u32) -> Option<u64> {
    stat_fields(pid)?.get(19)?.parse().ok()
}

/// Whether process `pid` of this host runs, and, given `started` (its
/// [`start_ticks`]), is the process that started then rather than a later one
/// with the pid reused. A zombie does not run: it is dead, holds no file,
/// and waits only for its parent (or, orphaned, for an init that may never
/// reap it) to read its exit status.
pub fn runs(pid: u32, started: Option<u64>) -> bool {
    let Some(fields) = stat_fields(pid) else {
        return false;
    };
    let alive = !matches!(fields.first().map(String::as_str), Some("Z" | "X"));
    let same = match started {
        Some(started) => fields.get(19).and_then(|t| t.parse().ok()) == Some(started),
        None => true,
    };
    alive && same
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_runs_and_a_reused_pid_does_not_count() {
        let pid = std::process::id();
        let started = start_ticks(pid).expect("this process's start");
        assert!(runs(pid, None) && runs(pid, Some(started)));
        assert!(
            !runs(pid, Some(started + 1)),
            "another start: another process"
        );
        assert!(!runs(4_000_000_000, None));
    }
}
