//! `cac-server`: serves a trained policy over HTTP (DESIGN.md §6).
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use tracing::info;

use cac_serve::policy::Policy;
use cac_serve::serve::core::PolicyCore;
use cac_serve::serve::inference::{BatchConfig, InferenceHandle};
use cac_serve::serve::snapshot::TrafficSnapshot;

#[derive(Parser, Debug)]
#[command(
    name = "cac-server",
    version,
    about = "Serves a passenger-seeking policy"
)]
struct Args {
    /// Checkpoint: a version folder, or a model folder whose `latest` names one.
    #[arg(long, env = "CAC_MODEL", default_value = "models/default")]
    model: PathBuf,
    #[arg(long, env = "CAC_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    http_addr: SocketAddr,
    /// Most states per forward pass.
    #[arg(long, env = "CAC_MAX_BATCH", default_value_t = 64)]
    max_batch: usize,
    /// Queued requests beyond which the server answers 429.
    #[arg(long, env = "CAC_QUEUE_CAPACITY", default_value_t = 4096)]
    queue_capacity: usize,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let args = Args::parse();
    let policy = Policy::load(&args.model, tch::Device::cuda_if_available())
        .with_context(|| format!("loading model {}", args.model.display()))?;
    info!(version = %policy.version(), algorithm = %policy.manifest.algorithm, "model loaded");
    let city = policy.manifest.city.clone();
    let inference = InferenceHandle::start(
        policy,
        BatchConfig {
            max_batch: args.max_batch,
            queue_capacity: args.queue_capacity,
            torch_threads: 1,
        },
    );
    let core = Arc::new(PolicyCore {
        city,
        traffic: Arc::new(TrafficSnapshot::empty()),
        inference,
    });
    let listener = tokio::net::TcpListener::bind(args.http_addr)
        .await
        .with_context(|| format!("binding {}", args.http_addr))?;
    info!(addr = %listener.local_addr()?, "HTTP listening");
    axum::serve(listener, cac_serve::serve::http::router(core))
        .with_graceful_shutdown(async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await?;
    Ok(())
}
