//! The real-time loop's machinery: absolute deadlines on CLOCK_MONOTONIC
//! (`clock_nanosleep` with TIMER_ABSTIME — never work-then-sleep), overruns
//! skipped to the next future deadline (never run back to back to catch up),
//! fixed-size histograms of period error and compute time, and the thread's
//! real-time setup (SCHED_FIFO, mlockall, CPU affinity, a pre-faulted stack)
//! with a one-line warning for each part the system does not permit.

use nix::sys::time::TimeSpec;
use nix::time::{ClockId, ClockNanosleepFlags, clock_gettime, clock_nanosleep};

/// CLOCK_MONOTONIC now, ns.
pub fn now_ns() -> u64 {
    let t = clock_gettime(ClockId::CLOCK_MONOTONIC).expect("CLOCK_MONOTONIC is always there");
    t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_ns` (absolute: a late wake-up does
/// not push the next deadline).
pub fn sleep_until(t_ns: u64) {
    let ts = TimeSpec::new((t_ns / 1_000_000_000) as _, (t_ns % 1_000_000_000) as _);
    loop {
        match clock_nanosleep(ClockId::CLOCK_MONOTONIC, ClockNanosleepFlags::TIMER_ABSTIME, &ts) {
            Err(nix::errno::Errno::EINTR) => continue,
            _ => return,
        }
    }
}

/// Counts of values in 1 µs buckets up to 10 ms, and above; min/max kept exactly.
#[derive(Debug, Clone)]
pub struct Histogram {
    buckets: Box<[u64; Self::BUCKETS]>,
    over: u64,
    count: u64,
    max_ns: u64,
    sum_ns: u128,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { buckets: Box::new([0; Self::BUCKETS]), over: 0, count: 0, max_ns: 0, sum_ns: 0 }
    }
}

impl Histogram {
    const BUCKETS: usize = 10_000;

    /// Records one value (ns). No allocation.
    pub fn record(&mut self, ns: u64) {
        let us = (ns / 1000) as usize;
        if us < Self::BUCKETS {
            self.buckets[us] += 1;
        } else {
            self.over += 1;
        }
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += ns as u128;
    }

    #[cfg(test)]
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The value below which a fraction `p` of the records fall, µs (bucket
    /// resolution; `None` when empty).
    pub fn percentile_us(&self, p: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let want = ((p * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (us, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= want {
                // (the bucket's upper edge, but never above the largest value seen)
                return Some((us as f64 + 1.0).min(self.max_us()));
            }
        }
        Some(self.max_ns as f64 / 1000.0)
    }

    /// Each non-empty 1 µs bucket's lower edge (µs) and count, then the values beyond the last bucket.
    pub fn iter_us(&self) -> impl Iterator<Item = (f64, u64)> + '_ {
        self.buckets.iter().enumerate().filter(|(_, n)| **n > 0).map(|(us, &n)| (us as f64, n)).chain((self.over > 0).then_some((Self::BUCKETS as f64, self.over)))
    }

    pub fn max_us(&self) -> f64 {
        self.max_ns as f64 / 1000.0
    }

    pub fn mean_us(&self) -> f64 {
        if self.count == 0 { 0.0 } else { self.sum_ns as f64 / self.count as f64 / 1000.0 }
    }

    pub fn to_json(&self) -> serde_json::Value {
        let p = |x| self.percentile_us(x).map_or(serde_json::Value::Null, serde_json::Value::from);
        serde_json::json!({ "count": self.count, "p50_us": p(0.5), "p99_us": p(0.99), "p999_us": p(0.999), "max_us": self.max_us(), "mean_us": self.mean_us() })
    }
}

/// The loop's timing.
#[derive(Debug, Clone, Default)]
pub struct LoopStats {
    pub cycles: u64,
    /// Cycles that ended after the next cycle's deadline.
    pub overruns: u64,
    /// Periods skipped to get back onto a future deadline.
    pub skipped_periods: u64,
    /// Longest run of periods lost in a row to overruns.
    pub worst_overrun_streak: u64,
    streak: u64,
    /// Wake-up time minus deadline.
    pub period_error: Histogram,
    /// From wake-up to the end of the cycle's work.
    pub compute: Histogram,
}

impl LoopStats {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "cycles": self.cycles,
            "overruns": self.overruns,
            "skipped_periods": self.skipped_periods,
            "worst_overrun_streak": self.worst_overrun_streak,
            "period_error": self.period_error.to_json(),
            "compute": self.compute.to_json(),
        })
    }
}

/// Absolute deadlines every `period_ns`.
#[derive(Debug, Clone)]
pub struct Deadlines {
    pub period_ns: u64,
    next_ns: u64,
    pub stats: LoopStats,
    woke_ns: u64,
}

impl Deadlines {
    /// The first deadline one period from now.
    pub fn start(period_ns: u64) -> Self {
        Deadlines { period_ns, next_ns: now_ns() + period_ns, stats: LoopStats::default(), woke_ns: 0 }
    }

    /// Sleeps to the next deadline; returns the deadline it woke for (the
    /// cycle's nominal start).
    pub fn wait(&mut self) -> u64 {
        sleep_until(self.next_ns);
        let now = now_ns();
        self.woke_ns = now;
        self.stats.period_error.record(now.saturating_sub(self.next_ns));
        self.next_ns
    }

    /// Ends the cycle begun by the last [`Deadlines::wait`]: records its compute
    /// time, and if it ran past the next deadline counts an overrun and moves on
    /// to the first deadline still in the future.
    pub fn end_cycle(&mut self) -> u64 {
        let now = now_ns();
        self.stats.cycles += 1;
        self.stats.compute.record(now.saturating_sub(self.woke_ns));
        let due = self.next_ns + self.period_ns;
        if now > due {
            self.stats.overruns += 1;
            let behind = (now - due) / self.period_ns + 1;
            // the streak counts periods lost in a row: one long stall is a long streak
            self.stats.streak += behind;
            self.stats.worst_overrun_streak = self.stats.worst_overrun_streak.max(self.stats.streak);
            self.stats.skipped_periods += behind;
            self.next_ns = due + behind * self.period_ns;
        } else {
            self.stats.streak = 0;
            self.next_ns = due;
        }
        self.stats.streak
    }
}

/// What real-time setup to try for the calling thread.
#[derive(Debug, Clone, Copy)]
pub struct RtSetup {
    /// SCHED_FIFO priority (1–99), if any.
    pub fifo_priority: Option<u8>,
    /// Pin to this CPU, if any.
    pub cpu: Option<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub lock_memory: bool,
}

/// Sets the calling thread up for real time as far as permitted; returns one
/// warning line per part that was not, and what was.
pub fn prepare_thread(setup: &RtSetup) -> (Vec<String>, Vec<String>) {
    let (mut warnings, mut done) = (Vec::new(), Vec::new());
    if setup.lock_memory {
        use nix::sys::mman::{MlockAllFlags, mlockall};
        match mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
            Ok(()) => done.push("memory locked (mlockall)".to_string()),
            Err(e) => warnings.push(format!("warning: mlockall failed ({e}): page faults can stall the loop (needs CAP_IPC_LOCK or a memlock limit)")),
        }
    }
    // touch a stack region now so the loop never faults it in
    prefault_stack();
    if let Some(cpu) = setup.cpu {
        use nix::sched::{CpuSet, sched_setaffinity};
        use nix::unistd::Pid;
        let mut set = CpuSet::new();
        match set.set(cpu).and_then(|_| sched_setaffinity(Pid::from_raw(0), &set)) {
            Ok(()) => done.push(format!("pinned to CPU {cpu}")),
            Err(e) => warnings.push(format!("warning: cannot pin the loop to CPU {cpu} ({e})")),
        }
    }
    if let Some(p) = setup.fifo_priority {
        use thread_priority::{RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy, set_thread_priority_and_policy, thread_native_id};
        let prio = ThreadPriorityValue::try_from(p.clamp(1, 99)).map(ThreadPriority::Crossplatform);
        let r = prio
            .map_err(|e| e.to_string())
            .and_then(|prio| set_thread_priority_and_policy(thread_native_id(), prio, ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo)).map_err(|e| format!("{e:?}")));
        match r {
            Ok(()) => done.push(format!("SCHED_FIFO priority {p}")),
            Err(e) => warnings.push(format!("warning: SCHED_FIFO priority {p} not permitted ({e}): the loop runs at normal priority (needs CAP_SYS_NICE or an rtprio limit)")),
        }
    }
    (warnings, done)
}

#[inline(never)]
fn prefault_stack() {
    let mut stack = [0u8; 256 * 1024];
    // SAFETY-free: volatile-ish touch through black_box keeps the writes
    for i in (0..stack.len()).step_by(4096) {
        stack[i] = 1;
    }
    std::hint::black_box(&stack);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_histogram() {
        let mut h = Histogram::default();
        for us in 0..1000u64 {
            h.record(us * 1000 + 500);
        }
        h.record(50_000_000);
        assert_eq!(h.count(), 1001);
        assert_eq!(h.percentile_us(0.5), Some(501.0));
        assert_eq!(h.percentile_us(0.99), Some(991.0));
        assert!((h.max_us() - 50_000.0).abs() < 1e-9);
    }

    #[test]
    fn an_overrun_skips_to_the_next_future_deadline() {
        let mut d = Deadlines::start(1_000_000);
        let t0 = d.wait();
        std::thread::sleep(std::time::Duration::from_micros(3_500));
        assert!(d.end_cycle() >= 3, "a streak of the periods lost");
        assert_eq!(d.stats.overruns, 1);
        assert!(d.stats.skipped_periods >= 3, "{}", d.stats.skipped_periods);
        let t1 = d.wait();
        // the next deadline is on the period grid, in the future of the late cycle's end
        assert_eq!((t1 - t0) % 1_000_000, 0);
        assert!(t1 - t0 >= 4_000_000, "{}", t1 - t0);
        d.end_cycle();
        let t2 = d.wait();
        // no back-to-back catch-up: the next deadline is a whole period (or more, if this
        // test thread itself was late) after, on the grid
        assert!(t2 - t1 >= 1_000_000 && (t2 - t1).is_multiple_of(1_000_000), "{}", t2 - t1);
    }
}
