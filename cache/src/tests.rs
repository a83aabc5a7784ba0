use object_store::ObjectStoreExt;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use super::*;

fn key(dataset: &str, z: u8, x: u32, y: u32, format: &str) -> CacheKey {
    CacheKey {
        dataset: dataset.into(),
        data_version: "d1".into(),
        model_version: "m/1".into(),
        z,
        x,
        y,
        format: format.into(),
        variant: String::new(),
    }
}

struct Fixture {
    dir: tempfile::TempDir,
}

impl Fixture {
    fn new() -> Self {
        Self {
            dir: tempfile::tempdir().unwrap(),
        }
    }
    fn index(&self) -> String {
        format!("sqlite:{}", self.dir.path().join("index.sqlite").display())
    }
    fn store(&self) -> PathBuf {
        self.dir.path().join("tiles")
    }
    async fn open(&self) -> Cache {
        Cache::open(&self.index(), self.store().to_str().unwrap())
            .await
            .unwrap()
    }
    fn file(&self, k: &CacheKey) -> PathBuf {
        let id = k.id();
        self.store()
            .join(&id[..2])
            .join(format!("{id}.{}", k.format))
    }
}

#[test]
fn key_ids_differ_for_every_field_and_split() {
    let k = key("a", 18, 1, 2, "las");
    let mut variants = vec![k.clone()];
    let mut v = k.clone();
    v.dataset = "b".into();
    variants.push(v);
    let mut v = k.clone();
    v.data_version = "d2".into();
    variants.push(v);
    let mut v = k.clone();
    v.model_version = "m/2".into();
    variants.push(v);
    variants.push(key("a", 17, 1, 2, "las"));
    variants.push(key("a", 18, 2, 2, "las"));
    variants.push(key("a", 18, 1, 3, "las"));
    variants.push(key("a", 18, 1, 2, "laz"));
    let mut v = k.clone();
    v.variant = "crs=4978".into();
    variants.push(v);
    // The same characters split differently between fields.
    let mut v = k.clone();
    v.dataset = "ad".into();
    v.data_version = "1".into();
    variants.push(v);
    let ids: std::collections::HashSet<_> = variants.iter().map(CacheKey::id).collect();
    assert_eq!(ids.len(), variants.len());
    assert_eq!(k.id(), key("a", 18, 1, 2, "las").id(), "stable");
    assert_eq!(k.id().len(), 64);
}

#[tokio::test]
async fn stores_and_reads_back_across_reopen() {
    let f = Fixture::new();
    let k = key("a", 18, 1, 2, "las");
    {
        let c = f.open().await;
        assert_eq!(c.get(&k).await.unwrap(), None);
        let e = Entry::new(b"hello tile".to_vec(), 3);
        c.put(&k, &e).await.unwrap();
        assert_eq!(c.get(&k).await.unwrap(), Some(e.clone()));
        assert!(c.contains(&k).await.unwrap());
        assert!(!c.contains(&key("a", 18, 1, 2, "laz")).await.unwrap());
        // Storing again replaces.
        let e2 = Entry::new(b"other".to_vec(), 1);
        c.put(&k, &e2).await.unwrap();
        assert_eq!(c.get(&k).await.unwrap(), Some(e2));
        assert_eq!(c.len().await.unwrap(), 1);
    }
    let c = f.open().await;
    let got = c.get(&k).await.unwrap().unwrap();
    assert_eq!(&got.bytes[..], b"other");
    assert_eq!(got.trees, 1);
    assert_eq!(got.etag(), format!("\"{}\"", &got.sha256[..32]));
}

