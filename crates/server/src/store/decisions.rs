//! The decision log's table (migration 0003): batched appends (COPY on PostgreSQL, multi-row INSERT on
//! SQLite; [`Appender`], the log writer's own connection), reads in time order for export, and deletion by age.
use futures::TryStreamExt;
use sqlx::postgres::PgPoolCopyExt;
use sqlx::Row;

use super::days::{self, Expired};
use super::{to_u32, Store, StoreError};
use cac_core::action::NUM_ACTIONS;

pub use cac_core::decision_log::{DecisionRow, ShadowRow};

/// The export's row order: by the time a decision was logged, and a vehicle's decisions logged in the same
/// millisecond by the time of their states (the vehicle's own clock: a fast client's consecutive states can
/// share a millisecond of the server's, and a request id says nothing of their order), then by request.
const EXPORT_ORDER: &str = "decided_at_ms, vehicle_id, day, slot, request_id, state_index";

const COLUMNS: &str = "decided_at_ms, request_id, state_index, vehicle_id, cell, slot, day, feature_source, \
     features_missing, features_stale, model_name, model_version, p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, \
     action, sampled, propensity, shadow_model_version, s0, s1, s2, s3, s4, s5, s6, s7, s8, s9";

/// One column's value of a [`DecisionRow`].
enum Value<'a> {
    Int(i64),
    /// Kept as f32: the COPY text is the shortest one that reads back as the same f32.
    Real(Option<f32>),
    Text(Option<&'a str>),
    Bool(bool),
}

/// A row's values in [`COLUMNS`] order: the one place that order is written, read by the three encoders
/// (COPY text, sqlx's bindings, rusqlite's bindings).
fn values(row: &DecisionRow) -> impl Iterator<Item = Value<'_>> {
    use Value::*;
    let shadow = row.shadow.as_ref();
    [
        Int(row.decided_at_ms),
        Text(Some(&row.request_id)),
        Int(row.state_index.into()),
        Text(row.vehicle_id.as_deref()),
        Int(row.cell.into()),
        Int(row.slot.into()),
        Int(row.day.into()),
        Text(Some(&row.feature_source)),
        Int(row.features_missing.into()),
        Int(row.features_stale.into()),
        Text(Some(&row.model_name)),
        Text(Some(&row.model_version)),
    ]
    .into_iter()
    .chain(row.probs.iter().map(|&p| Real(Some(p))))
    .chain([
        Int(row.action.into()),
        Bool(row.sampled),
        Real(Some(row.propensity)),
        Text(shadow.map(|s| s.model_version.as_str())),
    ])
    .chain((0..NUM_ACTIONS).map(move |i| Real(shadow.map(|s| s.probs[i]))))
}

/// Rows per SQLite INSERT: a batch is cut into statements of 128, 64, 32, ... 1 rows, so there are only
/// eight distinct statements, each prepared once and then taken from the connection's statement cache
/// (preparing a fresh multi-row INSERT per batch was ~40 % of the log's cost). 128 x 36 parameters stays
/// well under SQLite's limit of 32766.
const SQLITE_CHUNKS: [usize; 8] = [128, 64, 32, 16, 8, 4, 2, 1];

/// The SQLite INSERT of `rows` rows (one text per chunk size, built once).
fn sqlite_insert(rows: usize) -> &'static str {
    static TEXTS: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    let texts = TEXTS.get_or_init(|| {
        let row = format!("({})", vec!["?"; COLUMNS.split(',').count()].join(","));
        SQLITE_CHUNKS
            .iter()
            .map(|&n| {
                format!(
                    "INSERT INTO decisions ({COLUMNS}) VALUES {}",
                    vec![row.as_str(); n].join(",")
                )
            })
            .collect()
    });
    let at = SQLITE_CHUNKS
        .iter()
        .position(|&n| n == rows)
        .expect("a chunk size");
    &texts[at]
}

/// `rows` cut into the sizes of [`SQLITE_CHUNKS`], largest first.
fn sqlite_chunks(mut rows: &[DecisionRow]) -> impl Iterator<Item = &[DecisionRow]> {
    std::iter::from_fn(move || {
        let n = *SQLITE_CHUNKS.iter().find(|&&n| n <= rows.len())?;
        let (chunk, rest) = rows.split_at(n);
        rows = rest;
        Some(chunk)
    })
}

