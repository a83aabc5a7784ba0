//! The cache index: one row per entry, in SQLite (one instance) or PostgreSQL (shared).
//! Both take the same SQL (`$N` parameters, `ON CONFLICT`, `RETURNING`); the schemas are
//! in `migrations/sqlite` and `migrations/postgres`.

use std::str::FromStr;
use std::time::Duration;

use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Row as _, postgres::PgRow, sqlite::SqliteRow};

use crate::{CacheError, CacheKey, GEOGRAPHIC_VARIANT, Numbering, Purge};

pub(crate) enum Index {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// An entry as the index knows it.
pub(crate) struct Row {
    pub size: u64,
    pub sha256: String,
    pub trees: u64,
    pub format: String,
}

/// Runs `$body` with `$pool` bound to whichever pool the index holds: the statements are
/// the same text for both, only the row types differ.
macro_rules! on_pool {
    ($index:expr, $pool:ident => $body:expr) => {
        match $index {
            Index::Sqlite($pool) => $body,
            Index::Postgres($pool) => $body,
        }
    };
}

const LOOKUP: &str = "SELECT size, sha256, trees, format FROM tiles WHERE id = $1";
const INSERT: &str = "INSERT INTO tiles \
    (id, dataset, data_version, model_version, z, x, y, format, variant, size, sha256, trees, created_at) \
    VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13) \
    ON CONFLICT (id) DO UPDATE SET size = excluded.size, sha256 = excluded.sha256, \
    trees = excluded.trees, created_at = excluded.created_at";
const REMOVE: &str = "DELETE FROM tiles WHERE id = $1";
const PURGE_ALL: &str = "DELETE FROM tiles WHERE ($1 IS NULL OR dataset = $1) RETURNING id, format";
const PURGE_RANGE: &str = "DELETE FROM tiles WHERE ($1 IS NULL OR dataset = $1) \
    AND z = $2 AND x BETWEEN $3 AND $4 AND y BETWEEN $5 AND $6 \
    AND (variant LIKE $7) = $8 RETURNING id, format";
const COUNT: &str = "SELECT COUNT(*) FROM tiles";

/// Reads a row's columns; SQLite and PostgreSQL rows both go through this.
trait RowExt {
    fn entry(&self) -> Result<Row, sqlx::Error>;
    fn removed(&self) -> Result<(String, String), sqlx::Error>;
}

macro_rules! row_ext {
    ($t:ty) => {
        impl RowExt for $t {
            fn entry(&self) -> Result<Row, sqlx::Error> {
                Ok(Row {
                    size: self.try_get::<i64, _>("size")?.max(0) as u64,
                    sha256: self.try_get("sha256")?,
                    trees: self.try_get::<i64, _>("trees")?.max(0) as u64,
                    format: self.try_get("format")?,
                })
            }
            fn removed(&self) -> Result<(String, String), sqlx::Error> {
                Ok((self.try_get("id")?, self.try_get("format")?))
            }
        }
    };
}
row_ext!(SqliteRow);
row_ext!(PgRow);

impl Index {
    /// `sqlite:PATH` (created if missing; WAL, full fsync) or `postgres://…`; migrations
    /// are applied (PostgreSQL serialises concurrent migrators with an advisory lock).
    pub async fn open(url: &str) -> Result<Index, CacheError> {
        let connect = |source| CacheError::Connect {
            url: redact(url),
            source,
        };
        if url.starts_with("sqlite:") {
            let opts = SqliteConnectOptions::from_str(url)
                .map_err(connect)?
                .create_if_missing(true)
                .journal_mode(SqliteJournalMode::Wal)
                .synchronous(SqliteSynchronous::Full)
                .busy_timeout(Duration::from_secs(10));
            if let Some(dir) = opts.get_filename().parent() {
                std::fs::create_dir_all(dir).map_err(|source| CacheError::Io {
                    path: dir.to_owned(),
                    source,
                })?;
            }
            let pool = SqlitePoolOptions::new()
                .max_connections(4)
                .connect_with(opts)
                .await
                .map_err(connect)?;
            // Checked before the migrations, which would fail on a damaged file with a
            // message that says less.
            let problems = match sqlite_damage(&pool).await {
                Ok(problems) => problems,
                // Bad enough damage fails the check itself.
                Err(e) => vec![e.to_string()],
            };
            if !problems.is_empty() {
                pool.close().await;
                return Err(CacheError::Damaged {
                    index: redact(url),
                    problems,
                });
            }
            sqlx::migrate!("../migrations/sqlite").run(&pool).await?;
            Ok(Index::Sqlite(pool))
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            let pool = PgPoolOptions::new()
                .max_connections(8)
                .acquire_timeout(Duration::from_secs(10))
                .connect(url)
                .await
                .map_err(connect)?;
            sqlx::migrate!("../migrations/postgres").run(&pool).await?;
            Ok(Index::Postgres(pool))
        } else {
            Err(CacheError::Config(format!(
                "cache index {:?}: use sqlite:PATH or postgres://…",
                redact(url)
            )))
        }
    }

