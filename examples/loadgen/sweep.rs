//! Latency against offered load: paced runs (`http-rate`) at a list of rates, each rate first against a
//! static reference endpoint (`GET /healthz`) and then against `POST /v1/action`. A tail both endpoints
//! share belongs to the machine and the HTTP stack; only what `/v1/action` adds belongs to the handler.
use std::net::SocketAddr;
use std::path::PathBuf;

use cac_serve::plot::Series;

use crate::http_rate::{self, Paced};
use crate::stats::Latencies;

#[derive(clap::Args, Clone)]
pub struct Args {
    /// Server address (loopback), e.g. 127.0.0.1:8080.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// `POST /v1/action` bodies, one per line (`loadgen bodies`).
    #[arg(long)]
    bodies: PathBuf,
    /// Offered rates in requests per second, comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    rates: Vec<f64>,
    /// The static endpoint each rate is measured on first.
    #[arg(long, default_value = "/healthz")]
    reference: String,
    #[arg(long, default_value_t = http_rate::DEFAULT_CONNECTIONS)]
    connections: usize,
    /// Seconds per run (two runs per rate).
    #[arg(long, default_value_t = 5)]
    seconds: u64,
    /// Writes a PNG of p50 and p99 against the offered rate, for both endpoints (log latency axis).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Sends each `POST /v1/action` with `x-request-deadline` this many ms after its scheduled time; the
    /// table then counts the server's 429 refusals and gives the answered requests' percentiles apart.
    #[arg(long)]
    deadline_ms: Option<u64>,
    /// With `--deadline-ms`: the client gives up unsent what can no longer make its deadline
    /// (`http-rate --drop-late`).
    #[arg(long, requires = "deadline_ms")]
    drop_late: bool,
}

/// Both endpoints at one offered rate.
struct Point {
    rate: f64,
    reference: Paced,
    action: Paced,
    /// `/v1/action` was sent with deadlines.
    deadlines: bool,
}

fn triple(l: &Latencies) -> String {
    format!("{:.3} / {:.3} / {:.3}", l.ms(50.0), l.ms(99.0), l.ms(99.9))
}

/// One Markdown table row: the rate, each endpoint's p50 / p99 / p99.9, the generator's longest gap
/// between two passes in each run (a tail as long as it is the machine's, not the server's), and the
/// failed requests; with deadlines, `/v1/action`'s answered requests' percentiles, its refusals and their p99.
fn row(p: &Point) -> String {
    let gap = |r: &Paced| r.longest_gap.as_secs_f64() * 1e3;
    let mut row = format!(
        "| {:.0} | {} | {} | {:.1} / {:.1} | {} |",
        p.rate,
        triple(&p.reference.latency),
        triple(&p.action.latency),
        gap(&p.reference),
        gap(&p.action),
        p.reference.failed + p.action.failed
    );
    if p.deadlines {
        let a = &p.action;
        let scheduled = (a.ok + a.refused + a.failed + a.dropped).max(1) as f64;
        row += &format!(
            " {} | {} ({:.1} %) | {:.3} | {} ({:.1} %) | {:.0} |",
            triple(&a.answered),
            a.refused,
            100.0 * a.refused as f64 / scheduled,
            a.refusals.ms(99.0),
            a.dropped,
            100.0 * a.dropped as f64 / scheduled,
            a.ok as f64 / a.wall.as_secs_f64()
        );
    }
    row
}

/// p50 and p99 of each endpoint against the offered rate.
fn series(points: &[Point], reference: &str) -> Vec<Series> {
    let endpoint = |name: String, pick: fn(&Point) -> &Latencies| {
        [50.0, 99.0].map(|q| {
            Series::new(
                format!("{name} p{q:.0} (ms)"),
                points.iter().map(|p| (p.rate, pick(p).ms(q))).collect(),
            )
        })
    };
    let reference = endpoint(format!("GET {reference}"), |p| &p.reference.latency);
    let action = endpoint("POST /v1/action".into(), |p| &p.action.latency);
    reference.into_iter().chain(action).collect()
}

pub fn run(args: Args) -> anyhow::Result<()> {
    sweep(&args).map(|_| ())
}

