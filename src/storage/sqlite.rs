//! The embedded backend: one SQLite file in the data directory.
//!
//! WAL journal, `synchronous = FULL` (a committed write survives a power
//! cut), foreign keys on. All writes go through a pool of exactly one
//! connection, so writers never race for SQLite's lock inside the process;
//! multi-statement writes run in `BEGIN IMMEDIATE` transactions, which take
//! the write lock up front (and so also serialise with any other process that
//! opens the file). Reads use a separate pool of read-only connections,
//! which WAL lets run beside the writer, and the WAL's background
//! checkpoints one more connection of their own ([`CHECKPOINT_BYTES`]).

use super::body::storage_body;
use super::sql;
use super::*;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Row, Sqlite};
use std::path::{Path, PathBuf};

const MIGRATIONS: &[(i64, &str, &str)] = embedded_migrations!("sqlite");

/// Bytes of results written between two checkpoints of the WAL into the
/// database: about 1 MiB, ten locates with their inline scans. The
/// checkpoint runs on a connection of its own, beside the writer (WAL lets
/// it), so that no locate waits for it. Checkpoints change nothing about
/// durability (a commit is durable in the WAL); a smaller WAL costs one more
/// database fsync per checkpoint.
pub const CHECKPOINT_BYTES: u64 = 1 << 20;
/// Pages (4 KiB) in the WAL at which the writer itself checkpoints it: the
/// bound when the background checkpoints fall behind, or when other writes
/// than results fill it (SQLite's `wal_autocheckpoint`).
pub const WAL_CHECKPOINT_PAGES: u32 = 1024;
/// Bytes the WAL file is truncated to when it is reset after a checkpoint.
pub const WAL_SIZE_LIMIT: u64 = 2 << 20;

/// SQLite storage (see the module docs).
#[derive(Debug, Clone)]
pub struct SqliteStorage {
    writer: SqlitePool,
    reader: SqlitePool,
    clock: Arc<dyn Clock>,
    path: PathBuf,
    results_fsync: bool,
    /// The background checkpoints (see [`CHECKPOINT_BYTES`]).
    checkpoints: Arc<Checkpoints>,
}

/// The WAL's background checkpoints: a read-write connection of their own,
/// the result bytes written since the last one, and whether one is running.
#[derive(Debug)]
struct Checkpoints {
    pool: SqlitePool,
    pending: std::sync::atomic::AtomicU64,
    running: std::sync::atomic::AtomicBool,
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
                    .synchronous(SqliteSynchronous::Full)
                    // the WAL is checkpointed into the database in the
                    // background every CHECKPOINT_BYTES of results, by the
                    // writer at WAL_CHECKPOINT_PAGES, and cut back to
                    // WAL_SIZE_LIMIT once reset: a bounded WAL beside the
                    // file, not one that keeps the high-water mark of every burst
                    .pragma("wal_autocheckpoint", WAL_CHECKPOINT_PAGES.to_string())
                    .pragma("journal_size_limit", WAL_SIZE_LIMIT.to_string()),
            )
            .await?;
        embedded_migrator(MIGRATIONS).run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .acquire_timeout(options.acquire_timeout)
            .test_before_acquire(false)
            .connect_with(base.clone().read_only(true))
            .await?;
        let checkpoints = Arc::new(Checkpoints {
            pool: SqlitePoolOptions::new()
                .max_connections(1)
                .min_connections(0)
                .idle_timeout(Duration::from_secs(60))
                .acquire_timeout(options.acquire_timeout)
                .connect_lazy_with(base),
            pending: 0.into(),
            running: false.into(),
        });
        Ok(SqliteStorage {
            writer,
            reader,
            clock: options.clock,
            path,
            results_fsync: options.results_fsync,
            checkpoints,
        })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    // -- the dialect seam of `storage_body!` ---------------------------------

    const BACKEND: &'static str = "sqlite";
    const GET_KEY: &'static str = sql::GET_KEY;
    /// Committed without the fsync, in WAL mode: still safe from the
    /// process dying, not from the machine losing power.
    const RELAXED_INSERTS: [&'static str; 2] = [
        sql::SQLITE_INSERT_RESULT_RELAXED,
        sql::SQLITE_RECORD_POSITION_RELAXED,
    ];
    const RESTORE_COMMIT: Option<&'static str> = Some(sql::SQLITE_RESTORE_COMMIT);

    /// Closes the background checkpoints' connection (waiting for one running).
    async fn close_checkpoints(&self) {
        self.checkpoints.pool.close().await;
    }

    /// Counts the bytes; past [`CHECKPOINT_BYTES`] starts a passive
    /// checkpoint on its own connection and task, unless one is running.
    /// A checkpoint that fails (the writer's own was running) is left to
    /// the next.
    fn wrote_result(&self, bytes: usize) {
        use std::sync::atomic::Ordering;
        let c = &self.checkpoints;
        let pending = c.pending.fetch_add(bytes as u64, Ordering::Relaxed) + bytes as u64;
        if pending < CHECKPOINT_BYTES || c.running.swap(true, Ordering::AcqRel) {
            return;
        }
        c.pending.store(0, Ordering::Relaxed);
        let c = self.checkpoints.clone();
        tokio::spawn(async move {
            let done = sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
                .execute(&c.pool)
                .await;
            if let Err(e) = done {
                tracing::debug!(error = %e, "a background WAL checkpoint failed");
            }
            c.running.store(false, Ordering::Release);
        });
    }

    const BEGIN_WRITE: &'static str = "BEGIN IMMEDIATE";
    /// The write lock serialises with every writer, in any process.
    const SERIALISE: Option<&'static str> = None;

    /// Picks the oldest eligible job and leases it in one `BEGIN IMMEDIATE`
    /// transaction; idle polls only read.
    async fn claim_job(&self, grant: &LeaseGrant<'_>) -> Result<Option<Claimed>> {
        let any: i64 = sqlx::query_scalar(sql::ANY_CLAIMABLE)
            .bind(grant.now)
            .fetch_one(&self.reader)
            .await?;
        if any == 0 {
            return Ok(None);
        }
        let mut tx = self.begin_write().await?;
        let Some(pick) = sqlx::query(sql::PICK_CLAIMABLE)
            .bind(grant.now)
            .fetch_optional(&mut *tx)
            .await?
        else {
            tx.rollback().await?;
            return Ok(None);
        };
        let id: String = pick.try_get("id")?;
        let lease = bound!(
            sql::CLAIM_BY_ID,
            &id,
            grant.now,
            grant.owner,
            grant.token,
            grant.expires
        );
        let job = rows::job(&lease.fetch_one(&mut *tx).await?)?;
        tx.commit().await?;
        rows::claimed(&pick, job, grant.token).map(Some)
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
                jobs.push(rows::job(&row)?);
            }
        }
        tx.commit().await?;
        Ok(jobs)
    }
}