/// A CSV field for PostgreSQL's COPY: quoted text (quotes doubled), or nothing for NULL.
fn csv_text(out: &mut String, v: Option<&str>) {
    if let Some(s) = v {
        out.push('"');
        if s.contains('"') {
            out.push_str(&s.replace('"', "\"\""));
        } else {
            out.push_str(s);
        }
        out.push('"');
    }
}

/// The rows as COPY ... (FORMAT csv) input. Numbers go through `itoa` / `ryu` (the shortest text that reads
/// back as the same f32): with `core::fmt` the encoding was ~6 us of the writer's CPU per row, most of it
/// in float formatting (BENCHMARKS.md, "Decision log").
fn copy_csv(rows: &[DecisionRow]) -> String {
    let mut ints = itoa::Buffer::new();
    let mut floats = ryu::Buffer::new();
    let mut out = String::with_capacity(rows.len() * 240);
    for r in rows {
        for (i, v) in values(r).enumerate() {
            if i > 0 {
                out.push(',');
            }
            match v {
                Value::Int(n) => out.push_str(ints.format(n)),
                Value::Real(x) => out.push_str(x.map_or("", |x| floats.format(x))),
                Value::Text(t) => csv_text(&mut out, t),
                Value::Bool(b) => out.push_str(if b { "true" } else { "false" }),
            }
        }
        out.push('\n');
    }
    out
}

/// What the decision log's writer appends through, on its own thread (`crate::serving::decisions`).
pub enum Appender {
    /// A file-backed SQLite store: the writer's own rusqlite connection and one cached single-row INSERT.
    /// sqlx boxes, copies and re-binds every argument on its worker thread; at 36 arguments a row that was
    /// ~13 us of CPU per row against ~9 us here (BENCHMARKS.md, "Decision log"), and all of it now runs on
    /// the writer's thread, none on the request workers.
    Sqlite(rusqlite::Connection),
    /// Any other store (PostgreSQL's COPY, an in-memory SQLite): the store's own append, run on `rt`.
    Store(Store, tokio::runtime::Handle),
}

impl Appender {
    /// The appender for `store`; `rt` runs the async appends of [`Appender::Store`].
    pub fn open(store: &Store, rt: tokio::runtime::Handle) -> Result<Appender, StoreError> {
        if let Store::Sqlite(pool) = store {
            let path = pool.connect_options().get_filename().to_path_buf();
            if path.is_file() {
                let conn = rusqlite::Connection::open(&path)?;
                // The same settings as the pool's connections (journal_mode=WAL is the file's own).
                conn.busy_timeout(std::time::Duration::from_secs(5))?;
                conn.pragma_update(None, "synchronous", "NORMAL")?;
                return Ok(Appender::Sqlite(conn));
            }
        }
        Ok(Appender::Store(store.clone(), rt))
    }

    /// Appends `rows` in one transaction (SQLite) or one COPY (PostgreSQL).
    pub fn append(&mut self, rows: &[DecisionRow]) -> Result<(), StoreError> {
        match self {
            Appender::Store(store, rt) => rt.block_on(store.append_decisions(rows)),
            Appender::Sqlite(conn) => {
                // IMMEDIATE: take the write lock at the start, so a concurrent ingest waits (busy_timeout)
                // instead of failing the upgrade half-way.
                let tx =
                    conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
                {
                    let mut insert = tx.prepare_cached(sqlite_insert(1))?;
                    for r in rows {
                        bind_row(&mut insert, r)?;
                        insert.raw_execute()?;
                    }
                }
                tx.commit()?;
                Ok(())
            }
        }
    }
}

/// Binds `r` to the single-row INSERT.
fn bind_row(insert: &mut rusqlite::CachedStatement<'_>, r: &DecisionRow) -> rusqlite::Result<()> {
    for (i, v) in values(r).enumerate() {
        let at = i + 1;
        match v {
            Value::Int(n) => insert.raw_bind_parameter(at, n)?,
            Value::Real(x) => insert.raw_bind_parameter(at, x.map(f64::from))?,
            Value::Text(t) => insert.raw_bind_parameter(at, t)?,
            Value::Bool(b) => insert.raw_bind_parameter(at, b)?,
        }
    }
    Ok(())
}

