//! The seeding work queue: a PostgreSQL table of a job's tiles that any number of workers
//! claim from (`FOR UPDATE SKIP LOCKED`, so concurrent claims never block each other or
//! take the same row). A claim is a lease: a worker that dies leaves its claims to expire,
//! and the next claim after the lease takes them again. A tile is marked done only after
//! its cache entries are stored, so a killed worker loses nothing but the tile in hand.
//!
//! The schema is in `migrations/postgres` (applied on open, with the cache index's).

use std::time::Duration;

use sqlx::Row as _;
use sqlx::postgres::{PgPool, PgPoolOptions};

use crate::{CacheError, redact};

/// A tile as the queue holds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct QueuedTile {
    pub z: u8,
    pub x: u32,
    pub y: u32,
}

/// Counts of a job's tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JobProgress {
    pub total: u64,
    pub done: u64,
    /// Not done and out of attempts: no worker takes them again.
    pub failed: u64,
    /// Not done, held by a claim younger than the lease.
    pub claimed: u64,
}

impl JobProgress {
    /// Tiles some worker may still take (now or when a claim expires).
    pub fn open(&self) -> u64 {
        self.total - self.done - self.failed
    }
}

/// A connection to the queue.
pub struct SeedQueue {
    pool: PgPool,
}

/// Rows per INSERT when enqueueing (one statement of arrays each).
const ENQUEUE_CHUNK: usize = 10_000;

const ENQUEUE: &str = "INSERT INTO seed_tiles (job, z, x, y) \
    SELECT $1, z, x, y FROM UNNEST($2::bigint[], $3::bigint[], $4::bigint[]) AS t(z, x, y) \
    ON CONFLICT DO NOTHING";
const CLAIM: &str = "UPDATE seed_tiles SET worker = $2, claimed_at = $3, attempts = attempts + 1 \
    WHERE (job, z, x, y) IN ( \
        SELECT job, z, x, y FROM seed_tiles \
        WHERE job = $1 AND done_at IS NULL AND attempts < $5 \
          AND (claimed_at IS NULL OR claimed_at <= $4) \
        ORDER BY z, y, x LIMIT $6 FOR UPDATE SKIP LOCKED) \
    RETURNING z, x, y";
const DONE: &str = "UPDATE seed_tiles SET done_at = $5, error = NULL \
    WHERE job = $1 AND z = $2 AND x = $3 AND y = $4";
// Releasing a failed claim at once (claimed_at NULL) lets the next claim retry it, until
// its attempts run out.
const FAILED: &str = "UPDATE seed_tiles SET claimed_at = NULL, error = $5 \
    WHERE job = $1 AND z = $2 AND x = $3 AND y = $4";
const PROGRESS: &str = "SELECT COUNT(*) AS total, COUNT(done_at) AS done, \
    COUNT(*) FILTER (WHERE done_at IS NULL AND attempts >= $2 \
        AND (claimed_at IS NULL OR claimed_at <= $3)) AS failed, \
    COUNT(*) FILTER (WHERE done_at IS NULL AND claimed_at > $3) AS claimed \
    FROM seed_tiles WHERE job = $1";
const FAILURES: &str = "SELECT z, x, y, error FROM seed_tiles \
    WHERE job = $1 AND done_at IS NULL AND error IS NOT NULL ORDER BY z, y, x LIMIT $2";

fn unix_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64)
}

/// A statement on one tile of a job (`$1` job, `$2..$4` z, x, y).
fn tile_query<'q>(
    sql: &'static str,
    job: &'q str,
    t: QueuedTile,
) -> sqlx::query::Query<'q, sqlx::Postgres, sqlx::postgres::PgArguments> {
    sqlx::query(sql)
        .bind(job)
        .bind(t.z as i64)
        .bind(t.x as i64)
        .bind(t.y as i64)
}

fn tile_of(r: &sqlx::postgres::PgRow) -> Result<QueuedTile, sqlx::Error> {
    Ok(QueuedTile {
        z: r.try_get::<i64, _>("z")? as u8,
        x: r.try_get::<i64, _>("x")? as u32,
        y: r.try_get::<i64, _>("y")? as u32,
    })
}

