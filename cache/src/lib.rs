//! # treeon-cache — the versioned tile cache
//!
//! Pipeline stage: between the HTTP front door and the tile pipeline. A tile response is
//! stored under a [`CacheKey`] naming everything that changes its bytes — dataset, the
//! rasters' fingerprint (data version), the reconstructor's version, the tile, the format
//! and the query variant — so a new raster or a new model never serves stale bytes, and
//! old entries are simply never asked for again (purge removes them).
//!
//! Two back ends, one API ([`Cache`]):
//! - one instance: a SQLite index plus files in a folder, each written to a temporary file
//!   in its final folder, fsynced and renamed before its row is committed in one
//!   transaction, so a crash never leaves a truncated entry;
//! - several instances: a PostgreSQL index plus an S3-compatible object store
//!   (`object_store`; its puts are atomic), shared by all of them.
//!
//! Either way the bytes read are checked against the row (length and sha256): a row without
//! its bytes, or with bytes of the wrong length or digest (a disk or a store that altered
//! them), reads as a miss and is removed, so the tile is recomputed; bytes without a row
//! are a miss and are overwritten by the next store.
//! [`Flights`] adds single-flight: concurrent requests for one cold tile compute it once.
//!
//! Depends on nothing of treeon: tile ranges for purges come in as numbers.

mod blobs;
mod flight;
mod index;
pub mod queue;

use std::path::PathBuf;

use bytes::Bytes;
use sha2::{Digest, Sha256};

pub use flight::{CacheOp, Fetched, FlightError, Flights, Source};
pub use index::redact;
pub use queue::{JobProgress, QueuedTile, SeedQueue};

use blobs::Blobs;
use index::{Index, Row};

/// Writes a file so that a crash never leaves it truncated under its name: a temporary
/// file beside it, fsynced, renamed over it, and the folder fsynced (what the file store
/// does for each entry; `treeon export` writes its folder this way too).
pub fn write_atomic(target: &std::path::Path, bytes: &[u8]) -> Result<(), CacheError> {
    let temp = blobs::write_temp(target, bytes)?;
    blobs::publish(&temp, target)
}

/// Errors of the cache's storage (index or bytes).
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("cache index {url}: {source}")]
    Connect { url: String, source: sqlx::Error },
    #[error("cache index migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("cache index: {0}")]
    Index(#[from] sqlx::Error),
    #[error("cache file {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cache object store: {0}")]
    Object(#[from] object_store::Error),
    #[error("cache configuration: {0}")]
    Config(String),
    /// The SQLite index failed its integrity check (see docs/operations.md, "A damaged
    /// cache index", for the recovery).
    #[error(
        "cache index {index} is damaged ({}): move it aside (with its -wal and -shm files) \
         and start again with an empty one",
        problems.join("; ")
    )]
    Damaged {
        index: String,
        problems: Vec<String>,
    },
    #[error("cache task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
}

/// Everything that changes a tile response's bytes.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct CacheKey {
    pub dataset: String,
    /// The rasters' fingerprint and the settings that change the output.
    pub data_version: String,
    /// `name/version` of the reconstructor; empty for outputs that reconstruct nothing (so a
    /// new model keeps them).
    pub model_version: String,
    pub z: u8,
    pub x: u32,
    pub y: u32,
    /// The extension: las, laz, glb, json.
    pub format: String,
    /// The query options in a canonical form, empty for the defaults (e.g. `crs=4978`).
    pub variant: String,
}

impl CacheKey {
    /// The key's identity: sha256 (hex) over its length-prefixed fields, so no two keys
    /// share an id however their fields are split.
    pub fn id(&self) -> String {
        let mut h = Sha256::new();
        let (z, x, y) = (self.z.to_string(), self.x.to_string(), self.y.to_string());
        for part in [
            "treeon-cache/1",
            &self.dataset,
            &self.data_version,
            &self.model_version,
            &z,
            &x,
            &y,
            &self.format,
            &self.variant,
        ] {
            h.update((part.len() as u64).to_le_bytes());
            h.update(part.as_bytes());
        }
        format!("{:x}", h.finalize())
    }
}

