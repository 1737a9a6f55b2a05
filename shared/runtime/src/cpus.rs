//! Confining a process to the CPUs of its `[cpus]` entry.
//!
//! On a machine with few CPUs, where each daemon runs decides how long an
//! event hop of the loop takes: a daemon woken by a bus notification waits
//! for a CPU if the kernel queues it behind the notifier or behind another
//! daemon woken by the same message. On the 2-CPU VMs here, the DM writer
//! and the simulated bench's plant on one CPU and every other daemon on
//! the other halve the loop's software overhead (`BENCHMARKS.md`): the DM
//! writer always finds its CPU free when a reading releases a probe, and
//! the plant runs on it as soon as the writer blocks on the write.

use efc_config::CpuPlacement;
use rustix::process::Pid;
use rustix::thread::{CpuSet, sched_setaffinity};

/// Confines every thread of this process to `cpus`.
pub fn confine(cpus: &[usize]) -> std::io::Result<()> {
    let mut set = CpuSet::new();
    for &c in cpus {
        if c >= CpuSet::MAX_CPU {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("CPU {c} is beyond the kernel's CPU set"),
            ));
        }
        set.set(c);
    }
    let mut tids = Vec::new();
    for t in std::fs::read_dir("/proc/self/task")? {
        if let Some(tid) = t?
            .file_name()
            .to_str()
            .and_then(|s| s.parse::<i32>().ok())
            .and_then(Pid::from_raw)
        {
            tids.push(tid);
        }
    }
    // This thread too if /proc is not mounted (None: the calling thread).
    if tids.is_empty() {
        return Ok(sched_setaffinity(None, &set)?);
    }
    for tid in tids {
        match sched_setaffinity(Some(tid), &set) {
            // A thread that ended since the listing needs no placement.
            Ok(()) | Err(rustix::io::Errno::SRCH) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(())
}

/// Applies the `[cpus]` entry of process `name` (`efc-dm`, `efcctl`, …):
/// returns the set it now runs on, or `None` when it has no entry or the
/// machine refused the set (a CPU it lacks, a sandbox without the call),
/// which is logged: the process then runs where the kernel puts it.
pub fn place(name: &str, placement: &CpuPlacement) -> Option<Vec<usize>> {
    let cpus = placement.of(name)?;
    let key = name.strip_prefix("efc-").unwrap_or(name);
    match confine(cpus) {
        Ok(()) => {
            tracing::info!("{name} runs on CPUs {cpus:?} (cpus.{key})");
            Some(cpus.to_vec())
        }
        Err(e) => {
            tracing::warn!("cpus.{key} = {cpus:?}: {e}; running on any CPU");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPUs this thread may run on, from the kernel.
    fn allowed() -> Vec<usize> {
        let set = rustix::thread::sched_getaffinity(None).expect("getaffinity");
        (0..CpuSet::MAX_CPU).filter(|&c| set.is_set(c)).collect()
    }

    /// Confined to one of its CPUs, the process reports exactly that CPU;
    /// a placement naming a CPU the machine lacks is refused (`None`) and
    /// leaves the mask as it was; no entry changes nothing. The original
    /// mask is restored at the end.
    #[test]
    fn a_process_runs_on_its_cpus_and_a_missing_cpu_is_refused() {
        let all = allowed();
        let last = *all.last().expect("at least one CPU");
        let only_last = CpuPlacement {
            dm: Some(vec![last]),
            ..CpuPlacement::default()
        };
        assert_eq!(place("efc-dm", &only_last), Some(vec![last]));
        assert_eq!(allowed(), vec![last]);
        // No entry for the plant: nothing happens.
        assert_eq!(place("efc-plant", &only_last), None);
        assert_eq!(allowed(), vec![last]);
        // CPU 1023 exists on no machine here: refused, mask unchanged.
        let missing = CpuPlacement {
            plant: Some(vec![1023]),
            ..CpuPlacement::default()
        };
        assert_eq!(place("efc-plant", &missing), None);
        assert_eq!(allowed(), vec![last]);
        confine(&all).expect("restore");
        assert_eq!(allowed(), all);
    }
}
