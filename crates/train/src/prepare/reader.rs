//! Streaming the GPS CSV: plain or gzip (detected by magic bytes), read in newline-aligned chunks by a reader
//! thread and parsed in parallel into compact records; bad rows are counted by reason, never kept.
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc};

use anyhow::{bail, Context, Result};
use chrono::{NaiveDate, Offset, TimeZone};
use chrono_tz::Tz;
use flate2::read::MultiGzDecoder;

use cac_core::city::City;

pub const COLUMNS: [&str; 5] = ["plate_id", "timestamp", "lng", "lat", "occupied"];
/// Records keep time as seconds since this instant (2000-01-01 UTC) in a u32, to stay 16 bytes.
pub const EPOCH_2000: i64 = 946_684_800;
const CHUNK: usize = 4 << 20;

/// Why a row was dropped; the order is the order of the checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Drop {
    MissingField,
    Unparsable,
    Nan,
    OutsideBbox,
    Inaccessible,
    DuplicateTimestamp,
    Teleport,
}

impl Drop {
    pub const ALL: [Drop; 7] = [
        Drop::MissingField,
        Drop::Unparsable,
        Drop::Nan,
        Drop::OutsideBbox,
        Drop::Inaccessible,
        Drop::DuplicateTimestamp,
        Drop::Teleport,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Drop::MissingField => "missing_field",
            Drop::Unparsable => "unparsable",
            Drop::Nan => "nan",
            Drop::OutsideBbox => "outside_bbox",
            Drop::Inaccessible => "inaccessible",
            Drop::DuplicateTimestamp => "duplicate_timestamp",
            Drop::Teleport => "teleport",
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DropCounts(pub [u64; 7]);

impl DropCounts {
    pub fn add(&mut self, d: Drop) {
        self.0[d as usize] += 1;
    }
    pub fn get(&self, d: Drop) -> u64 {
        self.0[d as usize]
    }
    pub fn merge(&mut self, o: &DropCounts) {
        for (a, b) in self.0.iter_mut().zip(o.0) {
            *a += b;
        }
    }
    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }
}

/// One valid GPS fix: 16 bytes, so paper-scale inputs fit in memory after parsing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rec {
    ts: u32,
    pub lat: f32,
    pub lng: f32,
    /// Cell id in the low 31 bits, occupied flag in the top bit.
    cell_occ: u32,
}

impl Rec {
    pub fn new(unix: i64, lat: f32, lng: f32, cell: u32, occupied: bool) -> Rec {
        Rec {
            ts: (unix - EPOCH_2000) as u32,
            lat,
            lng,
            cell_occ: cell | ((occupied as u32) << 31),
        }
    }
    pub fn unix(&self) -> i64 {
        self.ts as i64 + EPOCH_2000
    }
    pub fn cell(&self) -> u32 {
        self.cell_occ & 0x7fff_ffff
    }
    pub fn occupied(&self) -> bool {
        self.cell_occ >> 31 == 1
    }
    pub fn pos(&self) -> (f64, f64) {
        (self.lat as f64, self.lng as f64)
    }
}

/// Where each required column is in the file's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Columns {
    idx: [usize; 5],
    count: usize,
}

impl Columns {
    /// Parses the header line; unknown or missing columns are an error that names them.
    pub fn from_header(line: &[u8]) -> Result<Columns> {
        let text = String::from_utf8_lossy(line);
        let text = text
            .trim_start_matches('\u{feff}')
            .trim_end_matches(['\r', '\n']);
        let names: Vec<String> = text
            .split(',')
            .map(|s| s.trim().to_ascii_lowercase())
            .collect();
        let unknown: Vec<&str> = names
            .iter()
            .filter(|n| !COLUMNS.contains(&n.as_str()))
            .map(|s| s.as_str())
            .collect();
        let missing: Vec<&str> = COLUMNS
            .iter()
            .filter(|c| !names.iter().any(|n| n == *c))
            .copied()
            .collect();
        if !unknown.is_empty() || !missing.is_empty() {
            let mut parts = Vec::new();
            if !unknown.is_empty() {
                parts.push(format!("unknown column(s): {}", unknown.join(", ")));
            }
            if !missing.is_empty() {
                parts.push(format!("missing column(s): {}", missing.join(", ")));
            }
            bail!(
                "GPS header {text:?}: {} (expected {})",
                parts.join("; "),
                COLUMNS.join(",")
            );
        }
        let mut idx = [0; 5];
        for (k, c) in COLUMNS.iter().enumerate() {
            idx[k] = names.iter().position(|n| n == c).expect("checked above");
        }
        if names.len() != COLUMNS.len() {
            bail!("GPS header {text:?}: duplicate columns");
        }
        Ok(Columns {
            idx,
            count: names.len(),
        })
    }
}

