//! Open-loop HTTP load at a fixed rate, for latency at a given throughput: `POST`s of JSON bodies (or
//! `GET`s, for a reference endpoint such as `/healthz`) over keep-alive HTTP/1.1 connections, from one
//! thread that wakes once per tick.
//!
//! Why not oha's `-q`: oha paces with a tokio timer per request, and tokio timers tick in whole
//! milliseconds, so its requests leave in bursts of rate/1000 each millisecond.
//! Why not a tokio/hyper client: it wakes on every response, and on this 2-core VM each wake-up is a
//! context switch that costs about as much as the server's work for the request; such a client took
//! 0.55 cores at 20k req/s of the two it shares with the server, and its own lag was most of the tail.
//!
//! Here the thread sleeps to the next tick (`--tick-us`, 100 us), then in one pass reads every response
//! that arrived (one `epoll_wait` with a zero timeout) and writes the requests now due to idle
//! connections. Every latency runs from the request's scheduled time to the tick at which its response
//! was seen: a send delayed by a busy generator or by no idle connection counts against the result (no
//! coordinated omission), and a latency is over-stated by at most one tick, never under-stated.
use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use mio::net::TcpStream;
use mio::{Events, Interest, Poll, Token};

use crate::stats::Latencies;

pub const DEFAULT_CONNECTIONS: usize = 64;
const DEFAULT_SECONDS: u64 = 10;
const DEFAULT_TICK_US: u64 = 100;

#[derive(clap::Args, Clone)]
pub struct Args {
    /// Server address (loopback), e.g. 127.0.0.1:8080.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    #[arg(long, default_value = "/v1/action")]
    path: String,
    /// JSON bodies, one per line (`loadgen bodies`), POSTed in turn; without it every request is a `GET`.
    #[arg(long)]
    bodies: Option<PathBuf>,
    /// Requests per second, spread evenly.
    #[arg(long)]
    rate: f64,
    #[arg(long, default_value_t = DEFAULT_CONNECTIONS)]
    connections: usize,
    #[arg(long, default_value_t = DEFAULT_SECONDS)]
    seconds: u64,
    /// Pacing tick: the sends due within one tick leave together, and responses are seen once per tick.
    #[arg(long, default_value_t = DEFAULT_TICK_US)]
    tick_us: u64,
    /// Writes a PNG of latency over the run (p50, p99 and max per 50 ms of scheduled time): where a tail
    /// comes in bursts, it shows when.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Sends each POST with `x-request-deadline` this many milliseconds after its scheduled time (the
    /// server refuses with 429 what it reads too late); 429s are then counted as refused, not failed.
    #[arg(long)]
    deadline_ms: Option<u64>,
    /// With `--deadline-ms`: a request still unsent when less than the server's margin (1 ms) of its
    /// deadline is left is given up at once, never sent (as a gRPC client fails a call with
    /// DEADLINE_EXCEEDED), and counted as dropped.
    #[arg(long, requires = "deadline_ms")]
    drop_late: bool,
}

/// What a client that keeps deadlines leaves unsent: a request with less than this left (the server's own
/// margin, `ops::deadline::MARGIN`) would only be refused.
const CLIENT_MARGIN: Duration = Duration::from_millis(1);

/// What one run saw.
#[derive(Default)]
struct Tally {
    ok: usize,
    failed: usize,
    /// 429 answers to requests sent with a deadline (`--deadline-ms`).
    refused: usize,
    /// Requests given up unsent for their deadline (`--drop-late`), and how long after their scheduled time.
    dropped: usize,
    dropped_latency_us: Vec<u32>,
    /// Scheduled time -> response seen, of the 2xx answers and of the refusals (microseconds).
    ok_latency_us: Vec<u32>,
    refused_latency_us: Vec<u32>,
    /// Scheduled time -> response seen, per completed request (microseconds).
    latency_us: Vec<u32>,
    /// Each completed request's scheduled time after the start (microseconds), beside `latency_us`.
    scheduled_us: Vec<u32>,
    /// Scheduled time -> written to a connection, per request (microseconds).
    dispatch_us: Vec<u32>,
    /// Passes of the loop more than [`LATE_PASS`] apart (it sleeps one tick between them): the generator
    /// was off its CPU (or a pass overran), and every request due meanwhile waited with it.
    late_passes: usize,
    longest_gap: Duration,
}

