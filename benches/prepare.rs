//! Parse + grid throughput of `prepare` (rows/s): in-memory CSV chunks parsed in parallel, and the streaming
//! path from a gzip file (decompression on the reader thread, parsing on rayon).
use std::io::Write;

use cac_serve::prepare::reader::{parse_chunk, ChunkStream, ParseCtx};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rayon::prelude::*;

const ROWS: usize = 1_000_000;

/// Realistic rows: 500 plates, 30 s apart, positions on open cells of the Shenzhen preset.
fn csv(city: &cac_serve::city::City) -> String {
    let open: Vec<u32> = (0..city.num_cells())
        .filter(|&i| city.is_accessible(city.cell_of_id(i)))
        .collect();
    let mut s = String::with_capacity(ROWS * 40);
    for i in 0..ROWS {
        let plate = i / 2000;
        let (lat, lng) = city.cell_center(city.cell_of_id(open[(i * 7 + plate * 13) % open.len()]));
        let occ = (i / 40) % 2;
        s += &format!(
            "B{plate:05},{},{:.6},{:.6},{occ}\n",
            1_467_590_400 + (i % 2000) * 30,
            lng + 0.0001 * (i % 7) as f64,
            lat
        );
    }
    s
}

fn split_chunks(text: &[u8], size: usize) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < text.len() {
        let mut end = (start + size).min(text.len());
        while end < text.len() && text[end - 1] != b'\n' {
            end += 1;
        }
        out.push(&text[start..end]);
        start = end;
    }
    out
}

fn bench(c: &mut Criterion) {
    let city = cac_serve::synth::preset::shenzhen().city;
    let text = csv(&city);
    let ctx = ParseCtx {
        cols: cac_serve::prepare::reader::Columns::from_header(
            b"plate_id,timestamp,lng,lat,occupied",
        )
        .unwrap(),
        city: &city,
        tz: city.timezone.parse().unwrap(),
    };
    let chunks = split_chunks(text.as_bytes(), 4 << 20);
    let mut g = c.benchmark_group("prepare");
    g.sample_size(10);
    g.throughput(Throughput::Elements(ROWS as u64));
    g.bench_function("parse_grid_parallel", |b| {
        b.iter(|| {
            let n: usize = chunks
                .par_iter()
                .map(|ch| parse_chunk(ch, &ctx).recs.len())
                .sum();
            assert_eq!(n, ROWS);
        })
    });

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("gps.csv.gz");
    let mut enc = flate2::write::GzEncoder::new(
        std::fs::File::create(&path).unwrap(),
        flate2::Compression::fast(),
    );
    enc.write_all(b"plate_id,timestamp,lng,lat,occupied\n")
        .unwrap();
    enc.write_all(text.as_bytes()).unwrap();
    enc.finish().unwrap();
    g.bench_function("stream_gzip_parse_grid", |b| {
        b.iter(|| {
            let mut stream = ChunkStream::open(&path).unwrap();
            let mut n = 0;
            loop {
                let batch = stream.next_batch(4).unwrap();
                if batch.is_empty() {
                    break;
                }
                n += batch
                    .par_iter()
                    .map(|ch| parse_chunk(ch, &ctx).recs.len())
                    .sum::<usize>();
            }
            assert_eq!(n, ROWS);
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
