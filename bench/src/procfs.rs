//! The server process's CPU time and resident memory, and this process's own CPU time, from
//! Linux `/proc` (with `--server-pid`): what a client can observe without touching the
//! server's internals.

/// USER_HZ, the unit of `/proc/*/stat` times: 100 on every Linux architecture we run on.
const CLOCK_TICKS_PER_S: f64 = 100.0;

/// User + system CPU time of a process, seconds.
pub(crate) fn proc_cpu_s(pid: &str) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may contain spaces; fields after it are plain.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / CLOCK_TICKS_PER_S)
}

/// A `/proc/PID/status` field in kB, as MB.
pub(crate) fn proc_status_mb(pid: u32, field: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}
