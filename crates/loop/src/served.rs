//! [`ServedPolicy`]: the mixed world's robotaxis asking a real `cac-server`. Before each step's question it
//! sets the server's driven clock to the step's time, writes the world's events since the last question
//! over the ingest API (gRPC `IngestTraffic`), sets the clock again (the server answers once its snapshot
//! has been refreshed, so the writes are read), then sends every asking robotaxi's state on one
//! `StreamActions` stream and reads the replies in order. Each draw is the server's, made with a seed taken
//! from the world's generator (`cac_core::policy::seeded_uniform`), so an in-process twin handed the same
//! seeds (`Draw::Seeded`) makes the same draws from the same distribution.
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{bail, Context};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::mpsc;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tonic::transport::Channel;

use crate::timeline::Timeline;
use cac_core::action::Action;
use cac_core::city::{Cell, City, TimeSlot};
use cac_core::live::{Event, EventKind, LiveLookup};
use cac_server::proto as pb;
use cac_server::proto::policy_service_client::PolicyServiceClient;
use cac_train::sim::data_env::EvalPolicy;
use cac_train::sim::mixed_world::{SeekEnd, SeekSink};

/// Events per ingest request (the server's default cap per request is 10,000).
const INGEST_CHUNK: usize = 5_000;
/// Simulated time between two runs on the server's clock: past the live age limit (the feed restarts) and
/// the events' retention (nothing of the last run is read).
const RUN_GAP_MS: i64 = 86_400_000;

/// Where the server listens and the credentials it was started with.
#[derive(Debug, Clone)]
pub struct Endpoints {
    /// gRPC listener, e.g. `http://127.0.0.1:50051`.
    pub grpc: String,
    /// Admin listener, e.g. `http://127.0.0.1:9091`.
    pub admin: String,
    pub admin_token: String,
    pub ingest_token: String,
}

/// What the loop did, for the report.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct LoopStats {
    pub decisions: u64,
    pub events_sent: u64,
    pub events_accepted: u64,
    pub events_duplicate: u64,
    pub events_expired: u64,
    /// Outcomes reported over `ReportOutcomes` (pickups, abandoned seeks, shift ends) and accepted.
    pub outcomes_accepted: u64,
    /// States the server answered with features it could not find (`FeatureReport.missing`, summed).
    pub features_missing: u64,
    /// Seconds spent waiting on the server (clock, ingest, actions).
    pub server_secs: f64,
    /// The `model_version` the server answered with.
    pub model_version: String,
    pub errors: Vec<String>,
}

struct Stream {
    send: mpsc::UnboundedSender<pb::ActionRequest>,
    replies: tonic::Streaming<pb::StreamActionReply>,
}

pub struct ServedPolicy {
    city: City,
    rt: tokio::runtime::Handle,
    endpoints: Endpoints,
    client: PolicyServiceClient<Channel>,
    http: reqwest::Client,
    stream: Option<Stream>,
    /// The current run's place on the server's clock (placed at its first question).
    timeline: Option<Timeline>,
    /// The server's clock after the last question (the next run is placed after it).
    last_ms: i64,
    pending: Vec<Event>,
    /// Seeks that ended since the last question, as [`OutcomeSink`] saw them (reported when `Some`).
    ended: Option<Arc<Mutex<Vec<Ended>>>>,
    /// Each robotaxi's cell at its last question: where a pickup that ends its seek happens.
    asked_from: HashMap<usize, Cell>,
    /// Questions asked so far: each request's id (the decision log's key, which outcomes are joined to).
    asked: u64,
    pub stats: LoopStats,
}

/// A seek's end as the server is told it.
#[derive(Debug, Clone, Copy)]
struct Ended {
    vehicle: usize,
    kind: pb::OutcomeKind,
    fare: Option<f64>,
}

/// The world's [`SeekSink`] for a served run: the seeks' ends, which [`ServedPolicy`] reports over
/// `ReportOutcomes` before its next question (so the server's decision log can be exported with outcomes and
/// read by `cac-train ope --log`).
pub struct OutcomeSink(Arc<Mutex<Vec<Ended>>>);

