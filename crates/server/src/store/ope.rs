//! The off-policy gate's verdicts (migration 0007): the newest check of each candidate version, written by
//! whichever path ran the gate (`cac-server deploy --require-ope`, the admin API) and read by the fleet view
//! and the console. One row per (name, version): a new check replaces the old.
use sqlx::Row;

use super::{Store, StoreError};

/// One check of a candidate against an off-policy report.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct OpeVerdict {
    pub name: String,
    pub version: String,
    /// The estimator the gate read (e.g. `DR`).
    pub estimator: String,
    pub passed: bool,
    /// Why it was refused, or what it passed on.
    pub reason: String,
    /// Logs of the report that estimate the candidate.
    pub logs: i64,
    /// The candidate's estimated mean seek (minutes), the mean over the logs.
    pub candidate_estimate: Option<f64>,
    /// The highest upper end of its 95 % intervals over the logs: what the gate compares.
    pub candidate_high: Option<f64>,
    /// The live model's own mean seek on the logs (measured on-policy), the mean over the logs.
    pub live_mean: Option<f64>,
    pub checked_by: String,
    pub checked_at_ms: i64,
}

macro_rules! ope_queries {
    ($db:ty, $pool:ty) => {
        use super::{OpeVerdict, Row, StoreError};

        pub(super) async fn record(pool: &$pool, v: &OpeVerdict) -> Result<(), StoreError> {
            let mut q: sqlx::QueryBuilder<$db> = sqlx::QueryBuilder::new(
                "INSERT INTO ope_verdicts (name, version, estimator, passed, reason, logs, \
                 candidate_estimate, candidate_high, live_mean, checked_by, checked_at_ms) ",
            );
            q.push_values(std::iter::once(v), |mut b, v| {
                b.push_bind(v.name.clone())
                    .push_bind(v.version.clone())
                    .push_bind(v.estimator.clone())
                    .push_bind(v.passed)
                    .push_bind(v.reason.clone())
                    .push_bind(v.logs)
                    .push_bind(v.candidate_estimate)
                    .push_bind(v.candidate_high)
                    .push_bind(v.live_mean)
                    .push_bind(v.checked_by.clone())
                    .push_bind(v.checked_at_ms);
            });
            q.push(
                " ON CONFLICT (name, version) DO UPDATE SET estimator = excluded.estimator, \
                 passed = excluded.passed, reason = excluded.reason, logs = excluded.logs, \
                 candidate_estimate = excluded.candidate_estimate, candidate_high = excluded.candidate_high, \
                 live_mean = excluded.live_mean, checked_by = excluded.checked_by, \
                 checked_at_ms = excluded.checked_at_ms",
            );
            q.build().execute(pool).await?;
            Ok(())
        }

        pub(super) async fn verdicts(pool: &$pool) -> Result<Vec<OpeVerdict>, StoreError> {
            let rows = sqlx::query(
                "SELECT name, version, estimator, passed, reason, logs, candidate_estimate, candidate_high, \
                 live_mean, checked_by, checked_at_ms FROM ope_verdicts ORDER BY checked_at_ms DESC, name, version",
            )
            .fetch_all(pool)
            .await?;
            Ok(rows
                .iter()
                .map(|r| {
                    Ok(OpeVerdict {
                        name: r.try_get(0)?,
                        version: r.try_get(1)?,
                        estimator: r.try_get(2)?,
                        passed: r.try_get(3)?,
                        reason: r.try_get(4)?,
                        logs: r.try_get(5)?,
                        candidate_estimate: r.try_get(6)?,
                        candidate_high: r.try_get(7)?,
                        live_mean: r.try_get(8)?,
                        checked_by: r.try_get(9)?,
                        checked_at_ms: r.try_get(10)?,
                    })
                })
                .collect::<Result<Vec<_>, sqlx::Error>>()?)
        }
    };
}

mod sqlite {
    ope_queries!(sqlx::Sqlite, sqlx::SqlitePool);
}

mod pg {
    ope_queries!(sqlx::Postgres, sqlx::PgPool);
}

impl Store {
    /// Keeps `v` as the newest verdict on its version (replacing an older one).
    pub async fn record_ope_verdict(&self, v: &OpeVerdict) -> Result<(), StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::record(p, v).await,
            Store::Postgres(p) => pg::record(p, v).await,
        }
    }

    /// Every version's newest verdict, newest first.
    pub async fn ope_verdicts(&self) -> Result<Vec<OpeVerdict>, StoreError> {
        match self {
            Store::Sqlite(p) => sqlite::verdicts(p).await,
            Store::Postgres(p) => pg::verdicts(p).await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn verdict(version: &str, passed: bool, at: i64) -> OpeVerdict {
        OpeVerdict {
            name: "cac".into(),
            version: version.into(),
            estimator: "DR".into(),
            passed,
            reason: if passed {
                "passed".into()
            } else {
                "refused".into()
            },
            logs: 2,
            candidate_estimate: Some(10.5),
            candidate_high: passed.then_some(11.0),
            live_mean: Some(12.0),
            checked_by: "test".into(),
            checked_at_ms: at,
        }
    }

    #[tokio::test]
    async fn a_new_check_of_a_version_replaces_its_old_verdict() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("s.sqlite").display());
        let store = Store::connect(&url).await.unwrap();
        store
            .record_ope_verdict(&verdict("v2", false, 1))
            .await
            .unwrap();
        store
            .record_ope_verdict(&verdict("v3", false, 2))
            .await
            .unwrap();
        store
            .record_ope_verdict(&verdict("v2", true, 3))
            .await
            .unwrap();
        let all = store.ope_verdicts().await.unwrap();
        assert_eq!(all, vec![verdict("v2", true, 3), verdict("v3", false, 2)]);
        store.close().await;
    }
}
