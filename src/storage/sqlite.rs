//! The embedded backend: one SQLite file in the data directory.
//!
//! WAL journal, `synchronous = FULL` (a committed write survives a power
//! cut), foreign keys on. All writes go through a pool of exactly one
//! connection, so writers never race for SQLite's lock inside the process;
//! multi-statement writes run in `BEGIN IMMEDIATE` transactions, which take
//! the write lock up front (and so also serialise with any other process that
//! opens the file). Reads use a separate pool of read-only connections,
//! which WAL lets run beside the writer.

use super::body::storage_body;
use super::sql;
use super::*;
use sqlx::sqlite::{
    SqliteArguments, SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions,
    SqliteSynchronous,
};
use sqlx::{Row, Sqlite, Transaction};
use std::path::{Path, PathBuf};

/// The migrations, embedded at compile time.
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (
        1,
        "init",
        include_str!("../../migrations/sqlite/0001_init.sql"),
    ),
    (
        2,
        "results",
        include_str!("../../migrations/sqlite/0002_results.sql"),
    ),
    (
        3,
        "position results",
        include_str!("../../migrations/sqlite/0003_position_results.sql"),
    ),
    (
        4,
        "bays",
        include_str!("../../migrations/sqlite/0004_bays.sql"),
    ),
];

/// SQLite storage (see the module docs).
#[derive(Debug, Clone)]
pub struct SqliteStorage {
    writer: SqlitePool,
    reader: SqlitePool,
    clock: Arc<dyn Clock>,
    path: PathBuf,
    results_fsync: bool,
}

impl SqliteStorage {
    /// The database file's name inside the data directory.
    pub const FILE_NAME: &'static str = "portloc.sqlite3";

    /// Opens (creating if needed) `data_dir/portloc.sqlite3` with the system
    /// clock and default pools, and applies the migrations.
    pub async fn open(data_dir: impl AsRef<Path>) -> Result<Self> {
        Self::open_with(data_dir, StorageOptions::default()).await
    }

    /// Like [`SqliteStorage::open`], with the given clock and pool settings.
    pub async fn open_with(data_dir: impl AsRef<Path>, options: StorageOptions) -> Result<Self> {
        let dir = data_dir.as_ref();
        tokio::fs::create_dir_all(dir).await?;
        let path = dir.join(Self::FILE_NAME);
        let base = SqliteConnectOptions::new()
            .filename(&path)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(5));
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(options.acquire_timeout)
            .test_before_acquire(false)
            .connect_with(
                base.clone()
                    .create_if_missing(true)
                    .journal_mode(SqliteJournalMode::Wal)
                    .synchronous(SqliteSynchronous::Full),
            )
            .await?;
        embedded_migrator(MIGRATIONS).run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .acquire_timeout(options.acquire_timeout)
            .test_before_acquire(false)
            .connect_with(base.read_only(true))
            .await?;
        Ok(SqliteStorage {
            writer,
            reader,
            clock: options.clock,
            path,
            results_fsync: options.results_fsync,
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    // -- the dialect seam of `storage_body!` ---------------------------------

    const BACKEND: &'static str = "sqlite";
    const GET_KEY: &'static str = sql::GET_KEY;

    fn writer(&self) -> &SqlitePool {
        &self.writer
    }

    fn reader(&self) -> &SqlitePool {
        &self.reader
    }

    /// Takes the write lock up front.
    async fn begin_write(&self) -> Result<Transaction<'static, Sqlite>> {
        Ok(self.writer.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// The write lock serialises with every writer, in any process.
    async fn begin_serialised(&self) -> Result<Transaction<'static, Sqlite>> {
        self.begin_write().await
    }

    /// Runs a result's INSERT; rows written.
    async fn write_result(
        &self,
        insert: sqlx::query::Query<'_, Sqlite, SqliteArguments>,
    ) -> Result<u64> {
        if self.results_fsync {
            return Ok(insert.execute(&self.writer).await?.rows_affected());
        }
        // The single writer connection, held for the three statements:
        // only this commit skips the fsync (see StorageOptions).
        let mut conn = self.writer.acquire().await?;
        sqlx::query("PRAGMA synchronous = NORMAL")
            .execute(&mut *conn)
            .await?;
        let done = insert.execute(&mut *conn).await;
        let restored = sqlx::query("PRAGMA synchronous = FULL")
            .execute(&mut *conn)
            .await;
        if restored.is_err() {
            // never hand the connection back less durable than it came
            conn.close_on_drop();
        }
        let done = done?;
        restored?;
        Ok(done.rows_affected())
    }

    /// Picks the oldest eligible job and leases it in one `BEGIN IMMEDIATE`
    /// transaction; idle polls only read.
    async fn claim_job(
        &self,
        now: i64,
        owner: &str,
        token: &str,
        expires: i64,
    ) -> Result<Option<Claimed>> {
        let any: i64 = sqlx::query_scalar(sql::ANY_CLAIMABLE)
            .bind(now)
            .fetch_one(&self.reader)
            .await?;
        if any == 0 {
            return Ok(None);
        }
        let mut tx = self.begin_write().await?;
        let Some(pick) = sqlx::query(sql::PICK_CLAIMABLE)
            .bind(now)
            .fetch_optional(&mut *tx)
            .await?
        else {
            tx.rollback().await?;
            return Ok(None);
        };
        let id: String = pick.try_get("id")?;
        let prev_status: String = pick.try_get("status")?;
        let prev_attempts: i64 = pick.try_get("attempts")?;
        let max_attempts: i64 = pick.try_get("max_attempts")?;
        let row = sqlx::query(sql::CLAIM_BY_ID)
            .bind(&id)
            .bind(now)
            .bind(owner)
            .bind(token)
            .bind(expires)
            .fetch_one(&mut *tx)
            .await?;
        let job = Self::job_row(&row)?.into_record()?;
        tx.commit().await?;
        Ok(Some(Claimed {
            job,
            lease_token: token.to_string(),
            rescued: prev_status == "running",
            exhausted: prev_attempts >= max_attempts,
        }))
    }

    /// Holds up to `limit` due callbacks until `until`, in one transaction.
    async fn hold_callbacks(&self, now: i64, limit: i64, until: i64) -> Result<Vec<JobRecord>> {
        let mut tx = self.begin_write().await?;
        let ids: Vec<String> = sqlx::query_scalar(sql::DUE_CALLBACKS)
            .bind(now)
            .bind(limit)
            .fetch_all(&mut *tx)
            .await?;
        let mut jobs = Vec::with_capacity(ids.len());
        for id in ids {
            let held = sqlx::query(sql::HOLD_CALLBACK)
                .bind(&id)
                .bind(until)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
            if let Some(row) = held {
                jobs.push(Self::job_row(&row)?.into_record()?);
            }
        }
        tx.commit().await?;
        Ok(jobs)
    }
}

storage_body!(SqliteStorage, sqlx::sqlite::SqliteRow);