/// Runs the sweep, printing each rate's row as it is done; the points measured.
fn sweep(args: &Args) -> anyhow::Result<Vec<Point>> {
    anyhow::ensure!(
        args.rates.iter().all(|r| *r > 0.0),
        "every rate must be positive"
    );
    let (extra, rule) = match args.deadline_ms {
        Some(ms) => (
            format!(
                " /v1/action answered p50 / p99 / p99.9 ms | refused past the {ms} ms deadline | refusal p99 ms | \
                 dropped unsent by the client | answered req/s |"
            ),
            " --- | --- | --- | --- | --- |",
        ),
        None => (String::new(), ""),
    };
    println!(
        "| offered req/s | GET {} p50 / p99 / p99.9 ms | POST /v1/action p50 / p99 / p99.9 ms | \
         generator's longest gap, ms | failed |{extra}",
        args.reference
    );
    println!("| --- | --- | --- | --- | --- |{rule}");
    let paced = |path: &str, bodies: Option<PathBuf>, rate, deadline_ms| {
        let run = http_rate::Args::new(args.addr, path, bodies, rate)
            .connections(args.connections)
            .seconds(args.seconds)
            .deadline_ms(deadline_ms)
            .drop_late(args.drop_late && deadline_ms.is_some());
        http_rate::measure(&run)
    };
    let mut points = Vec::new();
    for &rate in &args.rates {
        let point = Point {
            rate,
            reference: paced(&args.reference, None, rate, None)?,
            action: paced(
                "/v1/action",
                Some(args.bodies.clone()),
                rate,
                args.deadline_ms,
            )?,
            deadlines: args.deadline_ms.is_some(),
        };
        println!("{}", row(&point));
        points.push(point);
    }
    if let Some(path) = &args.plot {
        let title = format!(
            "Latency against offered rate ({} connections, {} s a run)",
            args.connections, args.seconds
        );
        let axes = cac_serve::plot::Axes {
            title: &title,
            x: "offered rate (requests/s)",
            y: "latency (ms, log scale)",
        };
        cac_serve::plot::line_chart_log_y(path, &axes, &series(&points, &args.reference))?;
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn paced(latency_us: Vec<u32>, failed: usize, gap_ms: u64) -> Paced {
        Paced {
            ok: latency_us.len(),
            failed,
            refused: 0,
            dropped: 0,
            drops: Latencies::new(vec![]),
            answered: Latencies::new(latency_us.clone()),
            refusals: Latencies::new(vec![]),
            latency: Latencies::new(latency_us),
            dispatch: Latencies::new(vec![]),
            late_passes: 0,
            longest_gap: Duration::from_millis(gap_ms),
            wall: Duration::from_secs(1),
            cpu: Duration::ZERO,
        }
    }

    fn point() -> Point {
        Point {
            rate: 5000.0,
            reference: paced((1..=1000).collect(), 1, 4),
            action: paced((1..=1000).map(|u| u * 2).collect(), 2, 44),
            deadlines: false,
        }
    }

    #[test]
    fn a_row_holds_both_endpoints_percentiles_and_the_failures() {
        assert_eq!(
            row(&point()),
            "| 5000 | 0.500 / 0.990 / 0.999 | 1.000 / 1.980 / 1.998 | 4.0 / 44.0 | 3 |"
        );
    }

    #[test]
    fn the_plot_has_p50_and_p99_of_each_endpoint_against_the_rate() {
        let s = series(&[point()], "/healthz");
        let names: Vec<_> = s.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "GET /healthz p50 (ms)",
                "GET /healthz p99 (ms)",
                "POST /v1/action p50 (ms)",
                "POST /v1/action p99 (ms)"
            ]
        );
        assert_eq!(s[3].points, vec![(5000.0, 1.98)]);
    }

    #[test]
    fn with_deadlines_a_row_adds_the_answered_percentiles_and_the_refusals() {
        let mut p = point();
        p.deadlines = true;
        p.action.refused = 10;
        p.action.refusals = Latencies::new(vec![300; 10]);
        p.action.dropped = 988;
        assert_eq!(
            row(&p),
            "| 5000 | 0.500 / 0.990 / 0.999 | 1.000 / 1.980 / 1.998 | 4.0 / 44.0 | 3 | \
             1.000 / 1.980 / 1.998 | 10 (0.5 %) | 0.300 | 988 (49.4 %) | 1000 |"
        );
    }

    #[test]
    fn a_sweep_runs_both_endpoints_at_each_rate_and_draws_them() {
        let dir = tempfile::tempdir().unwrap();
        let bodies = dir.path().join("bodies.jsonl");
        std::fs::write(&bodies, "{\"lat\":22.5}\n").unwrap();
        let plot = dir.path().join("sweep.png");
        let args = Args {
            addr: crate::test_server::serve(200),
            bodies,
            rates: vec![500.0, 1000.0],
            reference: "/healthz".into(),
            connections: 4,
            seconds: 1,
            plot: Some(plot.clone()),
            deadline_ms: None,
            drop_late: false,
        };
        let points = sweep(&args).unwrap();
        let answered = |p: &Point| {
            (
                p.rate,
                p.reference.ok,
                p.action.ok,
                p.reference.failed + p.action.failed,
            )
        };
        let answered: Vec<_> = points.iter().map(answered).collect();
        assert_eq!(answered, [(500.0, 500, 500, 0), (1000.0, 1000, 1000, 0)]);
        assert!(std::fs::metadata(&plot).unwrap().len() > 100);
        let refused = Args {
            rates: vec![500.0, 0.0],
            ..args
        };
        assert!(sweep(&refused).is_err());
    }
}