/// Everything a parser thread needs, shared read-only.
pub struct ParseCtx<'a> {
    pub cols: Columns,
    pub city: &'a City,
    pub tz: Tz,
}

/// The parsed rows of one chunk, plates interned locally (merged into global ids by the caller).
#[derive(Debug, Default)]
pub struct ParsedChunk {
    pub rows: u64,
    pub plates: Vec<Vec<u8>>,
    pub recs: Vec<(u32, Rec)>,
    pub drops: DropCounts,
}

fn trim(b: &[u8]) -> &[u8] {
    let s = b
        .iter()
        .position(|c| !c.is_ascii_whitespace())
        .unwrap_or(b.len());
    let e = b
        .iter()
        .rposition(|c| !c.is_ascii_whitespace())
        .map_or(s, |e| e + 1);
    &b[s..e.max(s)]
}

fn parse_float(b: &[u8]) -> Result<f64, Drop> {
    let s = std::str::from_utf8(b).map_err(|_| Drop::Unparsable)?;
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(Drop::Nan),
        Err(_) if s.eq_ignore_ascii_case("nan") => Err(Drop::Nan),
        Err(_) => Err(Drop::Unparsable),
    }
}

fn digits(b: &[u8]) -> Option<i64> {
    if b.is_empty() || b.len() > 18 || !b.iter().all(u8::is_ascii_digit) {
        return None;
    }
    Some(b.iter().fold(0i64, |a, d| a * 10 + (d - b'0') as i64))
}

/// Unix seconds, or local `YYYY-MM-DD HH:MM:SS` (a `T` separator works too) in the city's time zone.
pub fn parse_timestamp(b: &[u8], tz: &Tz) -> Result<i64, Drop> {
    if let Some(v) = digits(b) {
        return Ok(v);
    }
    if b.len() != 19
        || b[4] != b'-'
        || b[7] != b'-'
        || !(b[10] == b' ' || b[10] == b'T')
        || b[13] != b':'
        || b[16] != b':'
    {
        return Err(Drop::Unparsable);
    }
    let n = |r: std::ops::Range<usize>| digits(&b[r]).ok_or(Drop::Unparsable);
    let (h, mi, sec) = (n(11..13)? as u32, n(14..16)? as u32, n(17..19)? as u32);
    let naive = NaiveDate::from_ymd_opt(n(0..4)? as i32, n(5..7)? as u32, n(8..10)? as u32)
        .and_then(|d| d.and_hms_opt(h, mi, sec))
        .ok_or(Drop::Unparsable)?;
    let offset = tz
        .offset_from_local_datetime(&naive)
        .earliest()
        .ok_or(Drop::Unparsable)?;
    Ok(naive.and_utc().timestamp() - offset.fix().local_minus_utc() as i64)
}