impl SeedQueue {
    /// Connects (`postgres://…`) and applies the migrations.
    pub async fn open(url: &str) -> Result<SeedQueue, CacheError> {
        if !(url.starts_with("postgres://") || url.starts_with("postgresql://")) {
            return Err(CacheError::Config(format!(
                "seed queue {:?}: the queue is a PostgreSQL table, use postgres://…",
                redact(url)
            )));
        }
        let pool = PgPoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(10))
            .connect(url)
            .await
            .map_err(|source| CacheError::Connect {
                url: redact(url),
                source,
            })?;
        sqlx::migrate!("../migrations/postgres").run(&pool).await?;
        Ok(SeedQueue { pool })
    }

    /// Adds the job's tiles; tiles already queued (by this or another worker) are kept as
    /// they are. Returns how many were new.
    pub async fn enqueue(&self, job: &str, tiles: &[QueuedTile]) -> Result<u64, CacheError> {
        let mut added = 0;
        for chunk in tiles.chunks(ENQUEUE_CHUNK) {
            let col = |f: fn(&QueuedTile) -> i64| chunk.iter().map(f).collect::<Vec<i64>>();
            added += sqlx::query(ENQUEUE)
                .bind(job)
                .bind(col(|t| t.z as i64))
                .bind(col(|t| t.x as i64))
                .bind(col(|t| t.y as i64))
                .execute(&self.pool)
                .await?
                .rows_affected();
        }
        Ok(added)
    }

    /// Claims up to `n` open tiles for `worker`: never claimed, released after a failure,
    /// or claimed longer ago than `lease`; each claim counts an attempt, and tiles with
    /// `max_attempts` attempts are left alone.
    pub async fn claim(
        &self,
        job: &str,
        worker: &str,
        n: usize,
        lease: Duration,
        max_attempts: u32,
    ) -> Result<Vec<QueuedTile>, CacheError> {
        let now = unix_now();
        let rows = sqlx::query(CLAIM)
            .bind(job)
            .bind(worker)
            .bind(now)
            .bind(now - lease.as_secs() as i64)
            .bind(max_attempts as i32)
            .bind(n as i64)
            .fetch_all(&self.pool)
            .await?;
        let mut tiles = rows
            .iter()
            .map(tile_of)
            .collect::<Result<Vec<_>, sqlx::Error>>()?;
        tiles.sort();
        Ok(tiles)
    }

    /// Marks a tile done.
    pub async fn done(&self, job: &str, t: QueuedTile) -> Result<(), CacheError> {
        tile_query(DONE, job, t)
            .bind(unix_now())
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Records a failure and releases the claim (retried until out of attempts).
    pub async fn failed(&self, job: &str, t: QueuedTile, error: &str) -> Result<(), CacheError> {
        tile_query(FAILED, job, t)
            .bind(error)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The job's counts now (`lease` and `max_attempts` as the workers use them).
    pub async fn progress(
        &self,
        job: &str,
        lease: Duration,
        max_attempts: u32,
    ) -> Result<JobProgress, CacheError> {
        let r = sqlx::query(PROGRESS)
            .bind(job)
            .bind(max_attempts as i32)
            .bind(unix_now() - lease.as_secs() as i64)
            .fetch_one(&self.pool)
            .await?;
        let n = |c: &str| r.try_get::<i64, _>(c).map(|v| v.max(0) as u64);
        Ok(JobProgress {
            total: n("total")?,
            done: n("done")?,
            failed: n("failed")?,
            claimed: n("claimed")?,
        })
    }

    /// Up to `limit` tiles not done with their last error.
    pub async fn failures(
        &self,
        job: &str,
        limit: usize,
    ) -> Result<Vec<(QueuedTile, String)>, CacheError> {
        let rows = sqlx::query(FAILURES)
            .bind(job)
            .bind(limit as i64)
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| Ok((tile_of(r)?, r.try_get("error")?)))
            .collect::<Result<_, sqlx::Error>>()
            .map_err(CacheError::from)
    }
}