impl SeekSink for OutcomeSink {
    fn decided(&mut self, _: usize, _: Cell, _: TimeSlot, _: Action) {}

    fn ended(&mut self, vehicle: usize, end: SeekEnd<'_>) {
        let (kind, fare) = match end {
            SeekEnd::Scored(o) | SeekEnd::Unscored(o) if o.failure.is_none() => {
                (pb::OutcomeKind::Pickup, Some(o.fare))
            }
            SeekEnd::Scored(_) | SeekEnd::Unscored(_) => (pb::OutcomeKind::Abandoned, None),
            SeekEnd::ShiftEnded => (pb::OutcomeKind::ShiftEnded, None),
        };
        self.0.lock().unwrap().push(Ended {
            vehicle,
            kind,
            fare,
        });
    }
}

impl ServedPolicy {
    /// Connects to the server (must be called outside the runtime's own threads: the policy blocks on
    /// `rt` for each question).
    pub fn connect(
        city: City,
        endpoints: Endpoints,
        rt: tokio::runtime::Handle,
    ) -> anyhow::Result<Self> {
        let channel = rt.block_on(async {
            tonic::transport::Endpoint::from_shared(endpoints.grpc.clone())?
                .connect()
                .await
                .with_context(|| format!("connecting to {}", endpoints.grpc))
        })?;
        let http = reqwest::Client::new();
        let now = rt.block_on(clock_of(&http, &endpoints))?;
        Ok(ServedPolicy {
            city,
            rt,
            endpoints,
            client: PolicyServiceClient::new(channel),
            http,
            stream: None,
            timeline: None,
            last_ms: now,
            pending: Vec::new(),
            ended: None,
            asked_from: HashMap::new(),
            asked: 0,
            stats: LoopStats::default(),
        })
    }

    /// The sink whose seeks' ends this policy reports to the server (the server must keep a decision log).
    pub fn outcome_sink(&mut self) -> OutcomeSink {
        let ended = self.ended.get_or_insert_with(Default::default).clone();
        OutcomeSink(ended)
    }

    /// Reports the seeks that ended since the last question, each at `at_secs` (just after the question that
    /// came before its end, so the server joins it to that decision).
    async fn report(&mut self, at_secs: i64) -> anyhow::Result<()> {
        let Some(ended) = &self.ended else {
            return Ok(());
        };
        let ended = std::mem::take(&mut *ended.lock().unwrap());
        let outcomes: Vec<pb::Outcome> = ended
            .iter()
            .map(|e| {
                let cell = (e.kind == pb::OutcomeKind::Pickup)
                    .then(|| self.asked_from.get(&e.vehicle).copied())
                    .flatten();
                pb::Outcome {
                    vehicle_id: vehicle_id(e.vehicle),
                    kind: e.kind as i32,
                    occurred_unix_seconds: at_secs,
                    row: cell.map(|c| c.row),
                    col: cell.map(|c| c.col),
                    fare: e.fare.map(|f| f.clamp(0.0, 10_000.0)),
                    request_id: None,
                }
            })
            .filter(|o| o.kind != pb::OutcomeKind::Pickup as i32 || o.row.is_some())
            .collect();
        for chunk in outcomes.chunks(INGEST_CHUNK) {
            let request = pb::ReportOutcomesRequest {
                outcomes: chunk.to_vec(),
            };
            let answer = self
                .client
                .report_outcomes(self.authorized(request))
                .await
                .map_err(|s| anyhow::anyhow!("ReportOutcomes: {s}"))?
                .into_inner();
            self.stats.outcomes_accepted += answer.accepted as u64;
        }
        Ok(())
    }

    fn authorized<T>(&self, message: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(message);
        let value = format!("Bearer {}", self.endpoints.ingest_token)
            .parse()
            .expect("a token is ASCII");
        r.metadata_mut().insert("authorization", value);
        r
    }