storage_body!(SqliteStorage, sqlx::sqlite::SqliteRow, Sqlite);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::storage::tests::a_result;

    async fn writer_synchronous(s: &SqliteStorage) -> i64 {
        sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(&s.writer)
            .await
            .unwrap()
    }

    /// The relaxed INSERT is one query string that turns `synchronous` down
    /// and back up: the writer comes back at FULL (2) after it, and after
    /// one whose INSERT fails part-way.
    #[tokio::test]
    async fn a_relaxed_result_leaves_the_writer_durable() {
        let dir = tempfile::tempdir().unwrap();
        let s = SqliteStorage::open(dir.path()).await.unwrap();
        assert_eq!(writer_synchronous(&s).await, 2);
        let meta = s.put_result(a_result("locate")).await.unwrap();
        assert!(s.get_result(&meta.id).await.unwrap().is_some());
        assert_eq!(writer_synchronous(&s).await, 2);
        sqlx::query(
            "CREATE TRIGGER refuse BEFORE INSERT ON results \
             BEGIN SELECT RAISE(ABORT, 'refused by the test'); END",
        )
        .execute(&s.writer)
        .await
        .unwrap();
        let err = s.put_result(a_result("locate")).await.unwrap_err();
        assert!(err.to_string().contains("refused by the test"), "{err}");
        assert_eq!(writer_synchronous(&s).await, 2);
        sqlx::query("DROP TRIGGER refuse")
            .execute(&s.writer)
            .await
            .unwrap();
        s.put_result(a_result("locate")).await.unwrap();
        assert_eq!(writer_synchronous(&s).await, 2);
    }

    /// Results reach the database file by the background checkpoint: after
    /// about 2 MiB of results (half what makes the writer checkpoint
    /// itself), the file grows by at least the first CHECKPOINT_BYTES,
    /// though no write waited for it.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn results_are_checkpointed_into_the_database_in_the_background() {
        let dir = tempfile::tempdir().unwrap();
        let s = SqliteStorage::open(dir.path()).await.unwrap();
        let db_len = || std::fs::metadata(s.path()).unwrap().len();
        let start = db_len();
        // random bytes as hex: about half a byte per character after zstd
        let blob: String = (0..32_768)
            .map(|_| format!("{:04x}", rand::random::<u16>()))
            .collect();
        let mut written = 0;
        while written < 2 * CHECKPOINT_BYTES as usize {
            let mut r = a_result("locate");
            r.response = serde_json::json!({ "blob": blob.clone() + &written.to_string() });
            s.put_result(r).await.unwrap();
            written += blob.len() / 2;
        }
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        while db_len() < start + CHECKPOINT_BYTES {
            assert!(
                std::time::Instant::now() < deadline,
                "no checkpoint: the database file is {} bytes (from {start})",
                db_len()
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        // and a clean close leaves no WAL beside the file (the checkpoints'
        // connection closed before the writer, which closes last)
        let wal = s.path().with_extension("sqlite3-wal");
        assert!(wal.exists());
        s.close().await;
        assert!(!wal.exists(), "{} left after close", wal.display());
    }

    /// A relaxed write cut off half-way (its future dropped while its INSERT
    /// waits for the write lock, so the restore after it never runs) does
    /// not hand the writer back relaxed: that connection is closed, and the
    /// next write gets a durable one.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_relaxed_write_cut_off_half_way_leaves_no_relaxed_writer() {
        use sqlx::Connection;
        let dir = tempfile::tempdir().unwrap();
        let s = SqliteStorage::open(dir.path()).await.unwrap();
        let mut other =
            sqlx::SqliteConnection::connect_with(&SqliteConnectOptions::new().filename(s.path()))
                .await
                .unwrap();
        sqlx::query("BEGIN IMMEDIATE")
            .execute(&mut other)
            .await
            .unwrap();
        let cut =
            tokio::time::timeout(Duration::from_millis(300), s.put_result(a_result("locate")))
                .await;
        assert!(cut.is_err(), "the write should wait for the lock");
        sqlx::query("ROLLBACK").execute(&mut other).await.unwrap();
        assert_eq!(writer_synchronous(&s).await, 2);
        s.put_result(a_result("locate")).await.unwrap();
        assert_eq!(writer_synchronous(&s).await, 2);
    }
}