/// One row (without its newline) to a (plate bytes, record), or the reason it is dropped.
fn parse_row<'b>(line: &'b [u8], ctx: &ParseCtx) -> Result<(&'b [u8], Rec), Drop> {
    let mut fields: [&[u8]; 5] = [&[]; 5];
    let mut n = 0;
    for (k, f) in line.split(|&c| c == b',').enumerate() {
        if let Some(pos) = ctx.cols.idx.iter().position(|&i| i == k) {
            fields[pos] = trim(f);
        }
        n = k + 1;
    }
    if n < ctx.cols.count || fields.iter().any(|f| f.is_empty()) {
        return Err(Drop::MissingField);
    }
    if n > ctx.cols.count {
        return Err(Drop::Unparsable);
    }
    let [plate, ts, lng, lat, occ] = fields;
    let unix = parse_timestamp(ts, &ctx.tz)?;
    if !(EPOCH_2000..EPOCH_2000 + u32::MAX as i64).contains(&unix) {
        return Err(Drop::Unparsable);
    }
    let occupied = match occ {
        b"0" | b"false" => false,
        b"1" | b"true" => true,
        _ => return Err(Drop::Unparsable),
    };
    let (lng, lat) = match (parse_float(lng), parse_float(lat)) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(Drop::Unparsable), _) | (_, Err(Drop::Unparsable)) => return Err(Drop::Unparsable),
        _ => return Err(Drop::Nan),
    };
    let cell = ctx.city.cell_at(lat, lng).ok_or(Drop::OutsideBbox)?;
    if !ctx.city.is_accessible(cell) {
        return Err(Drop::Inaccessible);
    }
    Ok((
        plate,
        Rec::new(
            unix,
            lat as f32,
            lng as f32,
            ctx.city.cell_id(cell),
            occupied,
        ),
    ))
}

/// Parses newline-separated rows (no header). Plates are interned per chunk; consecutive rows of one plate,
/// the usual layout, skip the hash lookup.
pub fn parse_chunk(chunk: &[u8], ctx: &ParseCtx) -> ParsedChunk {
    let mut out = ParsedChunk {
        recs: Vec::with_capacity(chunk.len() / 36),
        ..Default::default()
    };
    let mut ids: HashMap<&[u8], u32> = HashMap::new();
    let mut last: Option<(&[u8], u32)> = None;
    for line in chunk.split(|&c| c == b'\n') {
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        if line.is_empty() {
            continue;
        }
        out.rows += 1;
        match parse_row(line, ctx) {
            Ok((plate, rec)) => {
                let id = match last {
                    Some((p, id)) if p == plate => id,
                    _ => {
                        let next = ids.len() as u32;
                        let id = *ids.entry(plate).or_insert_with(|| {
                            out.plates.push(plate.to_vec());
                            next
                        });
                        last = Some((plate, id));
                        id
                    }
                };
                out.recs.push((id, rec));
            }
            Err(reason) => out.drops.add(reason),
        }
    }
    out
}

/// Counts the compressed bytes consumed, for the progress bar.
struct Counting<R> {
    inner: R,
    read: Arc<AtomicU64>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.read.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
}

/// An open GPS file: its header columns and a channel of newline-aligned chunks filled by a reader thread.
pub struct ChunkStream {
    pub cols: Columns,
    pub file_bytes: u64,
    pub bytes_read: Arc<AtomicU64>,
    rx: mpsc::Receiver<std::io::Result<Vec<u8>>>,
}

fn read_full(r: &mut impl Read, buf: &mut Vec<u8>, want: usize) -> std::io::Result<bool> {
    let start = buf.len();
    buf.resize(start + want, 0);
    let mut filled = start;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                buf.truncate(filled);
                return Err(e);
            }
        }
    }
    buf.truncate(filled);
    Ok(filled > start)
}