    /// Sets the server's clock to `ms` (it answers after refreshing its snapshot).
    async fn set_clock(&self, ms: i64) -> anyhow::Result<()> {
        let resp = self
            .http
            .put(format!("{}/admin/v1/clock", self.endpoints.admin))
            .bearer_auth(&self.endpoints.admin_token)
            .json(&serde_json::json!({ "now_unix_millis": ms }))
            .send()
            .await?;
        if !resp.status().is_success() {
            bail!(
                "PUT /admin/v1/clock: {} {}",
                resp.status(),
                resp.text().await?
            );
        }
        Ok(())
    }

    async fn ingest(&mut self, line: Timeline, events: &[Event]) -> anyhow::Result<()> {
        for chunk in events.chunks(INGEST_CHUNK) {
            let events: Vec<pb::LiveEvent> = chunk.iter().map(|e| self.event_pb(line, e)).collect();
            let sent = events.len() as u64;
            let request = pb::IngestTrafficRequest {
                observations: Vec::new(),
                events,
            };
            let mut tries = 0;
            let answer = loop {
                match self
                    .client
                    .ingest_traffic(self.authorized(request.clone()))
                    .await
                {
                    Ok(a) => break a.into_inner(),
                    // The ingest rate limit: wait for the bucket, as a fleet's gateway would.
                    Err(s) if s.code() == tonic::Code::ResourceExhausted && tries < 50 => {
                        tries += 1;
                        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                    }
                    Err(s) => bail!("IngestTraffic: {s}"),
                }
            };
            self.stats.events_sent += sent;
            self.stats.events_accepted += answer.events_accepted as u64;
            self.stats.events_duplicate += answer.events_ignored_duplicate as u64;
            self.stats.events_expired += answer.events_ignored_expired as u64;
        }
        Ok(())
    }

    fn event_pb(&self, line: Timeline, e: &Event) -> pb::LiveEvent {
        let cell = self.city.cell_of_id(e.cell);
        let kind = match e.kind {
            EventKind::Pickup => pb::LiveEventKind::Pickup,
            EventKind::Dropoff => pb::LiveEventKind::Dropoff,
            EventKind::Vacant => pb::LiveEventKind::Vacant,
        };
        pb::LiveEvent {
            kind: kind as i32,
            row: cell.row,
            col: cell.col,
            event_unix_millis: line.start_ms(&self.city, e.slot),
            vehicle_id: vehicle_id(e.vehicle as usize),
        }
    }

    async fn open_stream(&mut self) -> anyhow::Result<&mut Stream> {
        if self.stream.is_none() {
            let (send, rx) = mpsc::unbounded_channel();
            let replies = self
                .client
                .stream_actions(UnboundedReceiverStream::new(rx))
                .await
                .context("opening StreamActions")?
                .into_inner();
            self.stream = Some(Stream { send, replies });
        }
        Ok(self.stream.as_mut().expect("just opened"))
    }

    /// One step's question: the clock, the events, the states; the moves in the states' order.
    async fn ask(
        &mut self,
        ask_ms: i64,
        line: Timeline,
        events: Vec<Event>,
        requests: Vec<pb::ActionRequest>,
    ) -> anyhow::Result<Vec<Action>> {
        self.set_clock(ask_ms).await?;
        self.ingest(line, &events).await?;
        self.report(self.last_ms.div_euclid(1000) + 1).await?;
        self.set_clock(ask_ms).await?;
        let n = requests.len();
        let stream = self.open_stream().await?;
        for r in requests {
            stream.send.send(r).context("StreamActions closed")?;
        }
        let mut moves = Vec::with_capacity(n);
        let (mut missing, mut version) = (0u64, None);
        for _ in 0..n {
            let reply = stream
                .replies
                .message()
                .await?
                .context("StreamActions ended early")?;
            match reply.reply {
                Some(pb::stream_action_reply::Reply::Action(a)) => {
                    let index = a.sampled_action.context("a reply without its draw")? as usize;
                    moves.push(*Action::ALL.get(index).context("an action out of range")?);
                    missing += a.features.map_or(0, |f| f.missing as u64);
                    version.get_or_insert(a.model_version);
                }
                Some(pb::stream_action_reply::Reply::Error(e)) => {
                    bail!("StreamActions refused a state: {} {}", e.code, e.message)
                }
                None => bail!("an empty StreamActions reply"),
            }
        }
        self.stats.features_missing += missing;
        if let Some(v) = version {
            self.stats.model_version = v;
        }
        Ok(moves)
    }
}

