//! Assembles and starts the whole server from a [`ServeConfig`]: store, snapshot feed, model, inference
//! thread, core, and the HTTP, gRPC and admin listeners. Used by the binary and by the integration tests.
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, Context};
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;

use crate::config::ServeConfig;
use crate::control::admin;
use crate::control::fleet::Fleet;
use crate::features::snapshot::TrafficFeed;
use crate::openapi;
use crate::ops::clock::Clock;
use crate::ops::listen::{self, HttpLimits};
use crate::ops::{metrics, shutdown};
use crate::proto::{self, policy_service_server::PolicyServiceServer};
use crate::serving::core::{CoreOptions, PolicyCore};
use crate::serving::decisions::DecisionLog;
use crate::serving::inference::{BatchConfig, InferenceHandle};
use crate::serving::ingest::IngestGate;
use crate::serving::models::ModelRegistry;
use crate::store::{import, redact, Store};
use crate::transport::grpc::PolicyGrpc;
use crate::transport::grpc_metrics::GrpcMetricsLayer;
use crate::transport::{api, http};

pub struct Server;

/// A running server: its bound addresses, its core, and the means to stop it.
pub struct ServerHandle {
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    /// None when admin is disabled (no token).
    pub admin_addr: Option<SocketAddr>,
    pub core: Arc<PolicyCore>,
    /// This replica's part in the fleet (deployment follower and heartbeat).
    pub fleet: Arc<Fleet>,
    stop: watch::Sender<bool>,
    tasks: Vec<(&'static str, JoinHandle<anyhow::Result<()>>)>,
    grace: Duration,
    drain: Duration,
    health: tonic_health::server::HealthReporter,
}

async fn bind(addr: SocketAddr, what: &str) -> anyhow::Result<TcpListener> {
    TcpListener::bind(addr)
        .await
        .with_context(|| format!("cannot listen for {what} on {addr}"))
}

impl Server {
    /// Starts everything, failing fast (with a message naming the cause) on a bad config, a missing or
    /// invalid model, an unreachable store or a busy port.
    pub async fn start(config: ServeConfig) -> anyhow::Result<ServerHandle> {
        config
            .validate()
            .map_err(|e| anyhow!("invalid configuration: {e}"))?;
        metrics::install();
        let device = config.device().map_err(|e| anyhow!(e))?;
        let admin_secret = config.admin_secret().map_err(|e| anyhow!(e))?;
        let ingest_secret = config.ingest_secret().map_err(|e| anyhow!(e))?;
        if ingest_secret.is_none() {
            tracing::warn!("traffic ingestion disabled: CAC_INGEST_TOKEN is not set");
        }

        let url = config.store_url();
        if config.database_url.is_none() {
            std::fs::create_dir_all(&config.data_dir)
                .with_context(|| format!("creating data dir {}", config.data_dir.display()))?;
        }
        let max_age = Duration::from_secs(config.max_live_age_secs);
        let clock = if config.driven_clock {
            tracing::warn!(
                "driven clock: this server's time is set by PUT /admin/v1/clock (simulation only)"
            );
            Clock::driven(chrono::Utc::now().timestamp_millis())
        } else {
            Clock::wall()
        };
        let feed = open_feed(&url, max_age, config.snapshot_path(), &config.model, clock).await?;
        let store = feed.store().clone();

        let inference = InferenceHandle::start(BatchConfig {
            max_batch: config.max_batch,
            max_wait: Duration::from_micros(config.max_wait_us),
            queue_capacity: config.queue_capacity,
            torch_threads: config.torch_threads,
            inline_states: config.inline_states,
            max_in_flight_states: config.max_in_flight_states,
            forward_memo_entries: config.forward_memo_entries,
        });
        let models = ModelRegistry::start(
            config.model.clone(),
            config.model_dir.clone(),
            device,
            inference,
            config.allow_other_city,
        )
        .await
        .map_err(|e| anyhow!("cannot serve model {}: {e}", config.model.display()))?
        .requiring_ope(config.require_ope_gate.then(|| store.clone()));
        let model = models.active();
        tracing::info!(model = %model.label(), algorithm = %model.algorithm, city = %model.city.name, "model loaded");
        if let Ok(Some(city)) = store.meta("profile_city").await {
            if city != model.city.name {
                tracing::warn!(profile_city = %city, model_city = %model.city.name,
                    "the traffic profile was imported for another city than the model's");
            }
        }
        let (stop, stop_rx) = watch::channel(false);
        let mut tasks: Vec<(&'static str, JoinHandle<anyhow::Result<()>>)> = Vec::new();
        let decisions = if config.no_decision_log {
            None
        } else {
            let retention = Duration::from_secs(config.decision_retention_hours * 3600);
            let flush = Duration::from_millis(config.decision_log_flush_ms.max(1));
            let (log, task) = DecisionLog::start(
                store.clone(),
                (config.decision_buffer, retention, flush),
                stop_rx.clone(),
                feed.clock().clone(),
            );
            tasks.push((
                "decision-log",
                tokio::spawn(async move {
                    task.await?;
                    Ok(())
                }),
            ));
            Some(log)
        };
        let core = Arc::new(PolicyCore::new(
            Arc::new(models),
            feed.clone(),
            CoreOptions {
                mask_actions: !config.no_action_mask,
                request_timeout: config.request_timeout(),
                max_states_per_request: config.max_states_per_request,
                fleet_aware: config.fleet_aware,
            },
            IngestGate::new(
                ingest_secret.as_ref(),
                config.ingest_rate,
                config.max_observations_per_request,
            ),
            decisions,
        ));

        let fleet = Arc::new(Fleet::new(
            store.clone(),
            core.models().clone(),
            config.model_dir.clone(),
            config.replica_id(),
            model.name.clone(),
        ));
        // Come up on what the fleet serves: a replica started after a rollout takes the deployed version
        // before it listens (a store that does not answer is retried by the follower task).
        match tokio::time::timeout(Duration::from_secs(10), fleet.follow_once()).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::warn!(error = %e, "cannot read the fleet deployment at start"),
            Err(_) => tracing::warn!("the fleet deployment did not answer within 10 s at start"),
        }

        let http_listener = bind(config.http_addr, "HTTP").await?;
        let grpc_listener = bind(config.grpc_addr, "gRPC").await?;
        let admin_listener = match &admin_secret {
            Some(_) => Some(bind(config.admin_addr, "admin").await?),
            None => {
                tracing::warn!("admin API disabled: CAC_ADMIN_TOKEN is not set (models cannot be swapped at runtime)");
                None
            }
        };
        let http_addr = http_listener.local_addr()?;
        let grpc_addr = grpc_listener.local_addr()?;
        let admin_addr = admin_listener
            .as_ref()
            .map(|l| l.local_addr())
            .transpose()?;

        let refresh = Duration::from_millis(config.refresh_interval_ms);
        let feed_task = feed.clone();
        let rx = stop_rx.clone();
        tasks.push((
            "traffic-refresh",
            tokio::spawn(async move {
                feed_task.run(refresh, rx).await;
                Ok(())
            }),
        ));

        let (fleet_task, fleet_core, rx) = (fleet.clone(), core.clone(), stop_rx.clone());
        let poll = Duration::from_millis(config.fleet_poll_ms.max(10));
        tasks.push((
            "fleet",
            tokio::spawn(async move {
                fleet_task.run(fleet_core, poll, rx).await;
                Ok(())
            }),
        ));

        let limits = HttpLimits {
            max_connections: config.max_connections,
            header_timeout: Duration::from_secs(config.header_timeout_secs.max(1)),
            max_streams: GRPC_MAX_STREAMS,
        };
        let app = public_router(core.clone(), config.body_limit_bytes);
        let mut rx = stop_rx.clone();
        tasks.push((
            "http",
            tokio::spawn(async move {
                listen::serve(http_listener, app, limits, async move {
                    shutdown::wait(&mut rx).await
                })
                .await;
                Ok(())
            }),
        ));

        let (health, health_service) = tonic_health::server::health_reporter();
        let (reporter, rx) = (health.clone(), stop_rx.clone());
        tasks.push((
            "grpc-health",
            tokio::spawn(report_health(core.clone(), reporter, rx)),
        ));
        // Reflection in both versions (many clients still speak only v1alpha), listing health too.
        let reflection = || {
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        };
        let reflection_v1 = reflection()
            .build_v1()
            .context("building gRPC reflection")?;
        let reflection_v1alpha = reflection()
            .build_v1alpha()
            .context("building gRPC reflection")?;
        let policy_service = PolicyServiceServer::new(PolicyGrpc::new(
            core.clone(),
            stop_rx.clone(),
            config.stream_message_rate,
        ))
        .max_decoding_message_size(config.body_limit_bytes);
        let mut rx = stop_rx.clone();
        tasks.push((
            "grpc",
            tokio::spawn(async move {
                tonic::transport::Server::builder()
                    .max_concurrent_streams(GRPC_MAX_STREAMS)
                    .concurrency_limit_per_connection(GRPC_MAX_STREAMS as usize)
                    .initial_stream_window_size(GRPC_STREAM_WINDOW)
                    .initial_connection_window_size(GRPC_STREAM_WINDOW * GRPC_MAX_STREAMS)
                    .http2_keepalive_interval(Some(limits.header_timeout))
                    .http2_keepalive_timeout(Some(limits.header_timeout))
                    .tcp_keepalive(Some(Duration::from_secs(60)))
                    .layer(GrpcMetricsLayer)
                    .add_service(health_service)
                    .add_service(reflection_v1)
                    .add_service(reflection_v1alpha)
                    .add_service(policy_service)
                    .serve_with_incoming_shutdown(
                        TcpIncoming::from(grpc_listener).with_nodelay(Some(true)),
                        async move { shutdown::wait(&mut rx).await },
                    )
                    .await
                    .context("gRPC server")
            }),
        ));

        if let (Some(listener), Some(token)) = (admin_listener, admin_secret.as_ref()) {
            let app = admin::router(core.clone(), fleet.clone(), token, config.body_limit_bytes);
            let mut rx = stop_rx.clone();
            tasks.push((
                "admin",
                tokio::spawn(async move {
                    listen::serve(listener, app, limits, async move {
                        shutdown::wait(&mut rx).await
                    })
                    .await;
                    Ok(())
                }),
            ));
        }
        tracing::info!(%http_addr, %grpc_addr, admin_addr = ?admin_addr, "cac-server listening");
        Ok(ServerHandle {
            http_addr,
            grpc_addr,
            admin_addr,
            core,
            fleet,
            stop,
            tasks,
            grace: Duration::from_secs(config.shutdown_grace_secs),
            drain: Duration::from_secs(config.shutdown_drain_secs),
            health,
        })
    }
}

/// The traffic feed: from the store, or, when the store cannot be reached or read at start and a snapshot was
/// kept on local disk, from that snapshot (degraded) with a store that connects once it is back.
async fn open_feed(
    url: &str,
    max_age: Duration,
    snapshot: Option<std::path::PathBuf>,
    model: &std::path::Path,
    clock: Clock,
) -> anyhow::Result<Arc<TrafficFeed>> {
    let failed = match Store::connect(url).await {
        Ok(store) => {
            tracing::info!(store = %redact(url), backend = store.backend(), "traffic store ready");
            match import::seed_from_model(&store, model).await {
                Ok(Some(r)) => {
                    tracing::info!(city = %r.city, rows = r.rows, version = r.profile_version,
                    "empty traffic store seeded with the model's bundled training profile")
                }
                Ok(None) => {}
                Err(e) => {
                    tracing::warn!(error = %e, "cannot seed the empty traffic store from the model")
                }
            }
            match TrafficFeed::start(store, max_age, snapshot.clone(), clock.clone()).await {
                Ok(feed) => return Ok(feed),
                Err(e) => anyhow!(e).context("reading the traffic store"),
            }
        }
        Err(e) => anyhow!(e),
    };
    let kept = snapshot
        .as_deref()
        .and_then(crate::features::persist::read)
        .map(|k| crate::features::snapshot::TrafficSnapshot::from_kept(&k, max_age, "disk"));
    let Some(kept) = kept else {
        return Err(failed);
    };
    tracing::warn!(error = %format!("{failed:#}"), profile_entries = kept.len(), live_entries = kept.live_len(),
        "traffic store unavailable at start: serving the snapshot kept on local disk (degraded)");
    let store = Store::connect_lazy(url)?;
    Ok(TrafficFeed::start_degraded(
        store,
        max_age,
        snapshot,
        kept,
        format!("{failed:#}"),
        clock,
    ))
}

/// HTTP/2 streams in flight on one connection (gRPC and h2c alike).
const GRPC_MAX_STREAMS: u32 = 256;

/// Bytes one gRPC stream may send before the server reads them (HTTP/2's default, ~600 states). The
/// connection's window is this for every stream it may carry, so a stream the server stops reading (paced
/// over its budget) holds only its own window: with hyper's default of one 1 MiB window for both, one
/// paced stream filled the connection's and slowed every other stream on it to the paced one's pace
/// (loadgen grpc-fair: the p99 of 100 well-behaved streams went from ~1 ms to 67 ms beside a flooder).
const GRPC_STREAM_WINDOW: u32 = 65_535;

/// Keeps gRPC health equal to `/readyz`: both come from [`PolicyCore::readiness`], checked every second
/// (a degraded server stays SERVING, as it stays in rotation), until shutdown.
async fn report_health(
    core: Arc<PolicyCore>,
    health: tonic_health::server::HealthReporter,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<()> {
    loop {
        let ready = core.readiness().await.ready;
        if ready {
            health
                .set_serving::<PolicyServiceServer<PolicyGrpc>>()
                .await;
            health.set_service_status("", ServingStatus::Serving).await;
        } else {
            health
                .set_not_serving::<PolicyServiceServer<PolicyGrpc>>()
                .await;
            health
                .set_service_status("", ServingStatus::NotServing)
                .await;
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs(1)) => {}
            _ = shutdown::wait(&mut stop) => return Ok(()),
        }
    }
}

impl ServerHandle {
    /// Stops accepting, lets in-flight HTTP requests and gRPC streams finish (up to the grace period), then
    /// returns. Streams end after the reply to the message they are working on.
    ///
    /// First the drain window: readiness and gRPC health turn not-ready while requests are still served, so
    /// a load balancer takes the replica out of rotation without a failed request.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        self.core.start_draining();
        self.health
            .set_not_serving::<PolicyServiceServer<PolicyGrpc>>()
            .await;
        self.health
            .set_service_status("", ServingStatus::NotServing)
            .await;
        if !self.drain.is_zero() {
            tracing::info!(
                drain_secs = self.drain.as_secs(),
                "draining: reporting not ready"
            );
            tokio::time::sleep(self.drain).await;
        }
        let _ = self.stop.send(true);
        let deadline = tokio::time::Instant::now() + self.grace;
        let mut first_err = None;
        for (name, mut task) in self.tasks {
            match tokio::time::timeout_at(deadline, &mut task).await {
                Ok(Ok(Ok(()))) => {}
                Ok(Ok(Err(e))) => {
                    tracing::error!(task = name, error = %e, "task failed");
                    first_err.get_or_insert(e);
                }
                Ok(Err(e)) => {
                    first_err.get_or_insert(anyhow!("{name} task panicked: {e}"));
                }
                Err(_) => {
                    tracing::warn!(
                        task = name,
                        "grace period over; closing remaining connections"
                    );
                    task.abort();
                }
            }
        }
        // The last snapshot stays on local disk for a start while the store is down.
        self.core.traffic().persist().await;
        self.core.traffic().store().close().await;
        tracing::info!("cac-server stopped");
        first_err.map_or(Ok(()), Err)
    }

    /// Serves until ctrl-c or SIGTERM, then shuts down gracefully.
    pub async fn run_until_signal(self) -> anyhow::Result<()> {
        shutdown::os_signal().await;
        self.shutdown().await
    }
}

/// The public HTTP router: the policy, traffic and operations routes and the OpenAPI document, each route
/// counted and timed, with request ids and a tracing span per request.
pub fn public_router(core: Arc<PolicyCore>, body_limit: usize) -> axum::Router {
    let routes = http::routes().merge(openapi::routes()).tracked();
    api::with_common_layers(routes.with_state(core), body_limit)
}
