//! The server's configuration: one struct that is both the `cac-server` command line (every flag also from
//! `CAC_` + the flag in upper case) and what tests build directly.
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::ops::auth::{Secret, MIN_SECRET_LEN};

/// `cac-server [serve]` flags. [`ServeConfig::default`] equals the command line with no flags and no env.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// Checkpoint served at start: a version folder, or a model folder whose `latest` names one.
    #[arg(long, env = "CAC_MODEL", default_value = "models/default")]
    pub model: PathBuf,
    /// The only folder admin `LoadModel` loads from (`<model-dir>/<name>/<version>`).
    #[arg(long, env = "CAC_MODEL_DIR", default_value = "models")]
    pub model_dir: PathBuf,
    /// Traffic-feature store: `sqlite://PATH` or `postgres://...`; default a SQLite file under `--data-dir`.
    #[arg(long, env = "CAC_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Folder for the default SQLite store and the snapshot's copy on local disk.
    #[arg(long, env = "CAC_DATA_DIR", default_value = "data")]
    pub data_dir: PathBuf,
    /// Where the traffic snapshot is kept on local disk (default `<data-dir>/traffic-snapshot.json`): when
    /// the store cannot be reached at start, the server starts from it, degraded.
    #[arg(long, env = "CAC_SNAPSHOT_FILE")]
    pub snapshot_file: Option<PathBuf>,
    /// Keep no snapshot on local disk (a store that is down at start then stops the start).
    #[arg(long, env = "CAC_NO_SNAPSHOT_FILE")]
    pub no_snapshot_file: bool,
    #[arg(long, env = "CAC_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    #[arg(long, env = "CAC_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// Admin listener (HTTP admin routes and gRPC AdminService); keep it on loopback or a private network.
    #[arg(long, env = "CAC_ADMIN_ADDR", default_value = "127.0.0.1:9090")]
    pub admin_addr: SocketAddr,
    /// Bearer token for the admin listener; admin is disabled when neither it nor `--admin-token-file` is
    /// set. Prefer the file (or the environment): a flag's value is visible to anyone who can run `ps`.
    #[arg(long, env = "CAC_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<Secret>,
    /// A file holding the admin token (a mounted Secret); wins over `--admin-token`.
    #[arg(long, env = "CAC_ADMIN_TOKEN_FILE")]
    pub admin_token_file: Option<PathBuf>,
    /// Bearer token that `POST /v1/traffic` and gRPC `IngestTraffic` require; ingestion is refused when
    /// neither it nor `--ingest-token-file` is set.
    #[arg(long, env = "CAC_INGEST_TOKEN", hide_env_values = true)]
    pub ingest_token: Option<Secret>,
    /// A file holding the ingest token; wins over `--ingest-token`.
    #[arg(long, env = "CAC_INGEST_TOKEN_FILE")]
    pub ingest_token_file: Option<PathBuf>,
    /// Observations per second the ingest credential may write (a token bucket holding one full batch).
    #[arg(long, env = "CAC_INGEST_RATE", default_value_t = 20_000)]
    pub ingest_rate: u32,
    /// Most states in one forward pass (1 turns batching off).
    #[arg(long, env = "CAC_MAX_BATCH", default_value_t = 64)]
    pub max_batch: usize,
    /// How long the inference thread waits to fill a batch, in microseconds (0 = run what is queued).
    #[arg(long, env = "CAC_MAX_WAIT_US", default_value_t = 0)]
    pub max_wait_us: u64,
    /// Queued states beyond which requests are refused with 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "CAC_QUEUE_CAPACITY", default_value_t = 4096)]
    pub queue_capacity: usize,
    /// Requests of at most this many states run the actor inline on their own worker (CPU only: the actor's
    /// host form), for latency; larger ones, and every one when 0, are batched on the inference thread,
    /// which serves more states per second at saturation.
    #[arg(long, env = "CAC_INLINE_STATES", default_value_t = 8)]
    pub inline_states: usize,
    /// One-state forward passes remembered by their exact input (model, feature bits, mask): the vehicles of
    /// one cell asking in one slot send the same row, and a hit answers it without the pass, bit for bit as
    /// the pass would (`serving/memo.rs`). 0 turns it off. About 1.4 KB an entry for a v3 model.
    #[arg(long, env = "CAC_FORWARD_MEMO_ENTRIES", default_value_t = 8192)]
    pub forward_memo_entries: usize,
    /// States admitted and not yet answered (inline or queued) beyond which requests are refused at once
    /// with 429 / RESOURCE_EXHAUSTED: the admission limit in front of every inference path.
    #[arg(long, env = "CAC_MAX_IN_FLIGHT_STATES", default_value_t = 1024)]
    pub max_in_flight_states: usize,
    /// Per-request deadline for inference, in milliseconds (504 / DEADLINE_EXCEEDED past it).
    #[arg(long, env = "CAC_REQUEST_TIMEOUT_MS", default_value_t = 2000)]
    pub request_timeout_ms: u64,
    /// libtorch intra-op threads of the inference thread.
    #[arg(long, env = "CAC_TORCH_THREADS", default_value_t = 1)]
    pub torch_threads: i32,
    /// `cpu`, `cuda` or `auto` (CUDA when available).
    #[arg(long, env = "CAC_DEVICE", default_value = "auto")]
    pub device: String,
    /// Most states in one `POST /v1/actions`.
    #[arg(long, env = "CAC_MAX_STATES_PER_REQUEST", default_value_t = 256)]
    pub max_states_per_request: usize,
    /// Most observations in one `POST /v1/traffic` / `IngestTraffic`.
    #[arg(
        long,
        env = "CAC_MAX_OBSERVATIONS_PER_REQUEST",
        default_value_t = 10_000
    )]
    pub max_observations_per_request: usize,
    /// Request body limit of the HTTP listeners, in bytes.
    #[arg(long, env = "CAC_BODY_LIMIT_BYTES", default_value_t = 1 << 20)]
    pub body_limit_bytes: usize,
    /// How often the in-memory traffic snapshot is refreshed from the store, in milliseconds.
    #[arg(long, env = "CAC_REFRESH_INTERVAL_MS", default_value_t = 1000)]
    pub refresh_interval_ms: u64,
    /// Live values older than this fall back to the historical profile.
    #[arg(long, env = "CAC_MAX_LIVE_AGE_SECS", default_value_t = 900)]
    pub max_live_age_secs: u64,
    /// Let an admin load a model trained for another city (grid, bounding box or time zone) than the
    /// serving one; by default such a load is refused, since every request of the fleet would then fail.
    #[arg(long, env = "CAC_ALLOW_OTHER_CITY")]
    pub allow_other_city: bool,
    /// Let a model answer vehicles (a load or hot swap, a canary, a promotion, a deployment followed) only
    /// when the off-policy gate has passed that version (a verdict in the store, from an `ope_report` sent
    /// with the request or from `cac-server deploy --require-ope`). The model given at start, a shadow and
    /// a rollback are not gated.
    #[arg(long, env = "CAC_REQUIRE_OPE_GATE")]
    pub require_ope_gate: bool,
    /// Serve the raw distribution, without masking moves that leave the grid or enter inaccessible cells.
    #[arg(long, env = "CAC_NO_ACTION_MASK")]
    pub no_action_mask: bool,
    /// Treat the vehicles this replica answers as one fleet: a vehicle's distribution is discounted by the
    /// cells the fleet's other vehicles were just sent to (`cac_core::crowding`; requests need a
    /// `vehicle_id`). Off by default: what the mixed world scores as "fleet-aware".
    #[arg(long, env = "CAC_FLEET_AWARE")]
    pub fleet_aware: bool,
    /// Run on a clock that `PUT /admin/v1/clock` sets instead of the wall clock (it starts at the wall
    /// time): for simulations that drive a real server through simulated days (`cac-loop`), never for a
    /// fleet. Every time rule (live age, expiry, ingest skew, decision times) reads this clock.
    #[arg(long, env = "CAC_DRIVEN_CLOCK")]
    pub driven_clock: bool,
    /// On shutdown, how long the server keeps serving while reporting not ready (so a load balancer takes
    /// it out of rotation) before it stops accepting.
    #[arg(long, env = "CAC_SHUTDOWN_DRAIN_SECS", default_value_t = 5)]
    pub shutdown_drain_secs: u64,
    /// Most open connections per HTTP listener; further ones wait in the accept backlog.
    #[arg(long, env = "CAC_MAX_CONNECTIONS", default_value_t = 10_000)]
    pub max_connections: usize,
    /// Do not record served decisions in the store's `decisions` table.
    #[arg(long, env = "CAC_NO_DECISION_LOG")]
    pub no_decision_log: bool,
    /// Decisions queued for the log at most; beyond it a decision is dropped from the log (counted in
    /// `cac_decisions_dropped_total`), never waited for.
    #[arg(long, env = "CAC_DECISION_BUFFER", default_value_t = 65_536)]
    pub decision_buffer: usize,
    /// The longest a decision waits before the log's writer appends it, in milliseconds; it appends sooner
    /// once 256 rows have queued, so that no append holds a core for long (the paced tail).
    #[arg(long, env = "CAC_DECISION_LOG_FLUSH_MS", default_value_t = 100)]
    pub decision_log_flush_ms: u64,
    /// Decisions older than this are deleted from the log.
    #[arg(long, env = "CAC_DECISION_RETENTION_HOURS", default_value_t = 168)]
    pub decision_retention_hours: u64,
    /// This replica's name in the fleet view (`GET /admin/v1/fleet`); default: the host name (a
    /// Kubernetes pod's name) and a random suffix.
    #[arg(long, env = "CAC_REPLICA_ID")]
    pub replica_id: Option<String>,
    /// How often the replica checks the fleet deployment and writes its heartbeat, in milliseconds
    /// (on PostgreSQL a NOTIFY wakes it at once as well).
    #[arg(long, env = "CAC_FLEET_POLL_MS", default_value_t = 2000)]
    pub fleet_poll_ms: u64,
    /// Messages per second one gRPC `StreamActions` stream may send (burst the same); a stream over the
    /// budget is paced (not read until the budget refills; HTTP/2 flow control slows its sender), never
    /// refused. 0 = no budget.
    /// A vehicle sends about one a second; the default leaves room for gateways that multiplex many.
    #[arg(long, env = "CAC_STREAM_MESSAGE_RATE", default_value_t = 2000)]
    pub stream_message_rate: u32,
    /// How long a client may take to send a request's headers, and an idle keep-alive connection may
    /// stay open, in seconds (a slowloris client is cut off after it).
    #[arg(long, env = "CAC_HEADER_TIMEOUT_SECS", default_value_t = 10)]
    pub header_timeout_secs: u64,
    /// How long shutdown waits for in-flight requests and streams before closing them.
    #[arg(long, env = "CAC_SHUTDOWN_GRACE_SECS", default_value_t = 10)]
    pub shutdown_grace_secs: u64,
    /// Log as JSON lines.
    #[arg(long, env = "CAC_LOG_JSON")]
    pub log_json: bool,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            model: "models/default".into(),
            model_dir: "models".into(),
            database_url: None,
            data_dir: "data".into(),
            snapshot_file: None,
            no_snapshot_file: false,
            http_addr: ([127, 0, 0, 1], 8080).into(),
            grpc_addr: ([127, 0, 0, 1], 50051).into(),
            admin_addr: ([127, 0, 0, 1], 9090).into(),
            admin_token: None,
            admin_token_file: None,
            ingest_token: None,
            ingest_token_file: None,
            ingest_rate: 20_000,
            max_batch: 64,
            max_wait_us: 0,
            queue_capacity: 4096,
            inline_states: 8,
            forward_memo_entries: 8192,
            max_in_flight_states: 1024,
            request_timeout_ms: 2000,
            torch_threads: 1,
            device: "auto".into(),
            max_states_per_request: 256,
            max_observations_per_request: 10_000,
            body_limit_bytes: 1 << 20,
            refresh_interval_ms: 1000,
            max_live_age_secs: 900,
            allow_other_city: false,
            require_ope_gate: false,
            no_action_mask: false,
            fleet_aware: false,
            driven_clock: false,
            shutdown_drain_secs: 5,
            max_connections: 10_000,
            stream_message_rate: 2000,
            replica_id: None,
            fleet_poll_ms: 2000,
            no_decision_log: false,
            decision_log_flush_ms: 100,
            decision_buffer: 65_536,
            decision_retention_hours: 168,
            header_timeout_secs: 10,
            shutdown_grace_secs: 10,
            log_json: false,
        }
    }
}