impl ChunkStream {
    pub fn open(path: &Path) -> Result<ChunkStream> {
        let mut file =
            File::open(path).with_context(|| format!("opening GPS file {}", path.display()))?;
        let file_bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
        let mut magic = [0u8; 2];
        let got = file.read(&mut magic)?;
        drop(file);
        let gzip = got == 2 && magic == [0x1f, 0x8b];
        let bytes_read = Arc::new(AtomicU64::new(0));
        let counting = Counting {
            inner: BufReader::with_capacity(1 << 20, File::open(path)?),
            read: bytes_read.clone(),
        };
        let mut reader: Box<dyn Read + Send> = if gzip {
            Box::new(MultiGzDecoder::new(counting))
        } else {
            Box::new(counting)
        };
        let what = if gzip { "gzip" } else { "plain" };

        // The header is read here so a bad one fails before any work starts.
        let mut buf = Vec::new();
        let header_end = loop {
            if let Some(p) = buf.iter().position(|&c| c == b'\n') {
                break p;
            }
            let more = read_full(&mut reader, &mut buf, 64 << 10).with_context(|| {
                format!(
                    "reading {what} GPS file {} (corrupt input?)",
                    path.display()
                )
            })?;
            if !more {
                if buf.is_empty() {
                    bail!("GPS file {} is empty (no header)", path.display());
                }
                break buf.len();
            }
            if buf.len() > 1 << 20 {
                bail!(
                    "GPS file {}: no header line in the first MiB",
                    path.display()
                );
            }
        };
        let cols = Columns::from_header(&buf[..header_end])?;
        let rest = buf.split_off((header_end + 1).min(buf.len()));

        let (tx, rx) = mpsc::sync_channel(4);
        std::thread::spawn(move || {
            let mut carry = rest;
            loop {
                let mut buf = std::mem::take(&mut carry);
                match read_full(&mut reader, &mut buf, CHUNK) {
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                    Ok(false) => {
                        if !buf.is_empty() && tx.send(Ok(buf)).is_err() {
                            return;
                        }
                        return;
                    }
                    Ok(true) => {
                        if let Some(p) = buf.iter().rposition(|&c| c == b'\n') {
                            carry = buf.split_off(p + 1);
                        }
                        if tx.send(Ok(buf)).is_err() {
                            return;
                        }
                    }
                }
            }
        });
        Ok(ChunkStream {
            cols,
            file_bytes,
            bytes_read,
            rx,
        })
    }

    /// Up to `n` next chunks; empty at the end of the input.
    pub fn next_batch(&mut self, n: usize) -> Result<Vec<Vec<u8>>> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            match self.rx.recv() {
                Ok(Ok(chunk)) => out.push(chunk),
                Ok(Err(e)) => {
                    return Err(anyhow::Error::new(e)
                        .context("reading the GPS input failed (corrupt gzip or I/O error)"))
                }
                Err(_) => break,
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cac_core::city::fixtures::tiny_city;

    #[test]
    fn header_errors_name_the_columns() {
        let e = Columns::from_header(b"plate_id,timestamp,lng,lat,speed")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown column(s): speed") && e.contains("missing column(s): occupied"),
            "{e}"
        );
        let c = Columns::from_header(b"timestamp,plate_id,lat,lng,occupied\r\n").unwrap();
        assert_eq!(c.idx, [1, 0, 3, 2, 4]);
    }

    #[test]
    fn rows_parse_or_drop_by_reason() {
        let city = tiny_city();
        let ctx = ParseCtx {
            cols: Columns::from_header(b"plate_id,timestamp,lng,lat,occupied").unwrap(),
            city: &city,
            tz: city.timezone.parse().unwrap(),
        };
        let text = b"A,1467590400,114.005,22.5045,0\n\
            A,2016-07-04 08:00:30,114.005,22.5045,1\n\
            B,1467590400,,22.5045,0\n\
            B,1467590400,114.005,22.5045\n\
            B,1467590400,abc,22.5045,0\n\
            B,1467590400,114.005,22.5045,2\n\
            B,1467590400,NaN,22.5045,0\n\
            B,1467590400,113.0,22.5045,0\n\
            B,1467590400,114.0243,22.5135,0\n";
        let p = parse_chunk(text, &ctx);
        assert_eq!(p.rows, 9);
        assert_eq!(p.recs.len(), 2);
        assert_eq!(p.recs[1].1.unix(), 1_467_590_430);
        assert!(p.recs[1].1.occupied() && !p.recs[0].1.occupied());
        assert_eq!(p.recs[0].1.cell(), 0);
        assert_eq!(p.drops.get(Drop::MissingField), 2);
        assert_eq!(p.drops.get(Drop::Unparsable), 2);
        assert_eq!(p.drops.get(Drop::Nan), 1);
        assert_eq!(p.drops.get(Drop::OutsideBbox), 1);
        assert_eq!(p.drops.get(Drop::Inaccessible), 1);
        assert_eq!(p.plates, vec![b"A".to_vec()]);
    }
}