#[tokio::test]
async fn meta_answers_from_the_index_without_the_bytes() {
    let f = Fixture::new();
    let c = f.open().await;
    let k = key("a", 18, 1, 2, "glb");
    assert_eq!(c.meta(&k).await.unwrap(), None);
    let e = Entry::new(b"tile bytes".to_vec(), 4);
    c.put(&k, &e).await.unwrap();
    let want = Meta {
        size: 10,
        sha256: e.sha256.clone(),
        trees: 4,
    };
    assert_eq!(c.meta(&k).await.unwrap(), Some(want.clone()));
    assert_eq!(c.meta_id(&k.id()).await.unwrap(), Some(want.clone()));
    assert_eq!(want.etag(), e.etag());
    // The bytes gone: the row still answers a revalidation (nothing reads the file) …
    std::fs::remove_file(f.file(&k)).unwrap();
    assert_eq!(c.meta(&k).await.unwrap(), Some(want));
    // … until a read finds them missing and removes the row.
    assert_eq!(c.get(&k).await.unwrap(), None);
    assert_eq!(c.meta(&k).await.unwrap(), None);
    assert_eq!(etag("0123"), "\"0123\"", "short hashes are not cut");
}

#[tokio::test]
async fn every_purge_changes_the_purge_stamp_seen_by_other_handles() {
    let f = Fixture::new();
    let a = f.open().await;
    let b = f.open().await; // another process on the same files
    let before = a.purge_stamp().expect("SQLite has a marker");
    assert_eq!(b.purge_stamp(), Some(before));
    a.put(&key("a", 18, 1, 2, "las"), &Entry::new(b"x".to_vec(), 1))
        .await
        .unwrap();
    assert_eq!(b.purge_stamp(), Some(before), "stores are not purges");
    let mut seen = vec![before];
    for _ in 0..3 {
        // Even a purge that removes nothing, twice within a clock tick.
        a.purge(&Purge::default()).await.unwrap();
        let now = b.purge_stamp().unwrap();
        assert!(!seen.contains(&now), "{now:?} seen before");
        seen.push(now);
    }
    // PostgreSQL has no marker: callers check the index instead.
    assert_eq!(Index::sqlite_file("postgres://u@h/db"), None);
    assert_eq!(Index::sqlite_file("sqlite::memory:"), None);
}

#[tokio::test]
async fn crash_before_rename_leaves_a_miss_and_a_temp_file_that_sweep_removes() {
    let f = Fixture::new();
    let c = f.open().await;
    let k = key("a", 18, 1, 2, "glb");
    // The writer died after writing (and syncing) the temporary file, before the rename.
    let temp = blobs::write_temp(&f.file(&k), b"partial or complete, never seen").unwrap();
    assert!(temp.exists());
    drop(c);
    let c = f.open().await;
    assert_eq!(c.get(&k).await.unwrap(), None);
    assert!(!f.file(&k).exists());
    assert_eq!(c.sweep().await.unwrap(), 1);
    assert!(!temp.exists());
    assert_eq!(c.sweep().await.unwrap(), 0);
    let e = Entry::new(b"real".to_vec(), 2);
    c.put(&k, &e).await.unwrap();
    assert_eq!(c.get(&k).await.unwrap(), Some(e));
}

#[tokio::test]
async fn crash_between_rename_and_commit_is_a_miss_then_overwritten() {
    let f = Fixture::new();
    let c = f.open().await;
    let k = key("a", 18, 1, 2, "las");
    // The file is complete under its final name, but the row was never committed.
    let temp = blobs::write_temp(&f.file(&k), b"orphan bytes").unwrap();
    blobs::publish(&temp, &f.file(&k)).unwrap();
    drop(c);
    let c = f.open().await;
    assert_eq!(c.get(&k).await.unwrap(), None);
    assert!(!c.contains(&k).await.unwrap());
    assert_eq!(c.len().await.unwrap(), 0);
    let e = Entry::new(b"fresh".to_vec(), 1);
    c.put(&k, &e).await.unwrap();
    assert_eq!(c.get(&k).await.unwrap(), Some(e));
    assert_eq!(std::fs::read(f.file(&k)).unwrap(), b"fresh");
}

#[tokio::test]
async fn a_row_without_its_complete_file_is_a_miss_and_is_removed() {
    let f = Fixture::new();
    let c = f.open().await;
    let gone = key("a", 18, 1, 2, "las");
    let short = key("a", 18, 1, 3, "las");
    for k in [&gone, &short] {
        c.put(k, &Entry::new(vec![7u8; 100], 1)).await.unwrap();
    }
    std::fs::remove_file(f.file(&gone)).unwrap();
    std::fs::write(f.file(&short), [7u8; 40]).unwrap();
    assert_eq!(c.len().await.unwrap(), 2);
    assert!(!c.contains(&gone).await.unwrap());
    assert_eq!(c.get(&short).await.unwrap(), None);
    assert!(!f.file(&short).exists(), "the truncated file is removed");
    assert_eq!(c.len().await.unwrap(), 0, "both rows repaired away");
}