const LATE_PASS: Duration = Duration::from_millis(1);

fn micros(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

/// CPU time (user + system, all threads) this process has used so far, from `/proc/self/stat`: the
/// generator's share of the machine it shares with the server. Zero where that file cannot be read.
fn own_cpu() -> Duration {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // The fields after the parenthesised command name; utime and stime are the 14th and 15th overall.
    let after_name = stat.rsplit_once(')').map(|(_, rest)| rest).unwrap_or("");
    let ticks: u64 = after_name
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|f| f.parse::<u64>().ok())
        .sum();
    Duration::from_secs_f64(ticks as f64 / rustix::param::clock_ticks_per_second() as f64)
}

/// The evenly spaced send times `start + i / rate` for `i < total`, released as they fall due.
struct Schedule {
    start: Instant,
    period: Duration,
    total: u64,
    released: u64,
}

impl Schedule {
    fn new(start: Instant, rate: f64, total: u64) -> Schedule {
        let period = Duration::from_secs_f64(1.0 / rate);
        Schedule {
            start,
            period,
            total,
            released: 0,
        }
    }

    /// Appends to `backlog` every send time due by `now` not released before, in order.
    fn release(&mut self, now: Instant, backlog: &mut VecDeque<Instant>) {
        while self.released < self.total {
            let due = self.start + self.period.mul_f64(self.released as f64);
            if due > now {
                break;
            }
            backlog.push_back(due);
            self.released += 1;
        }
    }

    fn done(&self) -> bool {
        self.released == self.total
    }
}

/// A response's framing, once its head is complete: status and total length (head + body).
#[derive(Debug, PartialEq)]
struct Framed {
    status: u16,
    len: usize,
}

/// Parses the response at the front of `buf`: `None` while its head is incomplete. The server answers
/// with `content-length` (never chunked), so a response without one is an error.
fn frame(buf: &[u8]) -> anyhow::Result<Option<Framed>> {
    let mut headers = [httparse::EMPTY_HEADER; 32];
    let mut response = httparse::Response::new(&mut headers);
    let head = match response.parse(buf)? {
        httparse::Status::Partial => return Ok(None),
        httparse::Status::Complete(n) => n,
    };
    let length = response
        .headers
        .iter()
        .find(|h| h.name.eq_ignore_ascii_case("content-length"))
        .ok_or_else(|| anyhow::anyhow!("response without content-length"))?;
    let body: usize = std::str::from_utf8(length.value)?.trim().parse()?;
    Ok(Some(Framed {
        status: response.code.unwrap_or(0),
        len: head + body,
    }))
}

/// The request bytes of each body, formatted once; one `GET` where there are no bodies.
fn requests(args: &Args, bodies: &[String]) -> Vec<Vec<u8>> {
    if bodies.is_empty() {
        return vec![
            format!("GET {} HTTP/1.1\r\nhost: {}\r\n\r\n", args.path, args.addr).into_bytes(),
        ];
    }
    bodies
        .iter()
        .map(|body| {
            format!(
                "POST {} HTTP/1.1\r\nhost: {}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n{body}",
                args.path,
                args.addr,
                body.len()
            )
            .into_bytes()
        })
        .collect()
}

struct Connection {
    stream: TcpStream,
    /// Response bytes read so far.
    buf: Vec<u8>,
    /// The scheduled time of the request on the wire, if any.
    in_flight: Option<Instant>,
    /// Request bytes the socket did not take yet.
    unsent: Vec<u8>,
    /// The next body this connection sends (connections start spread over the bodies).
    next_body: usize,
    alive: bool,
}

impl Connection {
    fn send(&mut self, request: &[u8]) -> std::io::Result<()> {
        self.unsent.extend_from_slice(request);
        self.flush()
    }

