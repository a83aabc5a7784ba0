//! Where the cached bytes live: a local folder, or an object store.
//!
//! The folder is written by hand rather than through `object_store`'s `LocalFileSystem`
//! because the crash guarantee needs an fsync of the file before the rename and of the
//! folder after it, which that backend does not do.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use bytes::Bytes;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};

use crate::CacheError;

pub(crate) enum Blobs {
    Dir(PathBuf),
    Object {
        store: Arc<dyn ObjectStore>,
        prefix: ObjectPath,
        url: String,
    },
}

/// `ab/abcdef….las`: the first two hex digits spread the files over 256 folders.
fn relative(id: &str, format: &str) -> String {
    format!("{}/{id}.{format}", &id[..2])
}

pub(crate) const TEMP_MARK: &str = ".tmp-";

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CacheError + '_ {
    move |source| CacheError::Io {
        path: path.to_owned(),
        source,
    }
}

impl Blobs {
    pub fn open(spec: &str) -> Result<Blobs, CacheError> {
        if !spec.contains("://") {
            let dir = PathBuf::from(spec);
            std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
            return Ok(Blobs::Dir(dir));
        }
        let url = url::Url::parse(spec)
            .map_err(|e| CacheError::Config(format!("cache store {spec:?}: {e}")))?;
        let (store, prefix): (Arc<dyn ObjectStore>, ObjectPath) = if url.scheme() == "s3" {
            // Credentials, region and endpoint (e.g. MinIO) from the usual AWS_* variables.
            let s3 = object_store::aws::AmazonS3Builder::from_env()
                .with_url(spec)
                .build()?;
            let prefix = ObjectPath::parse(url.path()).map_err(object_store::Error::from)?;
            (Arc::new(s3), prefix)
        } else {
            let (store, prefix) = object_store::parse_url(&url)?;
            (Arc::from(store), prefix)
        };
        Ok(Blobs::Object {
            store,
            prefix,
            url: url.to_string(),
        })
    }

    pub fn describe(&self) -> String {
        match self {
            Blobs::Dir(d) => format!("folder {}", d.display()),
            Blobs::Object { url, .. } => format!("object store {url}"),
        }
    }

    pub(crate) fn object_path(prefix: &ObjectPath, id: &str, format: &str) -> ObjectPath {
        relative(id, format)
            .split('/')
            .fold(prefix.clone(), |p, part| p.join(part))
    }

    pub async fn put(&self, id: &str, format: &str, bytes: Bytes) -> Result<(), CacheError> {
        match self {
            Blobs::Dir(dir) => {
                let target = dir.join(relative(id, format));
                tokio::task::spawn_blocking(move || {
                    let temp = write_temp(&target, &bytes)?;
                    publish(&temp, &target)
                })
                .await?
            }
            Blobs::Object { store, prefix, .. } => {
                let path = Self::object_path(prefix, id, format);
                store.put(&path, PutPayload::from_bytes(bytes)).await?;
                Ok(())
            }
        }
    }

    pub async fn get(&self, id: &str, format: &str) -> Result<Option<Bytes>, CacheError> {
        match self {
            Blobs::Dir(dir) => {
                let path = dir.join(relative(id, format));
                match tokio::fs::read(&path).await {
                    Ok(b) => Ok(Some(Bytes::from(b))),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(io_err(&path)(e)),
                }
            }
            Blobs::Object { store, prefix, .. } => {
                match store.get(&Self::object_path(prefix, id, format)).await {
                    Ok(r) => Ok(Some(r.bytes().await?)),
                    Err(object_store::Error::NotFound { .. }) => Ok(None),
                    Err(e) => Err(e.into()),
                }
            }
        }
    }

    /// Deletes the bytes; absent bytes are no error.
    pub async fn delete(&self, id: &str, format: &str) -> Result<(), CacheError> {
        match self {
            Blobs::Dir(dir) => {
                let path = dir.join(relative(id, format));
                match tokio::fs::remove_file(&path).await {
                    Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_err(&path)(e)),
                    _ => Ok(()),
                }
            }
            Blobs::Object { store, prefix, .. } => {
                match store.delete(&Self::object_path(prefix, id, format)).await {
                    Err(e) if !matches!(e, object_store::Error::NotFound { .. }) => Err(e.into()),
                    _ => Ok(()),
                }
            }
        }
    }

    /// Removes the temporary files in the folder last modified at least `min_age` ago
    /// (zero: all of them, for the owner at its start; a purge passes a longer age so it
    /// never takes a file a running writer is still filling).
    pub async fn sweep(&self, min_age: std::time::Duration) -> Result<usize, CacheError> {
        let Blobs::Dir(dir) = self else {
            return Ok(0);
        };
        let dir = dir.clone();
        tokio::task::spawn_blocking(move || {
            let mut removed = 0;
            for sub in std::fs::read_dir(&dir).map_err(io_err(&dir))? {
                let sub = sub.map_err(io_err(&dir))?.path();
                if !sub.is_dir() {
                    continue;
                }
                for f in std::fs::read_dir(&sub).map_err(io_err(&sub))? {
                    let f = f.map_err(io_err(&sub))?.path();
                    let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("");
                    let old_enough = || {
                        std::fs::metadata(&f)
                            .and_then(|m| m.modified())
                            .is_ok_and(|t| t.elapsed().is_ok_and(|age| age >= min_age))
                    };
                    if name.starts_with('.') && name.contains(TEMP_MARK) && old_enough() {
                        std::fs::remove_file(&f).map_err(io_err(&f))?;
                        removed += 1;
                    }
                }
            }
            Ok(removed)
        })
        .await?
    }
}

/// Writes `bytes` to a new temporary file beside `target` and fsyncs it: step one of an
/// atomic store (a crash here leaves only a temporary file, which [`Blobs::sweep`] removes).
pub(crate) fn write_temp(target: &Path, bytes: &[u8]) -> Result<PathBuf, CacheError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let dir = target.parent().expect("cache paths have a folder");
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let name = target.file_name().and_then(|n| n.to_str()).unwrap_or("x");
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let temp = dir.join(format!(".{name}{TEMP_MARK}{}-{n}", std::process::id()));
    let written = std::fs::File::create(&temp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    match written {
        Ok(()) => Ok(temp),
        Err(e) => {
            // A full disk or a failing one: leave nothing behind (a partial file is useless).
            let _ = std::fs::remove_file(&temp);
            Err(io_err(&temp)(e))
        }
    }
}

/// Renames the complete temporary file over `target` and fsyncs the folder, so the new
/// name survives a crash: step two (the row is committed only after this).
pub(crate) fn publish(temp: &Path, target: &Path) -> Result<(), CacheError> {
    if let Err(e) = std::fs::rename(temp, target) {
        let _ = std::fs::remove_file(temp);
        return Err(io_err(target)(e));
    }
    let dir = target.parent().expect("cache paths have a folder");
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err(dir))
}