/// One cached response: its bytes, their sha256 (hex) and the number of trees in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    pub bytes: Bytes,
    pub sha256: String,
    pub trees: u64,
}

impl Entry {
    pub fn new(bytes: impl Into<Bytes>, trees: u64) -> Self {
        let bytes = bytes.into();
        let sha256 = format!("{:x}", Sha256::digest(&bytes));
        Self {
            bytes,
            sha256,
            trees,
        }
    }

    /// A strong HTTP entity tag: the first 128 bits of the content hash, quoted.
    pub fn etag(&self) -> String {
        etag(&self.sha256)
    }
}

/// The entity tag of bytes whose sha256 (hex) is `sha256`: its first 128 bits, quoted.
pub fn etag(sha256: &str) -> String {
    format!("\"{}\"", &sha256[..32.min(sha256.len())])
}

/// What the index knows of an entry, without its bytes: enough to answer a revalidation
/// (`If-None-Match`) or to check that an entry held in memory is still the stored one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Meta {
    pub size: u64,
    pub sha256: String,
    pub trees: u64,
}

impl Meta {
    /// The entry's entity tag, as [`Entry::etag`] gives it.
    pub fn etag(&self) -> String {
        etag(&self.sha256)
    }
}

/// A temporary file this old belongs to no write in progress (a write is one file of a few
/// MB, fsynced): a full purge removes it.
const STALE_TEMP: std::time::Duration = std::time::Duration::from_secs(600);

/// What a read found under an id.
pub(crate) enum Read {
    Found(Entry),
    Absent,
    /// A row whose bytes were damaged: removed, so a miss.
    Repaired(Damage),
}

/// How stored bytes failed their row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Damage {
    /// Missing or of another length.
    Incomplete,
    /// Of the right length but another digest.
    Altered,
}

/// What a cache key's variant holds for an entry whose z/x/y are the implicit tileset's
/// geographic quadtree, not XYZ web-mercator tiles ([`Numbering`]).
pub const GEOGRAPHIC_VARIANT: &str = "tiling=geographic";

/// Which tiles a [`TileRange`]'s z/x/y number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Numbering {
    /// XYZ web-mercator tiles: every entry whose variant lacks [`GEOGRAPHIC_VARIANT`].
    #[default]
    Xyz,
    /// The geographic quadtree (`y` from the south): the entries whose variant has it.
    Geographic,
}

/// The tiles `x_min..=x_max` × `y_min..=y_max` at zoom `z`, in one numbering.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileRange {
    pub z: u8,
    pub x_min: u32,
    pub x_max: u32,
    pub y_min: u32,
    pub y_max: u32,
    pub numbering: Numbering,
}

/// What to purge: every entry (both `None`), a dataset's (all versions), the entries in
/// some tile ranges, or a dataset's entries in them.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Purge {
    pub dataset: Option<String>,
    pub tiles: Option<Vec<TileRange>>,
}

/// The tile cache: an index and a byte store.
pub struct Cache {
    index: Index,
    blobs: Blobs,
    description: String,
    /// SQLite only: a file beside the index (`index.sqlite.purges`) that every purge, by
    /// any process, appends to, so that a process holding entries in memory learns of
    /// purges from one `stat`.
    purge_marker: Option<PathBuf>,
}

/// The state of a cache's purge marker (inode, size, times), as [`Cache::purge_stamp`]
/// saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PurgeStamp {
    inode: u64,
    size: u64,
    modified_ns: i128,
    changed_ns: i128,
}

impl PurgeStamp {
    const ABSENT: PurgeStamp = PurgeStamp {
        inode: 0,
        size: 0,
        modified_ns: 0,
        changed_ns: 0,
    };
}