    fn flush(&mut self) -> std::io::Result<()> {
        while !self.unsent.is_empty() {
            match self.stream.write(&self.unsent) {
                Ok(0) => return Err(ErrorKind::WriteZero.into()),
                Ok(n) => drop(self.unsent.drain(..n)),
                Err(e) if e.kind() == ErrorKind::WouldBlock => return Ok(()),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    /// Reads what arrived (to `WouldBlock`: the poll is edge-triggered); the status of the response it
    /// completes, if it does.
    fn receive(&mut self) -> anyhow::Result<Option<u16>> {
        let mut chunk = [0u8; 4096];
        loop {
            match self.stream.read(&mut chunk) {
                Ok(0) => anyhow::bail!("the server closed the connection"),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        match frame(&self.buf)? {
            Some(f) if self.buf.len() >= f.len => {
                anyhow::ensure!(
                    self.buf.len() == f.len,
                    "bytes after the response to the only request in flight"
                );
                self.buf.clear();
                Ok(Some(f.status))
            }
            _ => Ok(None),
        }
    }
}

/// The connection is gone: its request in flight failed, and its share of the schedule falls to the others.
fn fail(tally: &mut Tally, conn: &mut Connection, why: &dyn std::fmt::Display) {
    if conn.in_flight.take().is_some() {
        tally.failed += 1;
    }
    conn.alive = false;
    eprintln!("connection closed: {why}");
}

/// Reads what arrived on `conn` and, when it completes the response to its request, tallies it (seen at
/// `now`): true when the connection is idle again.
fn answered(
    conn: &mut Connection,
    tally: &mut Tally,
    (start, now): (Instant, Instant),
    with_deadline: bool,
) -> bool {
    let status = match conn.receive() {
        Ok(None) => return false,
        Ok(Some(status)) => status,
        Err(e) => {
            fail(tally, conn, &e);
            return false;
        }
    };
    let Some(scheduled) = conn.in_flight.take() else {
        fail(tally, conn, &"a response to no request");
        return false;
    };
    let latency = micros(now - scheduled);
    if (200..300).contains(&status) {
        tally.ok += 1;
        tally.ok_latency_us.push(latency);
    } else if status == 429 && with_deadline {
        tally.refused += 1;
        tally.refused_latency_us.push(latency);
    } else {
        tally.failed += 1;
    }
    tally.latency_us.push(latency);
    tally.scheduled_us.push(micros(scheduled - start));
    true
}

/// How long in-flight requests may take to finish once the schedule is through.
const DRAIN: Duration = Duration::from_secs(5);

/// Runs the schedule against the server; returns the tally, the wall time and the generator's CPU.
fn drive(args: &Args, bodies: &[String]) -> anyhow::Result<(Tally, Duration, Duration)> {
    let requests = requests(args, bodies);
    let mut poll = Poll::new()?;
    let mut conns = Vec::with_capacity(args.connections);
    for c in 0..args.connections {
        let std_stream = std::net::TcpStream::connect(args.addr)?;
        std_stream.set_nodelay(true)?;
        std_stream.set_nonblocking(true)?;
        let mut stream = TcpStream::from_std(std_stream);
        poll.registry()
            .register(&mut stream, Token(c), Interest::READABLE)?;
        conns.push(Connection {
            stream,
            buf: Vec::with_capacity(4096),
            in_flight: None,
            unsent: Vec::new(),
            next_body: c * 7919,
            alive: true,
        });
    }
    let mut idle: Vec<usize> = (0..conns.len()).rev().collect();
    let mut events = Events::with_capacity(conns.len());
    let mut tally = Tally::default();
    let mut backlog = VecDeque::new();
    let total = (args.rate * args.seconds as f64).round() as u64;
    let tick = Duration::from_micros(args.tick_us.max(1));
    let cpu_before = own_cpu();
    let start = Instant::now();
    let unix_start_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)?
        .as_millis() as u64;
    let mut schedule = Schedule::new(start, args.rate, total);
    let deadline = start + Duration::from_secs(args.seconds) + DRAIN;
    let mut last_pass = start;
    loop {
        poll.poll(&mut events, Some(Duration::ZERO))?;
        let now = Instant::now();
        let gap = now - last_pass;
        last_pass = now;
        tally.late_passes += usize::from(gap > LATE_PASS);
        tally.longest_gap = tally.longest_gap.max(gap);
        for event in events.iter() {
            let c = event.token().0;
            let with_deadline = args.deadline_ms.is_some();
            if conns[c].alive && answered(&mut conns[c], &mut tally, (start, now), with_deadline) {
                idle.push(c);
            }
        }
        // A request the socket did not take whole (it never has on loopback) goes on at each tick.
        for conn in conns.iter_mut().filter(|c| c.alive && !c.unsent.is_empty()) {
            if let Err(e) = conn.flush() {
                fail(&mut tally, conn, &e);
            }
        }
        schedule.release(now, &mut backlog);
        if let Some(ms) = args
            .deadline_ms
            .filter(|_| args.drop_late && !bodies.is_empty())
        {
            // The backlog is in scheduled order: what can no longer make its deadline is at its front.
            let due = |scheduled: Instant| scheduled + Duration::from_millis(ms);
            while backlog
                .front()
                .is_some_and(|&s| now + CLIENT_MARGIN >= due(s))
            {
                let scheduled = backlog.pop_front().expect("not empty");
                tally.dropped += 1;
                tally.dropped_latency_us.push(micros(now - scheduled));
            }
        }
        while !backlog.is_empty() {
            let Some(c) = idle.pop() else { break };
            let conn = &mut conns[c];
            if !conn.alive {
                continue;
            }
            let scheduled = backlog.pop_front().expect("not empty");
            tally.dispatch_us.push(micros(now - scheduled));
            conn.in_flight = Some(scheduled);
            let request = &requests[conn.next_body % requests.len()];
            conn.next_body += 1;
            let sent = match args.deadline_ms.filter(|_| !bodies.is_empty()) {
                // The head's first line is the request line: the deadline goes right after it.
                Some(ms) => {
                    let due = unix_start_ms + (scheduled - start).as_millis() as u64 + ms;
                    let at = request
                        .iter()
                        .position(|&b| b == b'\n')
                        .map_or(0, |i| i + 1);
                    let mut r = Vec::with_capacity(request.len() + 40);
                    r.extend_from_slice(&request[..at]);
                    r.extend_from_slice(format!("x-request-deadline: {due}\r\n").as_bytes());
                    r.extend_from_slice(&request[at..]);
                    std::borrow::Cow::Owned(r)
                }
                None => std::borrow::Cow::Borrowed(request),
            };
            if let Err(e) = conn.send(&sent) {
                fail(&mut tally, conn, &e);
            }
        }
        let in_flight = conns.iter().filter(|c| c.in_flight.is_some()).count();
        if schedule.done() && backlog.is_empty() && in_flight == 0 {
            break;
        }
        if now > deadline || conns.iter().all(|c| !c.alive) {
            // What is still queued or on the wire never got its answer.
            tally.failed += backlog.len() + in_flight + (total - schedule.released) as usize;
            break;
        }
        // Sleep to the next tick boundary; a pass that overran it goes straight on.
        let elapsed = Instant::now() - start;
        let next = tick.mul_f64((elapsed.as_nanos() / tick.as_nanos() + 1) as f64);
        if let Some(wait) = next.checked_sub(Instant::now() - start) {
            std::thread::sleep(wait);
        }
    }
    Ok((tally, start.elapsed(), own_cpu() - cpu_before))
}

/// Latency over the run: per `window` of scheduled time with completed requests, its start (s) and the
/// window's p50, p99 and max latency (ms).
fn over_time(scheduled_us: &[u32], latency_us: &[u32], window: Duration) -> Vec<[f64; 4]> {
    let width = window.as_micros().max(1) as u32;
    let mut windows: std::collections::BTreeMap<u32, Vec<u32>> = Default::default();
    for (&at, &lat) in scheduled_us.iter().zip(latency_us) {
        windows.entry(at / width).or_default().push(lat);
    }
    windows
        .into_iter()
        .map(|(w, lats)| {
            let l = Latencies::new(lats);
            [
                (w as u64 * width as u64) as f64 / 1e6,
                l.ms(50.0),
                l.ms(99.0),
                l.ms(100.0),
            ]
        })
        .collect()
}

fn plot_over_time(path: &std::path::Path, args: &Args, tally: &Tally) -> anyhow::Result<()> {
    let rows = over_time(
        &tally.scheduled_us,
        &tally.latency_us,
        Duration::from_millis(50),
    );
    let series = ["p50", "p99", "max"]
        .iter()
        .enumerate()
        .map(|(k, name)| {
            cac_serve::plot::Series::new(
                format!("{name} latency (ms) per 50 ms of send time"),
                rows.iter().map(|r| (r[0], r[k + 1])).collect(),
            )
        })
        .collect::<Vec<_>>();
    let title = format!(
        "{} paced at {:.0} req/s, {} connections",
        args.path, args.rate, args.connections
    );
    let axes = cac_serve::plot::Axes {
        title: &title,
        x: "send time (s)",
        y: "latency (ms)",
    };
    cac_serve::plot::line_chart(path, &axes, &series)
}

/// One paced run, measured.
pub struct Paced {
    pub ok: usize,
    pub failed: usize,
    /// Refused for their deadline (429), when sent with one.
    pub refused: usize,
    /// Given up unsent for their deadline (`--drop-late`), and when.
    pub dropped: usize,
    pub drops: Latencies,
    pub latency: Latencies,
    /// The 2xx answers' latency, and the refusals'.
    pub answered: Latencies,
    pub refusals: Latencies,
    pub dispatch: Latencies,
    /// The generator's passes more than 1 ms apart, and the longest gap between two.
    pub late_passes: usize,
    pub longest_gap: Duration,
    pub wall: Duration,
    /// The generator's own CPU time.
    pub cpu: Duration,
}

impl Args {
    /// The arguments of a run at `rate` against `path`, `POST`ing `bodies` (or `GET`ting without).
    pub fn new(addr: SocketAddr, path: &str, bodies: Option<PathBuf>, rate: f64) -> Args {
        Args {
            addr,
            path: path.into(),
            bodies,
            rate,
            connections: DEFAULT_CONNECTIONS,
            seconds: DEFAULT_SECONDS,
            tick_us: DEFAULT_TICK_US,
            plot: None,
            deadline_ms: None,
            drop_late: false,
        }
    }

    pub fn deadline_ms(self, deadline_ms: Option<u64>) -> Args {
        Args {
            deadline_ms,
            ..self
        }
    }

    pub fn drop_late(self, drop_late: bool) -> Args {
        Args { drop_late, ..self }
    }

    pub fn connections(self, connections: usize) -> Args {
        Args {
            connections,
            ..self
        }
    }

    pub fn seconds(self, seconds: u64) -> Args {
        Args { seconds, ..self }
    }
}

/// Runs the schedule `args` describe (and writes its plot, if asked).
pub fn measure(args: &Args) -> anyhow::Result<Paced> {
    anyhow::ensure!(
        args.addr.ip().is_loopback(),
        "load targets loopback only, not {}",
        args.addr
    );
    anyhow::ensure!(
        args.rate > 0.0 && args.connections > 0,
        "rate and connections must be positive"
    );
    let bodies: Vec<String> = match &args.bodies {
        None => Vec::new(),
        Some(path) => {
            let bodies: Vec<String> = std::fs::read_to_string(path)?
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(str::to_string)
                .collect();
            anyhow::ensure!(!bodies.is_empty(), "{}: no bodies", path.display());
            bodies
        }
    };
    let (tally, wall, cpu) = drive(args, &bodies)?;
    if let Some(path) = &args.plot {
        plot_over_time(path, args, &tally)?;
    }
    Ok(Paced {
        ok: tally.ok,
        failed: tally.failed,
        refused: tally.refused,
        dropped: tally.dropped,
        drops: Latencies::new(tally.dropped_latency_us),
        answered: Latencies::new(tally.ok_latency_us),
        refusals: Latencies::new(tally.refused_latency_us),
        latency: Latencies::new(tally.latency_us),
        dispatch: Latencies::new(tally.dispatch_us),
        late_passes: tally.late_passes,
        longest_gap: tally.longest_gap,
        wall,
        cpu,
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let run = measure(&args)?;
    let done = run.ok + run.failed + run.refused;
    let deadlines = args.deadline_ms.map(|ms| {
        let dropped = if args.drop_late {
            format!("; {} dropped unsent: {}", run.dropped, run.drops.summary())
        } else {
            String::new()
        };
        format!(
            " (due {ms} ms after it; answered: {}; refused: {}{dropped})",
            run.answered.summary(),
            run.refusals.summary()
        )
    });
    println!(
        "Paced {} {} at {:.0} req/s ({} connections, {} s, {} us ticks, loadgen http-rate): {} ok, {} failed{} of \
         {} scheduled, {:.0} req/s; latency from the scheduled time {}{}; dispatch lag p99 {:.3} ms; generator \
         CPU {:.2} cores ({:.1} us per request); generator passes > 1 ms apart {}, longest {:.1} ms",
        if args.bodies.is_some() { "POST" } else { "GET" },
        args.path,
        args.rate,
        args.connections,
        args.seconds,
        args.tick_us,
        run.ok,
        run.failed,
        deadlines
            .as_ref()
            .map_or(String::new(), |_| format!(", {} refused for their deadline", run.refused)),
        (args.rate * args.seconds as f64).round(),
        done as f64 / run.wall.as_secs_f64(),
        run.latency.summary(),
        // After the whole run's percentiles, so that scripts reading "p99 X ms, p99.9" read those.
        deadlines.unwrap_or_default(),
        run.dispatch.ms(99.0),
        run.cpu.as_secs_f64() / run.wall.as_secs_f64(),
        run.cpu.as_secs_f64() * 1e6 / done.max(1) as f64,
        run.late_passes,
        run.longest_gap.as_secs_f64() * 1e3,
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_server::serve;

    #[test]
    fn the_schedule_releases_every_send_at_its_time_in_order_and_none_early() {
        let start = Instant::now();
        let mut schedule = Schedule::new(start, 20_000.0, 100);
        let mut backlog = VecDeque::new();
        schedule.release(start + Duration::from_micros(1_000), &mut backlog);
        // Sends 0..=20 are due by 1 ms (one every 50 us).
        assert_eq!(backlog.len(), 21);
        assert!(!schedule.done());
        schedule.release(start + Duration::from_secs(1), &mut backlog);
        assert_eq!(backlog.len(), 100);
        assert!(schedule.done());
        for (i, t) in backlog.iter().enumerate() {
            let want = start + Duration::from_micros(50).mul_f64(i as f64);
            assert!(
                t.duration_since(want) < Duration::from_micros(1),
                "send {i}"
            );
        }
    }

    #[test]
    fn latency_over_time_is_summarised_per_window_of_send_time() {
        // Two windows of 10 ms: the first with latencies 1..=100 us, the second with one slow request.
        let scheduled: Vec<u32> = (0..100).map(|i| i * 100).chain([15_000]).collect();
        let latency: Vec<u32> = (1..=100).chain([7_000]).collect();
        let rows = over_time(&scheduled, &latency, Duration::from_millis(10));
        // Seconds to microseconds, milliseconds to nanoseconds: whole numbers to compare.
        let whole = |r: &[f64; 4]| r.map(|v| (v * 1e6).round() as i64);
        let rows: Vec<_> = rows.iter().map(whole).collect();
        assert_eq!(
            rows,
            [
                [0, 50_000, 99_000, 100_000],
                [10_000, 7_000_000, 7_000_000, 7_000_000]
            ]
        );
    }

    #[test]
    fn a_response_is_framed_by_its_content_length() {
        let full =
            b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 2\r\n\r\n{}";
        assert_eq!(
            frame(full).unwrap(),
            Some(Framed {
                status: 200,
                len: full.len()
            })
        );
        // A head cut short is not yet a response; a complete head frames the body still to come.
        assert_eq!(frame(&full[..20]).unwrap(), None);
        assert_eq!(
            frame(&full[..full.len() - 1]).unwrap().unwrap().len,
            full.len()
        );
        let chunked = b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n";
        assert!(frame(chunked).is_err());
        assert!(frame(b"not http at all\r\n\r\n").is_err());
    }

    fn args(addr: SocketAddr) -> Args {
        Args::new(addr, "/v1/action", None, 2_000.0)
            .connections(4)
            .seconds(1)
    }

    #[test]
    fn every_scheduled_request_gets_its_answer_and_a_latency() {
        let bodies = vec!["{\"lat\":1}".to_string(), "{\"lat\":22.5}".to_string()];
        let (tally, wall, _) = drive(&args(serve(200)), &bodies).unwrap();
        assert_eq!((tally.ok, tally.failed), (2_000, 0));
        assert_eq!(tally.latency_us.len(), 2_000);
        assert_eq!(tally.dispatch_us.len(), 2_000);
        // The schedule spans one second; the run cannot end before its last send is due.
        assert!(wall >= Duration::from_millis(999), "{wall:?}");
    }

    #[test]
    fn without_bodies_every_request_is_a_bodiless_get() {
        let addr = serve(200);
        let get = Args {
            path: "/healthz".into(),
            ..args(addr)
        };
        let expected = format!("GET /healthz HTTP/1.1\r\nhost: {addr}\r\n\r\n");
        assert_eq!(requests(&get, &[]), vec![expected.into_bytes()]);
        let (tally, _, _) = drive(&get, &[]).unwrap();
        assert_eq!((tally.ok, tally.failed), (2_000, 0));
    }

    #[test]
    fn error_statuses_count_as_failed() {
        let (tally, _, _) = drive(&args(serve(503)), &["{}".to_string()]).unwrap();
        assert_eq!((tally.ok, tally.failed), (0, 2_000));
    }

    #[test]
    fn with_a_deadline_a_429_is_a_refusal_not_a_failure() {
        let with = args(serve(429)).deadline_ms(Some(50));
        let (tally, _, _) = drive(&with, &["{}".to_string()]).unwrap();
        assert_eq!((tally.ok, tally.failed, tally.refused), (0, 0, 2_000));
        assert_eq!(tally.refused_latency_us.len(), 2_000);
    }

    #[test]
    fn a_client_that_drops_late_requests_never_sends_what_cannot_make_its_deadline() {
        // One connection to a server that answers after 20 ms, 200 requests a second for a second: every
        // request waits behind the one before it, so with a 5 ms deadline only those sent at once go out.
        let addr = crate::test_server::serve_after(200, Duration::from_millis(20));
        let late = Args::new(addr, "/v1/action", None, 200.0)
            .connections(1)
            .seconds(1)
            .deadline_ms(Some(5))
            .drop_late(true);
        let (tally, _, _) = drive(&late, &["{}".to_string()]).unwrap();
        assert_eq!(tally.ok + tally.dropped, 200, "{} ok", tally.ok);
        assert!(
            tally.ok <= 60 && tally.dropped >= 140,
            "{} ok, {} dropped",
            tally.ok,
            tally.dropped
        );
        // Given up at its deadline less the margin (4 ms), not when the connection came free (up to 20 ms).
        let drops = Latencies::new(tally.dropped_latency_us.clone());
        assert!(
            drops.ms(50.0) >= 4.0 && drops.ms(50.0) < 8.0,
            "{}",
            drops.summary()
        );
        // Without dropping, all are sent and answered, late.
        let (all, _, _) = drive(&late.clone().drop_late(false), &["{}".to_string()]).unwrap();
        assert_eq!((all.ok, all.dropped), (200, 0));
    }
}
