//! How much CPU time the machine itself withholds, as a reference for a latency run on it: one thread per
//! core reads the monotonic clock in a tight loop, and a gap between two reads longer than `--gap-us` is
//! time the thread was off its CPU. With every core busy nothing in the guest should take a core away for
//! long, so on a VM such gaps are mostly the host running something else on our vCPU. A latency target of
//! 2 ms at p99 cannot hold where 1 % of the time is spent in stalls longer than that.
use std::time::{Duration, Instant};

#[derive(clap::Args, Clone)]
pub struct Args {
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Spinning threads (default: one per core, so every core is busy).
    #[arg(long)]
    threads: Option<usize>,
    /// A gap between two clock reads longer than this counts as a stall.
    #[arg(long, default_value_t = 1000)]
    gap_us: u64,
}

/// The stalls one thread saw.
#[derive(Debug, Default, Clone, PartialEq)]
struct Stalls {
    count: usize,
    /// Of them, how many were longer than 2 ms (the p99 target of `scripts/load.sh`).
    over_2ms: usize,
    longest: Duration,
    /// The time inside stalls.
    lost: Duration,
}

impl Stalls {
    fn add(&mut self, gap: Duration, threshold: Duration) {
        if gap <= threshold {
            return;
        }
        self.count += 1;
        self.over_2ms += usize::from(gap > Duration::from_millis(2));
        self.longest = self.longest.max(gap);
        self.lost += gap;
    }
}

fn spin(until: Instant, threshold: Duration) -> Stalls {
    let mut stalls = Stalls::default();
    let mut last = Instant::now();
    while last < until {
        let now = Instant::now();
        stalls.add(now - last, threshold);
        last = now;
    }
    stalls
}

/// One line: the stalls per thread and the share of the run's core time they took.
fn summary(per_thread: &[Stalls], run: Duration, threshold: Duration) -> String {
    let join =
        |f: &dyn Fn(&Stalls) -> String| per_thread.iter().map(f).collect::<Vec<_>>().join(" / ");
    let lost: Duration = per_thread.iter().map(|s| s.lost).sum();
    let share = 100.0 * lost.as_secs_f64() / (run.as_secs_f64() * per_thread.len() as f64);
    format!(
        "Machine stalls ({} threads spinning {:.1} s, gaps > {} ms): per thread {} stalls, {} of them > 2 ms, \
         longest {} ms; {share:.2} % of core time lost",
        per_thread.len(),
        run.as_secs_f64(),
        threshold.as_secs_f64() * 1e3,
        join(&|s| s.count.to_string()),
        join(&|s| s.over_2ms.to_string()),
        join(&|s| format!("{:.1}", s.longest.as_secs_f64() * 1e3)),
    )
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    anyhow::ensure!(threads > 0, "--threads must be at least 1");
    anyhow::ensure!(
        args.seconds > 0.0 && args.seconds <= 600.0,
        "--seconds must be in (0, 600]"
    );
    let threshold = Duration::from_micros(args.gap_us);
    let run = Duration::from_secs_f64(args.seconds);
    let until = Instant::now() + run;
    let per_thread = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| s.spawn(move || spin(until, threshold)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a spinning thread panicked"))
            .collect::<Vec<_>>()
    });
    println!("{}", summary(&per_thread, run, threshold));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_gaps_over_the_threshold_count() {
        let ms = Duration::from_millis;
        let mut s = Stalls::default();
        for gap in [
            Duration::from_micros(3),
            ms(1),
            ms(1) + Duration::from_micros(1),
            ms(5),
            ms(2),
        ] {
            s.add(gap, ms(1));
        }
        assert_eq!(s.count, 3);
        assert_eq!(s.over_2ms, 1);
        assert_eq!(s.longest, ms(5));
        assert_eq!(s.lost, ms(8) + Duration::from_micros(1));
    }

    #[test]
    fn the_summary_reports_each_thread_and_the_lost_share() {
        let ms = Duration::from_millis;
        let a = Stalls {
            count: 2,
            over_2ms: 1,
            longest: ms(30),
            lost: ms(40),
        };
        let line = summary(&[a, Stalls::default()], Duration::from_secs(2), ms(1));
        assert!(line.contains("2 threads spinning 2.0 s"), "{line}");
        assert!(
            line.contains("per thread 2 / 0 stalls, 1 / 0 of them > 2 ms, longest 30.0 / 0.0 ms"),
            "{line}"
        );
        // 40 ms of 2 x 2 s of core time.
        assert!(line.ends_with("1.00 % of core time lost"), "{line}");
    }
}
