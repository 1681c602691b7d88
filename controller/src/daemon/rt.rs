#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

//! Real-time set-up and timing primitives (Linux): memory locking, SCHED_FIFO, CPU
//! affinity, absolute-time sleeps, per-thread page-fault counts. Each set-up call returns
//! an error naming what failed and the OS error, so the caller can be loud about it.

use std::sync::Arc;

/// CLOCK_MONOTONIC now, ns.
pub fn now_ns() -> u64 {
    shm_types::ipc::monotonic_ns()
}

/// A real-time set-up call that failed. Clone (the set-up outcome goes to the loop thread
/// and into the run summary): the OS error is shared through an `Arc`.
#[derive(Debug, Clone, thiserror::Error)]
pub enum RtError {
    #[error("mlockall(MCL_CURRENT|MCL_FUTURE) failed")]
    LockMemory(#[source] Arc<std::io::Error>),
    #[error("SCHED_FIFO priority {priority} failed")]
    Fifo {
        priority: u32,
        #[source]
        source: Arc<std::io::Error>,
    },
    #[error("SCHED_FIFO priority {priority} not in effect (policy {policy}, priority {got})")]
    FifoNotInEffect {
        priority: u32,
        policy: i32,
        got: i32,
    },
    #[error("CPU {cpu} is beyond CPU_SETSIZE")]
    CpuBeyondSetSize { cpu: usize },
    #[error("CPU affinity {cpus:?} failed")]
    Affinity {
        cpus: Vec<usize>,
        #[source]
        source: Arc<std::io::Error>,
    },
}

/// An error and its sources on one line, joined by ": " (for logs and the health detail,
/// which are not printed through anyhow).
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cause = c.source();
    }
    s
}

/// The OS error of a failed call: `rc` itself when positive (pthread calls return it),
/// else errno.
fn os_err(rc: i32) -> Arc<std::io::Error> {
    Arc::new(if rc > 0 {
        std::io::Error::from_raw_os_error(rc)
    } else {
        std::io::Error::last_os_error()
    })
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
pub fn lock_memory() -> Result<(), RtError> {
    // SAFETY: plain syscall with constant flags.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(RtError::LockMemory(os_err(rc)))
    }
}

/// SCHED_FIFO at `priority` for the calling thread.
pub fn set_fifo(priority: u32) -> Result<(), RtError> {
    let param = libc::sched_param {
        sched_priority: priority as i32,
    };
    // SAFETY: pthread_self is the calling thread; param is a valid sched_param.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc != 0 {
        return Err(RtError::Fifo {
            priority,
            source: os_err(rc),
        });
    }
    // Verify: a loop that silently ran on the normal scheduler is the failure to avoid.
    let mut policy = 0;
    let mut got = libc::sched_param { sched_priority: 0 };
    // SAFETY: valid out-pointers.
    let rc = unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut got) };
    if rc != 0 || policy != libc::SCHED_FIFO || got.sched_priority != priority as i32 {
        return Err(RtError::FifoNotInEffect {
            priority,
            policy,
            got: got.sched_priority,
        });
    }
    Ok(())
}

/// Pins the calling thread to `cpus`.
pub fn set_affinity(cpus: &[usize]) -> Result<(), RtError> {
    // SAFETY: cpu_set_t is plain data; CPU_ZERO/CPU_SET write within it.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus {
        if c >= libc::CPU_SETSIZE as usize {
            return Err(RtError::CpuBeyondSetSize { cpu: c });
        }
        // SAFETY: c < CPU_SETSIZE.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: 0 = calling thread; set is a valid cpu_set_t of the given size.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        Ok(())
    } else {
        Err(RtError::Affinity {
            cpus: cpus.to_vec(),
            source: os_err(rc),
        })
    }
}

/// Touches `bytes` of stack so that later cycles do not fault it in.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    let mut buf = [0u8; CHUNK];
    for b in buf.iter_mut().step_by(4096) {
        // SAFETY: writing into a live local array.
        unsafe { std::ptr::write_volatile(b, 1) };
    }
    std::hint::black_box(&buf);
    if bytes > CHUNK {
        prefault_stack(bytes - CHUNK);
    }
}

/// Sleeps until CLOCK_MONOTONIC reaches `deadline_ns` (absolute; re-issued on EINTR).
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: valid timespec; remaining-time pointer unused with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Page faults (minor, major) of the calling thread.
pub fn thread_faults() -> (u64, u64) {
    rusage(libc::RUSAGE_THREAD)
}

/// Page faults (minor, major) of the process.
pub fn process_faults() -> (u64, u64) {
    rusage(libc::RUSAGE_SELF)
}

fn rusage(who: i32) -> (u64, u64) {
    // SAFETY: rusage is plain data, getrusage writes into it.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: valid out-pointer.
    unsafe { libc::getrusage(who, &mut ru) };
    (ru.ru_minflt as u64, ru.ru_majflt as u64)
}

/// Next wake-up after a cycle that ended at `end_ns` whose period started at `next_ns`:
/// `next + period`, or, on overrun, the first period start after `end_ns` (skip-ahead,
/// never catch-up). Returns (next wake-up, skipped periods).
pub fn next_deadline(next_ns: u64, period_ns: u64, end_ns: u64) -> (u64, u64) {
    let mut n = next_ns.saturating_add(period_ns);
    if n > end_ns || period_ns == 0 {
        return (n, 0);
    }
    let behind = end_ns - n;
    let skipped = behind / period_ns + 1;
    n = n.saturating_add(skipped.saturating_mul(period_ns));
    (n, skipped)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skip_ahead_counts_skipped_periods() {
        // On time: next period, nothing skipped.
        assert_eq!(next_deadline(1000, 100, 1050), (1100, 0));
        // Ends exactly at the next period start: that start has passed, skip it.
        assert_eq!(next_deadline(1000, 100, 1100), (1200, 1));
        // A 350-unit overrun: periods at 1100, 1200, 1300 are gone; wake at 1400.
        assert_eq!(next_deadline(1000, 100, 1350), (1400, 3));
    }

    #[test]
    fn absolute_sleep_does_not_wake_early() {
        let t0 = now_ns();
        sleep_until(t0 + 2_000_000);
        assert!(now_ns() >= t0 + 2_000_000);
    }
}