impl Cache {
    /// Opens (creating where needed) the index at `index` — `sqlite:PATH` or
    /// `postgres://…` — and the byte store `store` — a folder, or an object store URL
    /// (`s3://bucket/prefix` with the usual `AWS_*` variables, `file:///path`,
    /// `memory://`) — and applies the index's migrations. A SQLite index is checked first
    /// (`PRAGMA quick_check`, a few ms per MB of index): a damaged one is refused with
    /// [`CacheError::Damaged`] rather than used, since every lookup in it would fail.
    pub async fn open(index: &str, store: &str) -> Result<Cache, CacheError> {
        let blobs = Blobs::open(store)?;
        let purge_marker = Index::sqlite_file(index).map(|f| {
            let mut name = f.into_os_string();
            name.push(".purges");
            PathBuf::from(name)
        });
        let index = Index::open(index).await?;
        let description = format!("{} index, {}", index.kind(), blobs.describe());
        Ok(Cache {
            index,
            blobs,
            description,
            purge_marker,
        })
    }

    /// A cheap fingerprint of the purges made so far on this cache by any process: for a
    /// SQLite index, the state of a marker file that every [`Cache::purge`] grows (one
    /// `stat`, no query); `None` where there is no such signal (PostgreSQL: instances on
    /// other hosts purge too), so entries held in memory must be checked against the index.
    /// A different stamp than before means that something may have been purged since.
    pub fn purge_stamp(&self) -> Option<PurgeStamp> {
        use std::os::unix::fs::MetadataExt;
        let marker = self.purge_marker.as_ref()?;
        Some(match std::fs::metadata(marker) {
            Ok(m) => PurgeStamp {
                inode: m.ino(),
                size: m.size(),
                modified_ns: i128::from(m.mtime()) * 1_000_000_000 + i128::from(m.mtime_nsec()),
                changed_ns: i128::from(m.ctime()) * 1_000_000_000 + i128::from(m.ctime_nsec()),
            },
            Err(_) => PurgeStamp::ABSENT,
        })
    }

    /// Records a purge in the marker: one line appended, so its size grows with every
    /// purge (a stat tells); past 1 MiB it is replaced by a new file, whose inode differs
    /// from the one it replaces (both exist at the rename).
    fn mark_purge(&self) -> Result<(), CacheError> {
        use std::io::Write;
        let Some(marker) = &self.purge_marker else {
            return Ok(());
        };
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let line = format!("purged at {now} ns by pid {}\n", std::process::id());
        let err = |source| CacheError::Io {
            path: marker.clone(),
            source,
        };
        if std::fs::metadata(marker).is_ok_and(|m| m.len() > 1 << 20) {
            let temp = blobs::write_temp(marker, line.as_bytes())?;
            return blobs::publish(&temp, marker);
        }
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(marker)
            .and_then(|mut f| f.write_all(line.as_bytes()))
            .map_err(err)
    }

    /// Closes the index's connections (SQLite: checkpoints its write-ahead log).
    pub async fn close(&self) {
        self.index.close().await
    }

    /// E.g. `sqlite index, folder /var/lib/treeon/cache/tiles`.
    pub fn describe(&self) -> &str {
        &self.description
    }

    /// The entry for `key`, if complete. A row whose bytes are missing or of the wrong
    /// length is removed (with its bytes) and reads as a miss.
    pub async fn get(&self, key: &CacheKey) -> Result<Option<Entry>, CacheError> {
        self.get_id(&key.id()).await
    }

    async fn get_id(&self, id: &str) -> Result<Option<Entry>, CacheError> {
        Ok(match self.read_id(id).await? {
            Read::Found(entry) => Some(entry),
            Read::Absent | Read::Repaired(_) => None,
        })
    }

    /// The entry of `id` with its bytes checked against the index (length, then sha256). A
    /// row whose bytes are missing, short or altered is removed with its bytes, logged, and
    /// read as [`Read::Repaired`]: the caller recomputes it.
    pub(crate) async fn read_id(&self, id: &str) -> Result<Read, CacheError> {
        let Some(row) = self.index.lookup(id).await? else {
            return Ok(Read::Absent);
        };
        let found = self.blobs.get(id, &row.format).await?;
        let damage = match found {
            Some(bytes) if bytes.len() as u64 == row.size => {
                let (bytes, digest) = tokio::task::spawn_blocking(move || {
                    let digest = format!("{:x}", Sha256::digest(&bytes));
                    (bytes, digest)
                })
                .await?;
                if digest == row.sha256 {
                    return Ok(Read::Found(Entry {
                        bytes,
                        sha256: row.sha256,
                        trees: row.trees,
                    }));
                }
                tracing::error!(
                    id,
                    expected = %row.sha256,
                    found = %digest,
                    "cached bytes do not match their digest (altered on disk or in the store): removing them"
                );
                Damage::Altered
            }
            other => {
                tracing::warn!(
                    id,
                    found = other.map(|b| b.len()),
                    expected = row.size,
                    "cache row without its complete bytes: removing it"
                );
                Damage::Incomplete
            }
        };
        self.blobs.delete(id, &row.format).await?;
        self.index.remove(id).await?;
        Ok(Read::Repaired(damage))
    }

