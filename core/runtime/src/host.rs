//! The services the runtime offers plugins ([`HostV1`]): logging and a
//! parallel-for on the runtime's own thread pool, so that `--threads N`
//! means N threads in total, plugins included.

use std::ffi::c_void;

use abi_stable::std_types::RStr;
use mesoflow_abi::{HostV1, LogLevel, TaskFn};
use rayon::prelude::*;

extern "C" fn log(level: LogLevel, msg: RStr<'_>) {
    use std::io::Write;
    // Never panic here (eprintln! does on a closed stderr): this is called
    // from plugin code through extern "C".
    let _ = std::panic::catch_unwind(|| {
        let prefix = match level {
            LogLevel::Info => "mesoflow",
            LogLevel::Warn => "warning",
        };
        let _ = writeln!(std::io::stderr().lock(), "{prefix}: {msg}");
    });
}

struct SharedPtr(*const c_void);
// SAFETY: the plugin guarantees that `data` may be shared across the tasks
// of one parallel_for (each task writes disjoint outputs).
unsafe impl Sync for SharedPtr {}
unsafe impl Send for SharedPtr {}

impl SharedPtr {
    fn get(&self) -> *const c_void {
        self.0
    }
}

extern "C" fn parallel_for(n_tasks: usize, task: TaskFn, data: *const c_void) {
    let data = SharedPtr(data);
    // Runs on the pool the caller is in: the runtime's (see run.rs).
    (0..n_tasks).into_par_iter().for_each(|i| (task.func)(data.get(), i));
}

/// The host services for a runtime running `n_threads` threads.
pub fn host(n_threads: usize) -> HostV1 {
    HostV1 {
        n_threads,
        log,
        parallel_for,
    }
}

/// Minor page faults of this process so far (`/proc/self/stat` field 10):
/// each is a fresh page the kernel maps and zeroes, the cost of memory
/// allocated and returned within a step.
pub fn minor_faults() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name, which is in parentheses.
    let rest = &stat[stat.rfind(')')? + 2..];
    rest.split_whitespace().nth(7)?.parse().ok()
}

/// A size line of this process's `/proc/self/status` (`VmRSS`: resident
/// now, `VmHWM`: the peak resident set), in bytes; `None` where the file
/// or the line is missing (not Linux).
pub fn resident_bytes(key: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.split(':').next() == Some(key))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