/// The server's clock, unix ms.
async fn clock_of(http: &reqwest::Client, endpoints: &Endpoints) -> anyhow::Result<i64> {
    let resp = http
        .get(format!("{}/admin/v1/clock", endpoints.admin))
        .bearer_auth(&endpoints.admin_token)
        .send()
        .await
        .with_context(|| format!("GET {}/admin/v1/clock", endpoints.admin))?;
    let body: serde_json::Value = resp.error_for_status()?.json().await?;
    anyhow::ensure!(
        body["driven"] == true,
        "the server runs on the wall clock: start it with --driven-clock"
    );
    body["now_unix_millis"]
        .as_i64()
        .context("GET /admin/v1/clock without now_unix_millis")
}

/// The id a world's vehicle has on the server (humans and robotaxis share the world's numbering).
fn vehicle_id(i: usize) -> String {
    format!("veh-{i}")
}

impl EvalPolicy for ServedPolicy {
    fn name(&self) -> String {
        format!("served by {}", self.endpoints.grpc)
    }

    fn start(&mut self, _episodes: usize) {
        self.timeline = None;
        self.pending.clear();
        self.asked_from.clear();
        if let Some(ended) = &self.ended {
            // What ended after a run's last question belongs to a run that is over.
            ended.lock().unwrap().clear();
        }
    }

    fn observe(&mut self, events: &[Event]) {
        self.pending.extend_from_slice(events);
    }

    fn act(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        // Without a step count there is no place on the clock: the world always asks through act_live.
        let now = vec![0; states.len()];
        self.act_live(episodes, states, &cac_core::live::NoFeed, &now, rng)
    }

    fn act_live(
        &mut self,
        episodes: &[usize],
        states: &[(Cell, TimeSlot)],
        _live: &dyn LiveLookup,
        now: &[i64],
        rng: &mut ChaCha8Rng,
    ) -> Vec<Action> {
        let step = now.first().copied().unwrap_or(0);
        let (city, last) = (&self.city, self.last_ms);
        let line = *self
            .timeline
            .get_or_insert_with(|| Timeline::place(city, last + RUN_GAP_MS, step, states[0].1));
        // A second into the slot: the step's own events (stamped at its start) are not ahead of the clock.
        let ask_ms = line.start_ms(city, step) + 1_000;
        let unix_seconds = ask_ms.div_euclid(1000);
        let first = self.asked;
        self.asked += states.len() as u64;
        let requests: Vec<pb::ActionRequest> = episodes
            .iter()
            .zip(states)
            .zip(first..)
            .map(|((&vehicle, &(cell, _)), id)| {
                let (lat, lng) = city.cell_center(cell);
                pb::ActionRequest {
                    request_id: format!("loop-{id}"),
                    vehicle_id: vehicle_id(vehicle),
                    lat,
                    lng,
                    unix_seconds,
                    timestamp_rfc3339: String::new(),
                    sample: true,
                    seed: Some(rng.random::<u64>()),
                }
            })
            .collect();
        let events = std::mem::take(&mut self.pending);
        let started = Instant::now();
        let rt = self.rt.clone();
        let answer = rt.block_on(self.ask(ask_ms, line, events, requests));
        self.stats.server_secs += started.elapsed().as_secs_f64();
        self.last_ms = ask_ms;
        // Read by the next question's reports: a pickup happens where its vehicle last asked.
        self.asked_from = episodes
            .iter()
            .copied()
            .zip(states.iter().map(|s| s.0))
            .collect();
        match answer {
            Ok(moves) => {
                self.stats.decisions += moves.len() as u64;
                moves
            }
            Err(e) => {
                // The world cannot stop mid-step: the robotaxis stay, and the report fails the run.
                self.stats.errors.push(format!("{e:#}"));
                self.stream = None;
                vec![Action::Stay; states.len()]
            }
        }
    }
}
