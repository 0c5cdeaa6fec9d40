//! The PostgreSQL backend, for several replicas sharing one queue.
//!
//! Claims take the oldest eligible job with `FOR UPDATE SKIP LOCKED` in one
//! statement, so concurrent claimers never wait for nor get the same job.
//! The few writes that must see a consistent picture of the queue (enqueue's
//! depth bound, deleting or pruning captures that jobs may refer to) take a
//! transaction-scoped advisory lock, keyed by the current schema, so they run
//! one at a time across replicas.

use super::body::storage_body;
use super::sql::{self, claim_set, claimable, job_columns};
use super::*;
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::Postgres;

const MIGRATIONS: &[(i64, &str, &str)] = embedded_migrations!("postgres");

/// Serialises enqueue, capture deletion and pruning (per schema).
const QUEUE_LOCK: &str =
    "SELECT pg_advisory_xact_lock(hashtext(current_schema() || ':portloc-queue'))";

/// Takes and leases the oldest eligible job at `$1`; `$2`..`$5` as in `claim_set!`.
const CLAIM: &str = concat!(
    "WITH c AS (SELECT id AS cid, status AS prev_status, attempts AS prev_attempts, max_attempts AS prev_max \
     FROM jobs WHERE ",
    claimable!(),
    " ORDER BY created_at_us, id LIMIT 1 FOR UPDATE SKIP LOCKED) \
     UPDATE jobs SET ",
    claim_set!(),
    " FROM c WHERE jobs.id = c.cid RETURNING ",
    job_columns!(),
    ", c.prev_status, c.prev_attempts, c.prev_max"
);

/// Holds up to `$2` due callbacks at `$1` until `$3`.
const CLAIM_CALLBACKS: &str = concat!(
    "WITH c AS (SELECT id AS cid FROM jobs WHERE callback_status = 'pending' AND callback_next_at_us <= $1 \
     ORDER BY callback_next_at_us, id LIMIT $2 FOR UPDATE SKIP LOCKED) \
     UPDATE jobs SET callback_next_at_us = $3 FROM c WHERE jobs.id = c.cid RETURNING ",
    job_columns!()
);

const GET_KEY_FOR_UPDATE: &str =
    "SELECT request_sha256, state, job_id, updated_at_us FROM idempotency_keys WHERE key = $1 FOR UPDATE";

/// PostgreSQL storage (see the module docs).
#[derive(Debug, Clone)]
pub struct PgStorage {
    /// One pool, for writes and reads alike.
    writer: PgPool,
    reader: PgPool,
    clock: Arc<dyn Clock>,
    results_fsync: bool,
}

impl PgStorage {
    /// Connects to `url` (e.g. `postgres://user@host:5432/db`) with the
    /// system clock and default pool, and applies the migrations.
    pub async fn connect(url: &str) -> Result<Self> {
        let options: PgConnectOptions = url.parse()?;
        Self::connect_with(options, StorageOptions::default()).await
    }

    /// Connects with explicit connect options (e.g. a `search_path`) and
    /// storage options, and applies the migrations.
    pub async fn connect_with(connect: PgConnectOptions, options: StorageOptions) -> Result<Self> {
        let pool = PgPoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .acquire_timeout(options.acquire_timeout)
            .connect_with(connect)
            .await?;
        // The migrator takes an advisory lock itself, so replicas starting
        // together apply each migration once.
        embedded_migrator(MIGRATIONS).run(&pool).await?;
        Ok(PgStorage {
            writer: pool.clone(),
            reader: pool,
            clock: options.clock,
            results_fsync: options.results_fsync,
        })
    }

    // -- the dialect seam of `storage_body!` ---------------------------------

    const BACKEND: &'static str = "postgres";
    const GET_KEY: &'static str = GET_KEY_FOR_UPDATE;
    /// Not waiting for the WAL flush: a crash of the server can lose the
    /// last such commits, never corrupt anything. The setting is the
    /// statement's transaction's own: nothing to restore.
    const RELAXED_INSERTS: [&'static str; 2] = [
        sql::PG_INSERT_RESULT_RELAXED,
        sql::PG_RECORD_POSITION_RELAXED,
    ];
    const RESTORE_COMMIT: Option<&'static str> = None;

