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
use sqlx::postgres::{PgArguments, PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{Postgres, Row, Transaction};

/// The migrations, embedded at compile time.
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (
        1,
        "init",
        include_str!("../../migrations/postgres/0001_init.sql"),
    ),
    (
        2,
        "results",
        include_str!("../../migrations/postgres/0002_results.sql"),
    ),
    (
        3,
        "position results",
        include_str!("../../migrations/postgres/0003_position_results.sql"),
    ),
    (
        4,
        "bays",
        include_str!("../../migrations/postgres/0004_bays.sql"),
    ),
];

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
    pool: PgPool,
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
            pool,
            clock: options.clock,
            results_fsync: options.results_fsync,
        })
    }

    // -- the dialect seam of `storage_body!` ---------------------------------

    const BACKEND: &'static str = "postgres";
    const GET_KEY: &'static str = GET_KEY_FOR_UPDATE;

    fn writer(&self) -> &PgPool {
        &self.pool
    }

    fn reader(&self) -> &PgPool {
        &self.pool
    }

    async fn begin_write(&self) -> Result<Transaction<'static, Postgres>> {
        Ok(self.pool.begin().await?)
    }

    /// Under the queue's advisory lock, held until the transaction ends.
    async fn begin_serialised(&self) -> Result<Transaction<'static, Postgres>> {
        let mut tx = self.pool.begin().await?;
        sqlx::query(QUEUE_LOCK).execute(&mut *tx).await?;
        Ok(tx)
    }

    /// Runs a result's INSERT; rows written.
    async fn write_result(
        &self,
        insert: sqlx::query::Query<'_, Postgres, PgArguments>,
    ) -> Result<u64> {
        if self.results_fsync {
            return Ok(insert.execute(&self.pool).await?.rows_affected());
        }
        // Only this transaction skips waiting for the WAL flush (see StorageOptions).
        let mut tx = self.pool.begin().await?;
        sqlx::query("SET LOCAL synchronous_commit = off")
            .execute(&mut *tx)
            .await?;
        let done = insert.execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(done.rows_affected())
    }

    /// Takes and leases the oldest eligible job in one statement.
    async fn claim_job(
        &self,
        now: i64,
        owner: &str,
        token: &str,
        expires: i64,
    ) -> Result<Option<Claimed>> {
        let row = sqlx::query(CLAIM)
            .bind(now)
            .bind(now)
            .bind(owner)
            .bind(token)
            .bind(expires)
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let prev_status: String = row.try_get("prev_status")?;
        let prev_attempts: i64 = row.try_get("prev_attempts")?;
        let prev_max: i64 = row.try_get("prev_max")?;
        Ok(Some(Claimed {
            job: Self::job_row(&row)?.into_record()?,
            lease_token: token.to_string(),
            rescued: prev_status == "running",
            exhausted: prev_attempts >= prev_max,
        }))
    }

    async fn hold_callbacks(&self, now: i64, limit: i64, until: i64) -> Result<Vec<JobRecord>> {
        let rows = sqlx::query(CLAIM_CALLBACKS)
            .bind(now)
            .bind(limit)
            .bind(until)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| Self::job_row(r)?.into_record())
            .collect()
    }
}

storage_body!(PgStorage, sqlx::postgres::PgRow);
