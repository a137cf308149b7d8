//! `cac-server`: serves a trained policy over HTTP and gRPC; the command line is `cac_server::cli`.
use clap::Parser;

/// jemalloc for Rust and, unprefixed, for libtorch, which allocates for every tensor op (glibc's malloc was a
/// fifth of the request path's CPU under load).
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = cac_server::cli::Cli::parse();
    cac_server::cli::init_logging(cli.log_json());
    cac_server::cli::run(cli).await
}