impl ServeConfig {
    /// Ephemeral loopback ports everywhere: what tests start from.
    pub fn ephemeral(model: impl Into<PathBuf>, database_url: impl Into<String>) -> ServeConfig {
        let any = ([127, 0, 0, 1], 0).into();
        ServeConfig {
            model: model.into(),
            database_url: Some(database_url.into()),
            http_addr: any,
            grpc_addr: any,
            admin_addr: any,
            shutdown_drain_secs: 0,
            // Tests share the working directory: none keeps a snapshot unless it asks for one.
            no_snapshot_file: true,
            ..ServeConfig::default()
        }
    }

    /// `--replica-id`, or the host name (`HOSTNAME`, which Kubernetes sets to the pod's name) with a
    /// random suffix, so that several processes on one host are told apart.
    pub fn replica_id(&self) -> String {
        if let Some(id) = &self.replica_id {
            return id.clone();
        }
        let host = std::env::var("HOSTNAME")
            .ok()
            .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "cac-server".into());
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let salt = (nanos ^ std::process::id().rotate_left(16)) & 0xff_ffff;
        format!("{host}-{salt:06x}")
    }

    /// The store URL: `--database-url`, or the default SQLite file under `--data-dir`.
    pub fn store_url(&self) -> String {
        match &self.database_url {
            Some(u) => u.clone(),
            None => format!(
                "sqlite://{}",
                self.data_dir.join("cac-traffic.sqlite").display()
            ),
        }
    }

    /// The snapshot's file on local disk, unless turned off.
    pub fn snapshot_path(&self) -> Option<PathBuf> {
        if self.no_snapshot_file && self.snapshot_file.is_none() {
            return None;
        }
        Some(
            self.snapshot_file
                .clone()
                .unwrap_or_else(|| self.data_dir.join("traffic-snapshot.json")),
        )
    }

    pub fn device(&self) -> Result<tch::Device, String> {
        cac_core::device::parse(&self.device)
    }

    /// The admin token: from `--admin-token-file` when given, else `--admin-token`.
    pub fn admin_secret(&self) -> Result<Option<Secret>, String> {
        secret(&self.admin_token, &self.admin_token_file)
    }

    /// The ingest token: from `--ingest-token-file` when given, else `--ingest-token`.
    pub fn ingest_secret(&self) -> Result<Option<Secret>, String> {
        secret(&self.ingest_token, &self.ingest_token_file)
    }

    pub fn request_timeout(&self) -> Duration {
        Duration::from_millis(self.request_timeout_ms.max(1))
    }

    /// Checks what clap cannot: ranges and combinations. Start-up fails with this message.
    pub fn validate(&self) -> Result<(), String> {
        if self.max_batch == 0 {
            return Err("--max-batch must be at least 1".into());
        }
        if self.queue_capacity == 0 {
            return Err("--queue-capacity must be at least 1".into());
        }
        if self.max_wait_us > 1_000_000 {
            return Err("--max-wait-us must be at most 1000000 (1 s)".into());
        }
        if self.torch_threads < 1 {
            return Err("--torch-threads must be at least 1".into());
        }
        if self.max_states_per_request == 0 || self.max_observations_per_request == 0 {
            return Err(
                "--max-states-per-request and --max-observations-per-request must be >= 1".into(),
            );
        }
        if self.max_in_flight_states < self.max_states_per_request {
            return Err(
                "--max-in-flight-states must be at least --max-states-per-request (or a full request could never be admitted)"
                    .into(),
            );
        }
        if self.refresh_interval_ms == 0 {
            return Err("--refresh-interval-ms must be at least 1".into());
        }
        if self.body_limit_bytes < 1024 {
            return Err("--body-limit-bytes must be at least 1024".into());
        }
        for (name, secret) in [
            ("the admin token", self.admin_secret()?),
            ("the ingest token", self.ingest_secret()?),
        ] {
            if secret.is_some_and(|s| s.len() < MIN_SECRET_LEN) {
                return Err(format!(
                    "{name} must be at least {MIN_SECRET_LEN} characters"
                ));
            }
        }
        if self.ingest_rate == 0 {
            return Err("--ingest-rate must be at least 1".into());
        }
        let url = self.store_url();
        if !(url.starts_with("sqlite:")
            || url.starts_with("postgres://")
            || url.starts_with("postgresql://"))
        {
            return Err(format!(
                "--database-url must start with sqlite:// or postgres://, got {}",
                crate::store::redact(&url)
            ));
        }
        self.device().map(|_| ())
    }
}