    /// The database file of a `sqlite:` URL (none for in-memory databases or PostgreSQL).
    pub fn sqlite_file(url: &str) -> Option<std::path::PathBuf> {
        if !url.starts_with("sqlite:") || url.contains(":memory:") || url.contains("mode=memory") {
            return None;
        }
        let opts = SqliteConnectOptions::from_str(url).ok()?;
        let path = opts.get_filename();
        let name = path.to_string_lossy();
        (!name.is_empty() && !name.starts_with(':')).then(|| path.to_owned())
    }

    pub async fn close(&self) {
        on_pool!(self, pool => pool.close().await)
    }

    pub fn kind(&self) -> &'static str {
        match self {
            Index::Sqlite(_) => "sqlite",
            Index::Postgres(_) => "postgres",
        }
    }

    pub async fn lookup(&self, id: &str) -> Result<Option<Row>, CacheError> {
        on_pool!(self, pool => {
            let row = sqlx::query(LOOKUP).bind(id).fetch_optional(pool).await?;
            Ok(row.map(|r| r.entry()).transpose()?)
        })
    }

    /// Upserts the row in one transaction.
    pub async fn insert(&self, key: &CacheKey, id: &str, row: &Row) -> Result<(), CacheError> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs() as i64)
            .unwrap_or(0);
        on_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            sqlx::query(INSERT)
                .bind(id)
                .bind(&key.dataset)
                .bind(&key.data_version)
                .bind(&key.model_version)
                .bind(i64::from(key.z))
                .bind(i64::from(key.x))
                .bind(i64::from(key.y))
                .bind(&key.format)
                .bind(&key.variant)
                .bind(row.size as i64)
                .bind(&row.sha256)
                .bind(row.trees as i64)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(())
        })
    }

    pub async fn remove(&self, id: &str) -> Result<(), CacheError> {
        on_pool!(self, pool => {
            sqlx::query(REMOVE).bind(id).execute(pool).await?;
            Ok(())
        })
    }

    /// Deletes the selected rows in one transaction; returns their ids and formats.
    pub async fn purge(&self, purge: &Purge) -> Result<Vec<(String, String)>, CacheError> {
        let dataset = purge.dataset.as_deref();
        let geographic_pattern = format!("%{GEOGRAPHIC_VARIANT}%");
        on_pool!(self, pool => {
            let mut tx = pool.begin().await?;
            let mut removed = Vec::new();
            match &purge.tiles {
                None => {
                    for r in sqlx::query(PURGE_ALL).bind(dataset).fetch_all(&mut *tx).await? {
                        removed.push(r.removed()?);
                    }
                }
                Some(ranges) => {
                    for t in ranges {
                        let rows = sqlx::query(PURGE_RANGE)
                            .bind(dataset)
                            .bind(i64::from(t.z))
                            .bind(i64::from(t.x_min))
                            .bind(i64::from(t.x_max))
                            .bind(i64::from(t.y_min))
                            .bind(i64::from(t.y_max))
                            .bind(geographic_pattern.as_str())
                            .bind(t.numbering == Numbering::Geographic)
                            .fetch_all(&mut *tx)
                            .await?;
                        for r in rows {
                            removed.push(r.removed()?);
                        }
                    }
                }
            }
            tx.commit().await?;
            Ok(removed)
        })
    }

    pub async fn count(&self) -> Result<u64, CacheError> {
        on_pool!(self, pool => {
            let n: i64 = sqlx::query_scalar(COUNT).fetch_one(pool).await?;
            Ok(n.max(0) as u64)
        })
    }
}

/// SQLite's `PRAGMA quick_check`: the problems it lists (at most ten), none when the file is
/// sound. (PostgreSQL checks its own pages.)
async fn sqlite_damage(pool: &SqlitePool) -> Result<Vec<String>, sqlx::Error> {
    let lines: Vec<String> = sqlx::query_scalar("PRAGMA quick_check(10)")
        .fetch_all(pool)
        .await?;
    Ok(lines.into_iter().filter(|l| l != "ok").collect())
}

/// The URL without its password, for messages.
pub fn redact(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut u) if u.password().is_some() => {
            let _ = u.set_password(Some("***"));
            u.to_string()
        }
        _ => url.to_owned(),
    }
}