/// A row of [`Store::decisions_between`]'s query as a [`DecisionRow`] (a macro: the same code for either
/// backend's row type).
macro_rules! decision_of {
    ($r:expr) => {{
        let r = $r;
        let int = |c: &str| -> Result<u32, sqlx::Error> {
            let v: i64 = r.try_get(c)?;
            u32::try_from(v).map_err(|e| sqlx::Error::Decode(Box::new(e)))
        };
        let mut probs = [0f32; NUM_ACTIONS];
        for (i, p) in probs.iter_mut().enumerate() {
            *p = r.try_get::<f64, _>(format!("p{i}").as_str())? as f32;
        }
        DecisionRow {
            decided_at_ms: r.try_get("decided_at_ms")?,
            request_id: r.try_get("request_id")?,
            state_index: int("state_index")?,
            vehicle_id: r.try_get("vehicle_id")?,
            cell: int("cell")?,
            slot: int("slot")?,
            day: int("day")?,
            feature_source: r.try_get("feature_source")?,
            features_missing: int("features_missing")?,
            features_stale: int("features_stale")?,
            model_name: r.try_get("model_name")?,
            model_version: r.try_get("model_version")?,
            probs,
            action: int("action")?,
            sampled: r.try_get("sampled")?,
            propensity: r.try_get::<f64, _>("propensity")? as f32,
            shadow: match r.try_get::<Option<String>, _>("shadow_model_version")? {
                None => None,
                Some(model_version) => {
                    let mut probs = [0f32; NUM_ACTIONS];
                    for (i, p) in probs.iter_mut().enumerate() {
                        *p = r.try_get::<f64, _>(format!("s{i}").as_str())? as f32;
                    }
                    Some(ShadowRow {
                        model_version,
                        probs,
                    })
                }
            },
        }
    }};
}

impl Store {
    /// Appends decisions in one round trip per batch: COPY on PostgreSQL, multi-row INSERTs on SQLite.
    pub async fn append_decisions(&self, rows: &[DecisionRow]) -> Result<(), StoreError> {
        if rows.is_empty() {
            return Ok(());
        }
        match self {
            Store::Postgres(pool) => {
                days::ensure_days(pool, "decisions", rows.iter().map(|r| r.decided_at_ms)).await?;
                let mut copy = pool
                    .copy_in_raw(&format!(
                        "COPY decisions ({COLUMNS}) FROM STDIN WITH (FORMAT csv)"
                    ))
                    .await?;
                copy.send(copy_csv(rows).into_bytes()).await?;
                copy.finish().await?;
            }
            Store::Sqlite(pool) => {
                let mut tx = pool.begin().await?;
                for chunk in sqlite_chunks(rows) {
                    let mut q = sqlx::query(sqlite_insert(chunk.len()));
                    for v in chunk.iter().flat_map(values) {
                        // Borrowed text: the rows outlive the statement, nothing is copied to bind.
                        q = match v {
                            Value::Int(n) => q.bind(n),
                            Value::Real(x) => q.bind(x.map(f64::from)),
                            Value::Text(t) => q.bind(t),
                            Value::Bool(b) => q.bind(b),
                        };
                    }
                    q.execute(&mut *tx).await?;
                }
                tx.commit().await?;
            }
        }
        Ok(())
    }

    /// Decisions made at or after `since_ms` and before `until_ms`, oldest first.
    pub async fn decisions_between(
        &self,
        since_ms: i64,
        until_ms: i64,
    ) -> Result<Vec<DecisionRow>, StoreError> {
        let mut out = Vec::new();
        self.each_decision(since_ms, until_ms, |d| {
            out.push(d);
            Ok::<_, StoreError>(())
        })
        .await?;
        Ok(out)
    }

