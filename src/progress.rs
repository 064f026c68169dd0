//! Progress for people: periodic log lines with rate and ETA for long work (the evaluation's
//! experiments, renders of many views), and the `1h02m03s` durations they and the trainer print.
//! It imports nothing of the crate, so every stage may use it.

use std::time::Instant;

/// `1h02m03s`-style durations for ETAs.
pub fn format_duration(seconds: f64) -> String {
    if !seconds.is_finite() {
        return "?".into();
    }
    let s = seconds.round() as u64;
    match (s / 3600, s / 60 % 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m{s:02}s"),
        (h, m, s) => format!("{h}h{m:02}m{s:02}s"),
    }
}

/// Seconds between two progress lines (the last line is always written).
const LINE_EVERY_SECONDS: f64 = 10.0;

/// Progress lines `<what> done/total (rate/s, ETA …)`, at most one every
/// [`LINE_EVERY_SECONDS`] and one when the work is done.
#[derive(Debug)]
pub struct ProgressLog {
    what: &'static str,
    total: usize,
    started: Instant,
    last: Instant,
}

impl ProgressLog {
    /// Starts the clock on `total` units of `what` (for example `"reaching: meshes"`).
    pub fn new(what: &'static str, total: usize) -> Self {
        let now = Instant::now();
        Self {
            what,
            total,
            started: now,
            last: now,
        }
    }

    /// Reports `done` units finished; logs a line when one is due.
    pub fn tick(&mut self, done: usize) {
        if self.last.elapsed().as_secs_f64() < LINE_EVERY_SECONDS && done < self.total {
            return;
        }
        self.last = Instant::now();
        let elapsed = self.started.elapsed().as_secs_f64();
        let rate = done as f64 / elapsed.max(1e-9);
        let eta = self.total.saturating_sub(done) as f64 / rate.max(1e-9);
        tracing::info!(
            "{} {done}/{} ({rate:.2}/s, ETA {})",
            self.what,
            self.total,
            format_duration(eta)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_as_hours_minutes_seconds() {
        assert_eq!(format_duration(59.4), "59s");
        assert_eq!(format_duration(61.0), "1m01s");
        assert_eq!(format_duration(3723.0), "1h02m03s");
        assert_eq!(format_duration(f64::INFINITY), "?");
    }
}
