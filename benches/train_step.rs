//! Gradient steps per second of each algorithm at batch 64 and 256 on the authors' conv encoder (and the MLP
//! option), over a resident buffer of random transitions: the real update path, minibatch gather included.
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use tch::Device;

use cac_serve::features::{Normalization, Schema};
use cac_serve::nn::EncoderKind;
use cac_serve::rl::algos;
use cac_serve::rl::buffer::{OfflineBuffer, TransitionRows};
use cac_serve::rl::config::{Algo, HyperParams};

fn buffer() -> OfflineBuffer {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let states = 20_000usize;
    let feats: Vec<f32> = (0..states * Schema::V1.len())
        .map(|_| rng.random::<f32>())
        .collect();
    let mut rows = TransitionRows::default();
    for _ in 0..100_000 {
        let s = rng.random_range(0..states as i64);
        rows.push(
            s,
            rng.random_range(0..10),
            rng.random::<f32>(),
            rng.random_range(0..states as i64),
            rng.random_bool(0.05),
        );
    }
    OfflineBuffer::new(
        Schema::V1,
        &feats,
        &Normalization::identity(Schema::V1),
        &rows,
        Device::cuda_if_available(),
    )
    .unwrap()
}

fn bench(c: &mut Criterion) {
    let threads: i32 = std::env::var("CAC_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    let buf = buffer();
    for encoder in [EncoderKind::Conv, EncoderKind::Mlp] {
        let hidden = if encoder == EncoderKind::Conv {
            64
        } else {
            256
        };
        let mut group = c.benchmark_group(format!("train_step/{encoder:?}").to_lowercase());
        group.throughput(Throughput::Elements(1));
        // CAC also with its step on one thread (`split_step` off), for the comparison in BENCHMARKS.md.
        let runs = [
            (Algo::Cac, true),
            (Algo::Cac, false),
            (Algo::Sac, true),
            (Algo::Cql, true),
            (Algo::Bc, true),
        ];
        for (algo, split_step) in runs {
            for batch in [64i64, 256] {
                let mut hp = HyperParams::default();
                hp.offline.batch = batch;
                hp.common.encoder = encoder;
                hp.common.hidden = hidden;
                hp.runtime.threads = threads;
                hp.runtime.split_step = split_step;
                // As the trainer does: a split step gives each half its share of the threads.
                tch::set_num_threads(hp.intra_op_threads(algo, buf.device));
                let offline = algo.offline().expect("an offline algorithm");
                let mut learner = algos::build(offline, &hp, buf.minibatches(batch, 7));
                let mut step = 0u64;
                let name = if split_step {
                    algo.name().to_string()
                } else {
                    format!("{}-unsplit", algo.name())
                };
                group.bench_with_input(BenchmarkId::new(name, batch), &batch, |bench, _| {
                    bench.iter(|| {
                        // A step as the trainer runs it: the seeded minibatch's gather, then the update.
                        step += 1;
                        learner.step(step)
                    })
                });
            }
        }
        group.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