    /// The index row of `key`, without reading its bytes (one index lookup; the bytes are
    /// not checked, so a row whose bytes were lost still answers until a [`Cache::get`]
    /// repairs it).
    pub async fn meta(&self, key: &CacheKey) -> Result<Option<Meta>, CacheError> {
        self.meta_id(&key.id()).await
    }

    /// [`Cache::meta`] by the key's id ([`CacheKey::id`]), for callers that hold it already.
    pub async fn meta_id(&self, id: &str) -> Result<Option<Meta>, CacheError> {
        Ok(self.index.lookup(id).await?.map(|row| Meta {
            size: row.size,
            sha256: row.sha256,
            trees: row.trees,
        }))
    }

    /// Whether `key` is cached completely and intact (for seeding: skip what is there).
    /// Reads the bytes to check their digest, and repairs as [`Cache::get`] does.
    pub async fn contains(&self, key: &CacheKey) -> Result<bool, CacheError> {
        Ok(matches!(self.read_id(&key.id()).await?, Read::Found(_)))
    }

    /// Stores `entry` under `key`: the bytes first (complete, atomically), then the row in
    /// one transaction. Storing a key again replaces it.
    pub async fn put(&self, key: &CacheKey, entry: &Entry) -> Result<(), CacheError> {
        self.put_id(key, &key.id(), entry).await
    }

    async fn put_id(&self, key: &CacheKey, id: &str, entry: &Entry) -> Result<(), CacheError> {
        self.blobs.put(id, &key.format, entry.bytes.clone()).await?;
        let row = Row {
            size: entry.bytes.len() as u64,
            sha256: entry.sha256.clone(),
            trees: entry.trees,
            format: key.format.clone(),
        };
        self.index.insert(key, id, &row).await
    }

    /// Removes what `purge` selects: the rows in one transaction, then their bytes. Returns
    /// the number of entries removed.
    pub async fn purge(&self, purge: &Purge) -> Result<u64, CacheError> {
        let removed = self.index.purge(purge).await;
        // Whatever the outcome, processes holding entries in memory look again. A marker
        // that cannot be written does not fail the purge (what they hold is still the
        // right bytes for its key; they would drop it later).
        if let Err(e) = self.mark_purge() {
            tracing::warn!(error = %e, "purge marker not written: servers keep what they hold in memory");
        }
        let removed = removed?;
        for (id, format) in &removed {
            self.blobs.delete(id, format).await?;
        }
        if purge.dataset.is_none() && purge.tiles.is_none() {
            // Purging everything also takes the temporary files a crashed or failed writer
            // left (older than any write in progress could be).
            let swept = self.blobs.sweep(STALE_TEMP).await?;
            if swept > 0 {
                tracing::info!(swept, "purge removed stale temporary files");
            }
        }
        Ok(removed.len() as u64)
    }

    /// Removes the temporary files a crashed writer left in a cache folder (a no-op for
    /// object stores, whose puts leave none). Only for the one instance that owns the
    /// folder, at its start. Returns how many it removed.
    pub async fn sweep(&self) -> Result<usize, CacheError> {
        self.blobs.sweep(std::time::Duration::ZERO).await
    }

    /// Number of entries in the index.
    pub async fn len(&self) -> Result<u64, CacheError> {
        self.index.count().await
    }

    pub async fn is_empty(&self) -> Result<bool, CacheError> {
        Ok(self.len().await? == 0)
    }
}

#[cfg(test)]
mod tests;