/// Bytes altered in place (same length: a flipped bit, a disk that lies) fail their digest:
/// a miss, the row and file removed, the fetch recomputes and reports a `verify` error, and
/// seeding (`contains`) does not skip it.
#[tokio::test]
async fn altered_bytes_fail_their_digest_and_are_recomputed() {
    let f = Fixture::new();
    let c = Arc::new(f.open().await);
    let (seeded, served) = (key("a", 18, 1, 2, "las"), key("a", 18, 1, 3, "glb"));
    for k in [&seeded, &served] {
        c.put(k, &Entry::new(vec![7u8; 100], 1)).await.unwrap();
        let mut bytes = std::fs::read(f.file(k)).unwrap();
        bytes[50..58].iter_mut().for_each(|b| *b ^= 0xff);
        std::fs::write(f.file(k), &bytes).unwrap();
    }
    assert!(!c.contains(&seeded).await.unwrap(), "seeding recomputes it");
    assert!(!f.file(&seeded).exists());
    let flights: Arc<Flights<String>> = Arc::new(Flights::new(Some(c.clone())));
    let got = flights
        .fetch(served.clone(), || async {
            Ok(Entry::new(vec![7u8; 100], 1))
        })
        .await
        .unwrap();
    assert_eq!(got.source, Source::Miss);
    assert_eq!(got.errors, vec![CacheOp::Verify]);
    assert_eq!(got.entry.bytes, Bytes::from(vec![7u8; 100]));
    assert_eq!(c.get(&served).await.unwrap(), Some(got.entry), "repaired");
    assert_eq!(c.len().await.unwrap(), 1);
}

/// A store that fails (here the rename: a folder sits at the entry's name) leaves no
/// temporary file behind; a full purge also removes stale ones a crash left.
#[tokio::test]
async fn failed_stores_leave_no_temporary_files_and_purge_sweeps_stale_ones() {
    let f = Fixture::new();
    let c = f.open().await;
    let k = key("a", 18, 1, 2, "glb");
    std::fs::create_dir_all(f.file(&k).join("in-the-way")).unwrap();
    assert!(c.put(&k, &Entry::new(b"bytes".to_vec(), 1)).await.is_err());
    let folder = f.file(&k).parent().unwrap().to_owned();
    let temps = |folder: &std::path::Path| {
        std::fs::read_dir(folder)
            .unwrap()
            .filter(|e| {
                let name = e.as_ref().unwrap().file_name();
                name.to_string_lossy().contains(blobs::TEMP_MARK)
            })
            .count()
    };
    assert_eq!(
        temps(&folder),
        0,
        "the failed store's temporary file is removed"
    );
    // A crash leaves one; a young one (a write in progress) survives a full purge.
    let other = key("a", 18, 1, 3, "glb");
    let stale = blobs::write_temp(&f.file(&other), b"crashed").unwrap();
    let young = blobs::write_temp(&f.file(&other), b"in progress").unwrap();
    let hour_ago = std::time::SystemTime::now() - Duration::from_secs(3600);
    std::fs::File::options()
        .write(true)
        .open(&stale)
        .unwrap()
        .set_modified(hour_ago)
        .unwrap();
    c.purge(&Purge::default()).await.unwrap();
    assert!(
        !stale.exists(),
        "a stale temporary file is swept by purge --all"
    );
    assert!(young.exists(), "a write in progress is left alone");
}