fn secret(value: &Option<Secret>, file: &Option<PathBuf>) -> Result<Option<Secret>, String> {
    match file {
        Some(path) => Secret::from_file(path).map(Some),
        None => Ok(value.clone().filter(|s| !s.is_empty())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeConfig,
    }

    #[test]
    fn default_matches_the_command_line_defaults() {
        // Only meaningful when no CAC_ variable is set in the environment running the tests.
        if std::env::vars().any(|(k, _)| k.starts_with("CAC_") && k != "CAC_TEST_POSTGRES_URL") {
            eprintln!("skipping: CAC_ variables set");
            return;
        }
        let cli = Cli::parse_from(["cac-server"]);
        assert_eq!(cli.serve, ServeConfig::default());
        assert!(ServeConfig::default().validate().is_ok());
    }

    #[test]
    fn validation_names_the_flag() {
        let c = ServeConfig {
            max_batch: 0,
            ..ServeConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("--max-batch"));
        let c = ServeConfig {
            database_url: Some("mysql://x".into()),
            ..ServeConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("--database-url"));
        let c = ServeConfig {
            ingest_token: Some("short".parse().unwrap()),
            ..ServeConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("ingest token"));
    }

    #[test]
    fn a_token_file_wins_and_is_trimmed() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("token");
        std::fs::write(&file, "from-the-file-0123456789\n").unwrap();
        let c = ServeConfig {
            admin_token: Some("from-the-flag-0123456789".parse().unwrap()),
            admin_token_file: Some(file),
            ..ServeConfig::default()
        };
        let s = c.admin_secret().unwrap().unwrap();
        assert_eq!(s.expose(), "from-the-file-0123456789");
        assert!(!format!("{c:?}").contains("from-the-flag"));
    }
}