    /// Hands `each` the decisions made at or after `since_ms` and before `until_ms`, oldest first, as the
    /// backend streams them (an export of any size holds one row at a time); returns how many.
    pub async fn each_decision<E: From<StoreError>>(
        &self,
        since_ms: i64,
        until_ms: i64,
        mut each: impl FnMut(DecisionRow) -> Result<(), E>,
    ) -> Result<u64, E> {
        // Integer and REAL columns are read as 64-bit on both backends (PostgreSQL casts them up).
        let select = format!(
            "SELECT decided_at_ms, request_id, CAST(state_index AS BIGINT) AS state_index, vehicle_id, \
             CAST(cell AS BIGINT) AS cell, CAST(slot AS BIGINT) AS slot, CAST(day AS BIGINT) AS day, \
             feature_source, CAST(features_missing AS BIGINT) AS features_missing, \
             CAST(features_stale AS BIGINT) AS features_stale, model_name, model_version, {}, \
             CAST(action AS BIGINT) AS action, sampled, CAST(propensity AS DOUBLE PRECISION) AS propensity, \
             shadow_model_version, {} \
             FROM decisions WHERE decided_at_ms >= {{a}} AND decided_at_ms < {{b}} \
             ORDER BY {EXPORT_ORDER}",
            (0..NUM_ACTIONS)
                .map(|i| format!("CAST(p{i} AS DOUBLE PRECISION) AS p{i}"))
                .collect::<Vec<_>>()
                .join(", "),
            (0..NUM_ACTIONS)
                .map(|i| format!("CAST(s{i} AS DOUBLE PRECISION) AS s{i}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let mut n = 0;
        match self {
            Store::Postgres(p) => {
                let sql = select.replace("{a}", "$1").replace("{b}", "$2");
                let mut rows = sqlx::query(&sql).bind(since_ms).bind(until_ms).fetch(p);
                while let Some(r) = rows.try_next().await.map_err(StoreError::from)? {
                    each(decode(|| Ok(decision_of!(&r)))?)?;
                    n += 1;
                }
            }
            Store::Sqlite(p) if p.connect_options().get_filename().is_file() => {
                // A file: rusqlite on a thread of its own, a batch at a time (sqlx's SQLite worker hands
                // rows over one by one, and the hand-over's locks cost more than the rows: 44k rows/s).
                let path = p.connect_options().get_filename().to_path_buf();
                let (tx, mut rx) = tokio::sync::mpsc::channel::<Vec<DecisionRow>>(4);
                let reader = tokio::task::spawn_blocking(move || {
                    read_sqlite_file(&path, since_ms, until_ms, tx)
                });
                while let Some(batch) = rx.recv().await {
                    for d in batch {
                        each(d)?;
                        n += 1;
                    }
                }
                // The reader stops early only when this side has gone (an `each` error returned above).
                reader.await.map_err(|e| {
                    StoreError::Invalid(format!("the SQLite export reader failed: {e}"))
                })??;
            }
            Store::Sqlite(p) => {
                // SQLite has no DOUBLE PRECISION type name to cast to, but REAL is already 64-bit.
                let sql = select
                    .replace("DOUBLE PRECISION", "REAL")
                    .replace("{a}", "?")
                    .replace("{b}", "?");
                let mut rows = sqlx::query(&sql).bind(since_ms).bind(until_ms).fetch(p);
                while let Some(r) = rows.try_next().await.map_err(StoreError::from)? {
                    each(decode(|| Ok(decision_of!(&r)))?)?;
                    n += 1;
                }
            }
        }
        Ok(n)
    }

    /// Removes decisions made before `before_ms` (on PostgreSQL whole days as partitions).
    pub async fn expire_decisions(&self, before_ms: i64) -> Result<Expired, StoreError> {
        days::expire(self, "decisions", "decided_at_ms", before_ms).await
    }
}

/// Rows per batch that [`read_sqlite_file`] hands over.
const READ_BATCH: usize = 1024;

/// Reads the decisions of `[since_ms, until_ms)` from a SQLite file in export order, sending them in batches
/// until done or until the receiver is gone.
fn read_sqlite_file(
    path: &std::path::Path,
    since_ms: i64,
    until_ms: i64,
    tx: tokio::sync::mpsc::Sender<Vec<DecisionRow>>,
) -> Result<(), StoreError> {
    let conn = rusqlite::Connection::open_with_flags(
        path,
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )?;
    conn.busy_timeout(std::time::Duration::from_secs(5))?;
    let mut q = conn.prepare(&format!(
        "SELECT {COLUMNS} FROM decisions WHERE decided_at_ms >= ?1 AND decided_at_ms < ?2 \
         ORDER BY {EXPORT_ORDER}"
    ))?;
    let mut rows = q.query((since_ms, until_ms))?;
    let mut batch = Vec::with_capacity(READ_BATCH);
    let int = |r: &rusqlite::Row<'_>, i: usize| -> Result<u32, StoreError> {
        let v: i64 = r.get(i)?;
        // The column's name only for the error (finding it costs more than the row).
        u32::try_from(v).or_else(|_| to_u32(v, COLUMNS.split(", ").nth(i).unwrap_or("?")))
    };
    while let Some(r) = rows.next()? {
        let mut probs = [0f32; NUM_ACTIONS];
        for (i, p) in probs.iter_mut().enumerate() {
            *p = r.get::<_, f64>(12 + i)? as f32;
        }
        let at = 12 + NUM_ACTIONS;
        let shadow = match r.get::<_, Option<String>>(at + 3)? {
            None => None,
            Some(model_version) => {
                let mut probs = [0f32; NUM_ACTIONS];
                for (i, p) in probs.iter_mut().enumerate() {
                    *p = r.get::<_, f64>(at + 4 + i)? as f32;
                }
                Some(ShadowRow {
                    model_version,
                    probs,
                })
            }
        };
        batch.push(DecisionRow {
            decided_at_ms: r.get(0)?,
            request_id: r.get(1)?,
            state_index: int(r, 2)?,
            vehicle_id: r.get(3)?,
            cell: int(r, 4)?,
            slot: int(r, 5)?,
            day: int(r, 6)?,
            feature_source: r.get(7)?,
            features_missing: int(r, 8)?,
            features_stale: int(r, 9)?,
            model_name: r.get(10)?,
            model_version: r.get(11)?,
            probs,
            action: int(r, at)?,
            sampled: r.get(at + 1)?,
            propensity: r.get::<_, f64>(at + 2)? as f32,
            shadow,
        });
        if batch.len() == READ_BATCH {
            let full = std::mem::replace(&mut batch, Vec::with_capacity(READ_BATCH));
            if tx.blocking_send(full).is_err() {
                return Ok(());
            }
        }
    }
    if !batch.is_empty() {
        let _ = tx.blocking_send(batch);
    }
    Ok(())
}

/// Runs a decoding closure (`decision_of!` returns with `?`, which needs a function's return type).
fn decode(f: impl FnOnce() -> Result<DecisionRow, StoreError>) -> Result<DecisionRow, StoreError> {
    f()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn row(at: i64, request: &str, vehicle: Option<&str>) -> DecisionRow {
        DecisionRow {
            decided_at_ms: at,
            request_id: request.into(),
            state_index: 0,
            vehicle_id: vehicle.map(str::to_string),
            cell: 17,
            slot: 96,
            day: 0,
            feature_source: "mixed".into(),
            features_missing: 3,
            features_stale: 1,
            model_name: "m".into(),
            model_version: "v1".into(),
            probs: [0.1, 0.2, 0.0, 0.05, 0.05, 0.1, 0.1, 0.1, 0.2, 0.1],
            action: 1,
            sampled: true,
            propensity: 0.2,
            shadow: None,
        }
    }

    #[test]
    fn a_row_has_one_value_per_column() {
        assert_eq!(
            values(&row(1, "a", None)).count(),
            COLUMNS.split(',').count()
        );
    }

    #[test]
    fn copy_csv_quotes_text_and_writes_null_as_nothing() {
        let csv = copy_csv(&[row(5, "a\"b,c", None)]);
        assert!(
            csv.starts_with("5,\"a\"\"b,c\",0,,17,96,0,\"mixed\",3,1,\"m\",\"v1\",0.1,0.2,0.0,"),
            "{csv}"
        );
        assert!(csv.ends_with(",1,true,0.2,,,,,,,,,,,\n"), "{csv}");
        let mut shadowed = row(-7, "b", Some("taxi"));
        shadowed.sampled = false;
        shadowed.probs[9] = 1e-7;
        shadowed.shadow = Some(ShadowRow {
            model_version: "v2".into(),
            probs: [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 0.25],
        });
        let csv = copy_csv(&[shadowed]);
        assert!(csv.starts_with("-7,\"b\",0,\"taxi\",17,96,0,"), "{csv}");
        assert!(
            csv.ends_with(",1e-7,1,false,0.2,\"v2\",0.5,0.0,0.0,0.0,0.0,0.0,0.0,0.0,0.25,0.25\n"),
            "{csv}"
        );
    }

    #[test]
    fn a_batch_is_cut_into_the_cached_statement_sizes_largest_first() {
        let rows: Vec<DecisionRow> = (0..300).map(|i| row(i, "r", None)).collect();
        let sizes: Vec<usize> = sqlite_chunks(&rows).map(<[_]>::len).collect();
        assert_eq!(sizes, vec![128, 128, 32, 8, 4]);
        assert_eq!(sqlite_insert(2).matches('(').count(), 1 + 2);
        assert_eq!(sqlite_insert(1).matches('?').count(), 36);
    }

    #[test]
    fn the_sqlite_appender_writes_what_the_store_reads_back() {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("d.sqlite").display());
        let store = rt.block_on(Store::connect(&url)).unwrap();
        let mut appender = Appender::open(&store, rt.handle().clone()).unwrap();
        assert!(matches!(appender, Appender::Sqlite(_)));
        let mut shadowed = row(20, "b\"'", Some("taxi,7"));
        shadowed.shadow = Some(ShadowRow {
            model_version: "v2".into(),
            probs: [0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 0.25],
        });
        let rows: Vec<DecisionRow> = std::iter::once(shadowed)
            .chain((0..300).map(|i| row(21 + i, "c", None)))
            .collect();
        appender.append(&rows).unwrap();
        // Bit-exact by promise: the store gives back every f32 of a row (probabilities, propensity) as written.
        assert_eq!(rt.block_on(store.decisions_between(0, 1000)).unwrap(), rows);
    }

    #[test]
    fn a_vehicles_decisions_in_one_millisecond_are_read_back_in_the_order_of_their_states() {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = format!("sqlite://{}", dir.path().join("d.sqlite").display());
        for url in [file.as_str(), "sqlite::memory:"] {
            let store = rt.block_on(Store::connect(url)).unwrap();
            let mut appender = Appender::open(&store, rt.handle().clone()).unwrap();
            // Slot 96 then 97 of one vehicle, logged in the same millisecond; the later state's request id
            // sorts first.
            let (mut first, mut second) = (row(7, "zz", Some("taxi")), row(7, "aa", Some("taxi")));
            first.slot = 96;
            second.slot = 97;
            appender.append(&[first.clone(), second.clone()]).unwrap();
            let back = rt.block_on(store.decisions_between(0, 10)).unwrap();
            assert_eq!(back, vec![first, second], "{url}");
        }
    }

    #[test]
    fn an_in_memory_store_is_appended_through_the_pool() {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let store = rt.block_on(Store::connect("sqlite::memory:")).unwrap();
        let mut appender = Appender::open(&store, rt.handle().clone()).unwrap();
        assert!(matches!(appender, Appender::Store(..)));
        appender.append(&[row(5, "a", None)]).unwrap();
        assert_eq!(
            rt.block_on(store.decisions_between(0, 10)).unwrap().len(),
            1
        );
    }

    #[tokio::test]
    async fn appended_decisions_read_back_in_time_order_and_expire_by_age() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("d.sqlite").display());
        let store = Store::connect(&url).await.unwrap();
        let mut shadowed = row(20, "b", Some("taxi,7"));
        shadowed.shadow = Some(ShadowRow {
            model_version: "v2".into(),
            probs: [0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 0.25],
        });
        let rows = vec![shadowed, row(10, "a", None)];
        store.append_decisions(&rows).await.unwrap();
        let back = store.decisions_between(0, 100).await.unwrap();
        // Bit-exact by promise: the store gives back every f32 of a row (probabilities, propensity) as written.
        assert_eq!(back, vec![rows[1].clone(), rows[0].clone()]);
        assert_eq!(store.decisions_between(15, 100).await.unwrap().len(), 1);
        assert_eq!(store.expire_decisions(15).await.unwrap().rows_deleted, 1);
        assert_eq!(
            store.decisions_between(0, 100).await.unwrap(),
            vec![rows[0].clone()]
        );
    }
}
