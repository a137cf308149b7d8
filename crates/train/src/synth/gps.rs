//! GPS CSV output (`plate_id,timestamp,lng,lat,occupied`, timestamp in unix seconds) with injected defects.
//! Each day becomes one gzip member, compressed in parallel; concatenated members are one valid gzip file.
use std::collections::BTreeMap;
use std::io::Write;

use flate2::write::GzEncoder;
use flate2::Compression;
use rand::Rng;
use serde::Serialize;

use super::sim::GpsRow;
use cac_core::city::City;

pub const HEADER: &str = "plate_id,timestamp,lng,lat,occupied\n";

/// The defect kinds the generator injects, one row each (a duplicate adds a row).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Defect {
    MissingField,
    Nan,
    OutsideBbox,
    DuplicateTimestamp,
    OutOfOrder,
    Teleport,
}

impl Defect {
    pub const ALL: [Defect; 6] = [
        Defect::MissingField,
        Defect::Nan,
        Defect::OutsideBbox,
        Defect::DuplicateTimestamp,
        Defect::OutOfOrder,
        Defect::Teleport,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Defect::MissingField => "missing_field",
            Defect::Nan => "nan",
            Defect::OutsideBbox => "outside_bbox",
            Defect::DuplicateTimestamp => "duplicate_timestamp",
            Defect::OutOfOrder => "out_of_order",
            Defect::Teleport => "teleport",
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DefectCounts {
    /// Rows written, defective ones included.
    pub rows: u64,
    pub by_kind: BTreeMap<&'static str, u64>,
}

impl DefectCounts {
    pub fn defective(&self) -> u64 {
        self.by_kind.values().sum()
    }
    pub fn merge(&mut self, o: &DefectCounts) {
        self.rows += o.rows;
        for (k, v) in &o.by_kind {
            *self.by_kind.entry(k).or_default() += v;
        }
    }
    fn add(&mut self, d: Defect) {
        *self.by_kind.entry(d.name()).or_default() += 1;
    }
}

/// Appends `v` with six decimals, without going through float formatting.
fn push_fixed6(out: &mut Vec<u8>, v: f64) {
    let scaled = (v * 1e6).round() as i64;
    if scaled < 0 {
        out.push(b'-');
    }
    let a = scaled.unsigned_abs();
    let mut buf = itoa_buf(a / 1_000_000);
    out.append(&mut buf);
    out.push(b'.');
    let frac = a % 1_000_000;
    let digits = itoa_buf(frac);
    out.extend(std::iter::repeat_n(b'0', 6 - digits.len()));
    out.extend_from_slice(&digits);
}

fn itoa_buf(mut v: u64) -> Vec<u8> {
    let mut tmp = [0u8; 20];
    let mut i = tmp.len();
    loop {
        i -= 1;
        tmp[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    tmp[i..].to_vec()
}

/// The text fields of one row; a defect may blank or corrupt some of them.
struct Fields {
    plate: bool,
    ts: Option<i64>,
    lng: Option<f64>,
    lat: Option<f64>,
    occupied: bool,
    blank_occupied: bool,
}

fn write_row(out: &mut Vec<u8>, plate: &str, f: &Fields) {
    if f.plate {
        out.extend_from_slice(plate.as_bytes());
    }
    out.push(b',');
    if let Some(ts) = f.ts {
        if ts < 0 {
            out.push(b'-');
        }
        out.append(&mut itoa_buf(ts.unsigned_abs()));
    }
    for v in [f.lng, f.lat] {
        out.push(b',');
        match v {
            Some(x) if x.is_nan() => out.extend_from_slice(b"NaN"),
            Some(x) => push_fixed6(out, x),
            None => {}
        }
    }
    out.push(b',');
    if !f.blank_occupied {
        out.push(if f.occupied { b'1' } else { b'0' });
    }
    out.push(b'\n');
}

fn clean(r: &GpsRow) -> Fields {
    Fields {
        plate: true,
        ts: Some(r.ts),
        lng: Some(r.lng),
        lat: Some(r.lat),
        occupied: r.occupied,
        blank_occupied: false,
    }
}

/// Turns a `rate` share of the rows it writes into defects of a uniformly drawn kind.
pub struct Injector<'a> {
    pub city: &'a City,
    /// Open cell ids, where teleports land.
    pub open_cells: &'a [u32],
    pub rate: f64,
}

impl Injector<'_> {
    /// Writes one plate's rows (in time order) as CSV lines into `out`.
    pub fn write_plate(
        &self,
        out: &mut Vec<u8>,
        plate: &str,
        rows: &[GpsRow],
        rng: &mut impl Rng,
        counts: &mut DefectCounts,
    ) {
        let (city, open_cells, defect_rate) = (self.city, self.open_cells, self.rate);
        let mut i = 0;
        while i < rows.len() {
            let r = &rows[i];
            counts.rows += 1;
            if defect_rate <= 0.0 || rng.random::<f64>() >= defect_rate {
                write_row(out, plate, &clean(r));
                i += 1;
                continue;
            }
            let kind = Defect::ALL[rng.random_range(0..Defect::ALL.len())];
            let mut f = clean(r);
            match kind {
                Defect::MissingField => match rng.random_range(0..5) {
                    0 => f.plate = false,
                    1 => f.ts = None,
                    2 => f.lng = None,
                    3 => f.lat = None,
                    _ => f.blank_occupied = true,
                },
                Defect::Nan => {
                    if rng.random() {
                        f.lat = Some(f64::NAN);
                    } else {
                        f.lng = Some(f64::NAN);
                    }
                }
                Defect::OutsideBbox => {
                    f.lat = Some(r.lat + if rng.random() { 1.0 } else { -1.0 });
                }
                Defect::DuplicateTimestamp => {
                    write_row(out, plate, &f);
                    counts.rows += 1;
                }
                Defect::OutOfOrder => {
                    // Swap with the next row; without one, write the row clean and count nothing.
                    if let Some(next) = rows.get(i + 1) {
                        write_row(out, plate, &clean(next));
                        write_row(out, plate, &f);
                        counts.rows += 1;
                        counts.add(kind);
                        i += 2;
                        continue;
                    }
                    write_row(out, plate, &f);
                    i += 1;
                    continue;
                }
                Defect::Teleport => {
                    let (lat, lng) = far_point(city, open_cells, (r.lat, r.lng), rng);
                    f.lat = Some(lat);
                    f.lng = Some(lng);
                }
            }
            write_row(out, plate, &f);
            counts.add(kind);
            i += 1;
        }
    }
}

/// An open cell centre at least 15 km away: a jump no taxi can make between two fixes.
fn far_point(city: &City, open_cells: &[u32], from: (f64, f64), rng: &mut impl Rng) -> (f64, f64) {
    let mut best = from;
    let mut best_d = 0.0;
    for _ in 0..16 {
        let p =
            city.cell_center(city.cell_of_id(open_cells[rng.random_range(0..open_cells.len())]));
        let d = City::distance_km(p, from);
        if d > best_d {
            best = p;
            best_d = d;
        }
        if d > 15.0 {
            break;
        }
    }
    best
}

/// Compresses text as one gzip member (fast level: the generator's bottleneck is compression).
pub fn gzip_member(text: &[u8]) -> std::io::Result<Vec<u8>> {
    let mut enc = GzEncoder::new(Vec::with_capacity(text.len() / 3), Compression::fast());
    enc.write_all(text)?;
    enc.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_point_formatting() {
        let mut out = Vec::new();
        push_fixed6(&mut out, 114.0000004);
        out.push(b' ');
        push_fixed6(&mut out, -0.25);
        out.push(b' ');
        push_fixed6(&mut out, 22.5123456);
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "114.000000 -0.250000 22.512346"
        );
    }
}