    /// The server checkpoints its own WAL.
    fn wrote_result(&self, _bytes: usize) {}

    async fn close_checkpoints(&self) {}

    const BEGIN_WRITE: &'static str = "BEGIN";
    /// Under the queue's advisory lock, held until the transaction ends.
    const SERIALISE: Option<&'static str> = Some(QUEUE_LOCK);

    /// Takes and leases the oldest eligible job in one statement.
    async fn claim_job(&self, grant: &LeaseGrant<'_>) -> Result<Option<Claimed>> {
        let (now, owner, token, expires) = (grant.now, grant.owner, grant.token, grant.expires);
        let claim = bound!(CLAIM, now, now, owner, token, expires);
        let Some(row) = claim.fetch_optional(&self.writer).await? else {
            return Ok(None);
        };
        rows::claimed(&row, rows::job(&row)?, token).map(Some)
    }

    async fn hold_callbacks(&self, now: i64, limit: i64, until: i64) -> Result<Vec<JobRecord>> {
        let held = sqlx::query(CLAIM_CALLBACKS)
            .bind(now)
            .bind(limit)
            .bind(until)
            .fetch_all(&self.writer)
            .await?;
        held.iter().map(|r| rows::job(r)).collect()
    }
}

storage_body!(PgStorage, sqlx::postgres::PgRow, Postgres);

#[cfg(test)]
mod tests {
    use super::*;
    use sqlx::AssertSqlSafe;

    /// The relaxed INSERT sets `synchronous_commit` for its own transaction
    /// only: inside a transaction it reads `off` after the INSERT, and the
    /// session reads `on` again once that transaction ends.
    #[tokio::test]
    async fn a_relaxed_result_commits_relaxed_and_leaves_the_session_durable() {
        let url = std::env::var("PORTLOC_TEST_DATABASE_URL")
            .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
        let base: PgConnectOptions = url.parse().unwrap();
        let admin = PgPoolOptions::new()
            .max_connections(1)
            .connect_with(base.clone())
            .await
            .unwrap_or_else(|e| panic!("PostgreSQL at {url}: {e}"));
        let schema = format!("t_{}", hex::encode(rand::random::<[u8; 8]>()));
        sqlx::query(AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
            .execute(&admin)
            .await
            .unwrap();
        let s = PgStorage::connect_with(
            base.options([("search_path", schema.as_str())]),
            StorageOptions {
                max_connections: 1,
                ..Default::default()
            },
        )
        .await
        .unwrap();
        let new = crate::storage::tests::a_result("locate");
        let r = prepare_result(new.clone(), 1_767_225_600_000_000).unwrap();
        let mut tx = s.writer.begin().await.unwrap();
        let show = "SHOW synchronous_commit";
        let before: String = sqlx::query_scalar(show).fetch_one(&mut *tx).await.unwrap();
        assert_eq!(before, "on");
        let [insert, _] = PgStorage::RELAXED_INSERTS;
        let done = PgStorage::bind_result(insert, &r)
            .execute(&mut *tx)
            .await
            .unwrap();
        assert_eq!(done.rows_affected(), 1);
        let during: String = sqlx::query_scalar(show).fetch_one(&mut *tx).await.unwrap();
        assert_eq!(during, "off");
        tx.rollback().await.unwrap();
        let after: String = sqlx::query_scalar(show).fetch_one(&s.writer).await.unwrap();
        assert_eq!(after, "on");
        // and through the storage: recorded, the session still durable
        let meta = s.put_result(new).await.unwrap();
        assert!(s.get_result(&meta.id).await.unwrap().is_some());
        let after: String = sqlx::query_scalar(show).fetch_one(&s.writer).await.unwrap();
        assert_eq!(after, "on");
        sqlx::query(AssertSqlSafe(format!("DROP SCHEMA {schema} CASCADE")))
            .execute(&admin)
            .await
            .unwrap();
    }
}