/// Noise written into the middle of the SQLite index: opening it is refused with the
/// integrity check's findings, not accepted to fail on every lookup.
#[tokio::test]
async fn a_damaged_sqlite_index_is_refused_at_open() {
    use std::io::{Seek, SeekFrom, Write};
    let f = Fixture::new();
    let c = f.open().await;
    fill(&c).await;
    c.close().await;
    let file = f.dir.path().join("index.sqlite");
    let len = std::fs::metadata(&file).unwrap().len();
    assert!(len >= 16 * 1024, "index of {len} bytes");
    let mut db = std::fs::File::options().write(true).open(&file).unwrap();
    db.seek(SeekFrom::Start(len / 2 / 4096 * 4096)).unwrap();
    let noise: Vec<u8> = (0..4096u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    db.write_all(&noise).unwrap();
    drop(db);
    let err = Cache::open(&f.index(), f.store().to_str().unwrap())
        .await
        .err()
        .expect("a damaged index is refused");
    assert!(matches!(err, CacheError::Damaged { .. }), "{err}");
    assert!(err.to_string().contains("move it aside"), "{err}");
}

/// A 4 × 4 block of tiles at z17..=19 in two datasets.
async fn fill(c: &Cache) -> Vec<CacheKey> {
    let mut keys = Vec::new();
    for ds in ["a", "b"] {
        for z in 17..=19u8 {
            for x in 100..104u32 {
                for y in 200..204u32 {
                    let k = key(ds, z, x, y, if x % 2 == 0 { "las" } else { "glb" });
                    c.put(&k, &Entry::new(format!("{ds}{z}{x}{y}").into_bytes(), 0))
                        .await
                        .unwrap();
                    keys.push(k);
                }
            }
        }
    }
    keys
}

async fn present(c: &Cache, keys: &[CacheKey]) -> Vec<bool> {
    let mut out = Vec::new();
    for k in keys {
        out.push(c.contains(k).await.unwrap());
    }
    out
}

#[tokio::test]
async fn purge_selects_exactly_the_tiles_asked_for() {
    let f = Fixture::new();
    let c = f.open().await;
    let keys = fill(&c).await;
    let ranges = vec![
        TileRange {
            z: 18,
            x_min: 101,
            x_max: 102,
            y_min: 200,
            y_max: 201,
            numbering: Numbering::Xyz,
        },
        TileRange {
            z: 19,
            x_min: 103,
            x_max: 110,
            y_min: 203,
            y_max: 203,
            numbering: Numbering::Xyz,
        },
    ];
    let n = c
        .purge(&Purge {
            dataset: Some("a".into()),
            tiles: Some(ranges.clone()),
        })
        .await
        .unwrap();
    let selected = |k: &CacheKey| {
        k.dataset == "a"
            && ranges.iter().any(|r| {
                r.z == k.z
                    && (r.x_min..=r.x_max).contains(&k.x)
                    && (r.y_min..=r.y_max).contains(&k.y)
            })
    };
    let expected: Vec<bool> = keys.iter().map(|k| !selected(k)).collect();
    assert_eq!(n, 5);
    assert_eq!(present(&c, &keys).await, expected);
    for k in keys.iter().filter(|k| selected(k)) {
        assert!(!f.file(k).exists(), "{k:?} file removed");
    }
    // The same ranges in every dataset.
    let n = c
        .purge(&Purge {
            dataset: None,
            tiles: Some(ranges),
        })
        .await
        .unwrap();
    assert_eq!(n, 5, "b's tiles in the ranges");
    // A whole dataset, then everything.
    let n = c
        .purge(&Purge {
            dataset: Some("b".into()),
            tiles: None,
        })
        .await
        .unwrap();
    assert_eq!(n, 48 - 5);
    assert!(
        present(&c, &keys).await[..48]
            .iter()
            .filter(|p| **p)
            .count()
            == 48 - 5
    );
    let n = c.purge(&Purge::default()).await.unwrap();
    assert_eq!(n, 48 - 5);
    assert!(c.is_empty().await.unwrap());
}

#[tokio::test]
async fn purge_ranges_keep_to_their_numbering() {
    let f = Fixture::new();
    let c = f.open().await;
    // The same z/x/y as an XYZ tile and as a geographic one (content, subtree).
    let xyz = key("a", 17, 5, 6, "glb");
    let content = CacheKey {
        variant: format!("lod=2&{GEOGRAPHIC_VARIANT}"),
        ..xyz.clone()
    };
    let subtree = CacheKey {
        format: "subtree".into(),
        variant: format!("window=9&{GEOGRAPHIC_VARIANT}"),
        ..xyz.clone()
    };
    for k in [&xyz, &content, &subtree] {
        c.put(k, &Entry::new(b"x".to_vec(), 0)).await.unwrap();
    }
    let range = |numbering| Purge {
        dataset: None,
        tiles: Some(vec![TileRange {
            z: 17,
            x_min: 5,
            x_max: 5,
            y_min: 6,
            y_max: 6,
            numbering,
        }]),
    };
    assert_eq!(c.purge(&range(Numbering::Geographic)).await.unwrap(), 2);
    assert_eq!(
        present(&c, &[xyz.clone(), content.clone(), subtree.clone()]).await,
        [true, false, false]
    );
    for k in [&content, &subtree] {
        c.put(k, &Entry::new(b"x".to_vec(), 0)).await.unwrap();
    }
    assert_eq!(c.purge(&range(Numbering::Xyz)).await.unwrap(), 1);
    assert_eq!(
        present(&c, &[xyz, content, subtree]).await,
        [false, true, true]
    );
}

async fn concurrent_cold_requests(cache: Option<Arc<Cache>>) {
    let flights: Arc<Flights<String>> = Arc::new(Flights::new(cache.clone()));
    let computed = Arc::new(AtomicUsize::new(0));
    let k = key("a", 18, 5, 6, "laz");
    let mut tasks = Vec::new();
    for _ in 0..16 {
        let (flights, computed, k) = (flights.clone(), computed.clone(), k.clone());
        tasks.push(tokio::spawn(async move {
            flights
                .fetch(k, move || async move {
                    computed.fetch_add(1, Ordering::SeqCst);
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    Ok(Entry::new(b"computed once".to_vec(), 4))
                })
                .await
        }));
    }
    let mut sources = Vec::new();
    for t in tasks {
        let got = t.await.unwrap().unwrap();
        assert_eq!(&got.entry.bytes[..], b"computed once");
        sources.push(got.source);
    }
    assert_eq!(computed.load(Ordering::SeqCst), 1);
    assert_eq!(sources.iter().filter(|s| **s == Source::Miss).count(), 1);
    assert_eq!(sources.iter().filter(|s| **s == Source::Joined).count(), 15);
    assert_eq!(flights.in_flight(), 0);
    // Afterwards: a hit with a cache, a new computation without.
    let c2 = computed.clone();
    let got = flights
        .fetch(k, move || async move {
            c2.fetch_add(1, Ordering::SeqCst);
            Ok(Entry::new(b"computed once".to_vec(), 4))
        })
        .await
        .unwrap();
    let (source, count) = if cache.is_some() {
        (Source::Hit, 1)
    } else {
        (Source::Miss, 2)
    };
    assert_eq!(got.source, source);
    assert_eq!(computed.load(Ordering::SeqCst), count);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_cold_requests_compute_once() {
    let f = Fixture::new();
    concurrent_cold_requests(Some(Arc::new(f.open().await))).await;
    concurrent_cold_requests(None).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_computation_is_shared_then_retried() {
    let f = Fixture::new();
    let flights: Arc<Flights<String>> = Arc::new(Flights::new(Some(Arc::new(f.open().await))));
    let k = key("a", 18, 5, 6, "las");
    let calls = Arc::new(AtomicUsize::new(0));
    let run = |fail: bool| {
        let (flights, calls, k) = (flights.clone(), calls.clone(), k.clone());
        tokio::spawn(async move {
            flights
                .fetch(k, move || async move {
                    calls.fetch_add(1, Ordering::SeqCst);
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    if fail {
                        Err("broken raster".to_string())
                    } else {
                        Ok(Entry::new(b"ok".to_vec(), 0))
                    }
                })
                .await
        })
    };
    let (a, b) = (run(true), run(true));
    for r in [a.await.unwrap(), b.await.unwrap()] {
        assert_eq!(r.unwrap_err(), FlightError::Compute("broken raster".into()));
    }
    assert_eq!(calls.load(Ordering::SeqCst), 1);
    assert_eq!(run(false).await.unwrap().unwrap().source, Source::Miss);
    assert_eq!(calls.load(Ordering::SeqCst), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_computation_is_aborted_not_hung() {
    let flights: Arc<Flights<String>> = Arc::new(Flights::new(None));
    let r = flights
        .fetch(key("a", 18, 5, 6, "las"), || async {
            if std::hint::black_box(true) {
                panic!("bug in a stage");
            }
            Ok(Entry::new(Vec::new(), 0))
        })
        .await;
    assert_eq!(r.unwrap_err(), FlightError::Aborted);
    assert_eq!(flights.in_flight(), 0);
}

/// The object-store back end, through `object_store`'s in-memory and local-file stores.
#[tokio::test]
async fn object_store_backends_store_repair_and_purge() {
    let f = Fixture::new();
    let file_url = format!("file://{}", f.dir.path().join("objects").display());
    for store in ["memory://", file_url.as_str()] {
        let index = format!(
            "sqlite:{}",
            f.dir
                .path()
                .join(format!("{}.sqlite", store.len()))
                .display()
        );
        let c = Cache::open(&index, store).await.unwrap();
        assert!(c.describe().contains("object store"), "{}", c.describe());
        let keys = fill(&c).await;
        assert_eq!(
            c.get(&keys[3]).await.unwrap().unwrap().bytes,
            Bytes::from("a17100203")
        );
        // Lose one object behind the index's back: a miss, and the row goes.
        let Blobs::Object {
            store: s, prefix, ..
        } = &c.blobs
        else {
            panic!("not an object store")
        };
        let id = keys[0].id();
        s.delete(&Blobs::object_path(prefix, &id, &keys[0].format))
            .await
            .unwrap();
        assert_eq!(c.get(&keys[0]).await.unwrap(), None);
        assert_eq!(c.len().await.unwrap(), 95);
        let n = c
            .purge(&Purge {
                dataset: Some("b".into()),
                tiles: Some(vec![TileRange {
                    z: 17,
                    x_min: 0,
                    x_max: u32::MAX,
                    y_min: 0,
                    y_max: u32::MAX,
                    numbering: Numbering::Xyz,
                }]),
            })
            .await
            .unwrap();
        assert_eq!(n, 16);
        assert_eq!(c.len().await.unwrap(), 95 - 16);
        assert!(!c.contains(&keys[48]).await.unwrap(), "b z17 gone");
        assert!(c.contains(&keys[48 + 16]).await.unwrap(), "b z18 kept");
    }
}

#[tokio::test]
async fn bad_locations_are_config_errors() {
    for (index, store) in [("mysql://x", "/tmp"), ("sqlite::memory:", "ftp://x/y")] {
        let e = Cache::open(index, store).await.err().expect("refused");
        assert!(
            matches!(e, CacheError::Config(_) | CacheError::Object(_)),
            "{e}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_computation_outlives_its_waiters_and_lands_in_the_cache() {
    let f = Fixture::new();
    let cache = Arc::new(f.open().await);
    let flights: Arc<Flights<String>> = Arc::new(Flights::new(Some(cache.clone())));
    let k = key("a", 18, 7, 7, "glb");
    let calls = Arc::new(AtomicUsize::new(0));
    let c = calls.clone();
    // The only waiter gives up (a client timeout) long before the computation ends.
    let gave_up = tokio::time::timeout(
        Duration::from_millis(20),
        flights.fetch(k.clone(), move || async move {
            c.fetch_add(1, Ordering::SeqCst);
            tokio::time::sleep(Duration::from_millis(300)).await;
            Ok(Entry::new(b"slow tile".to_vec(), 1))
        }),
    )
    .await;
    assert!(gave_up.is_err());
    // A request meanwhile joins the running computation instead of starting another.
    let c = calls.clone();
    let joined = flights
        .fetch(k.clone(), move || async move {
            c.fetch_add(1, Ordering::SeqCst);
            Ok(Entry::new(b"second".to_vec(), 1))
        })
        .await
        .unwrap();
    assert_eq!(joined.source, Source::Joined);
    assert_eq!(&joined.entry.bytes[..], b"slow tile");
    assert_eq!(calls.load(Ordering::SeqCst), 1);
    assert_eq!(
        &cache.get(&k).await.unwrap().unwrap().bytes[..],
        b"slow tile"
    );
}
