//! Responses held in memory: the hot tile cache (bounded by bytes, least recently used
//! out first) and each response's compressed variants.
//!
//! A cached tile is read from the cache's byte store once and then served from memory;
//! its gzip and brotli bodies are compressed once, on the first request that accepts
//! them, and kept beside it (counted in the same byte budget). Every hit is checked
//! against purges, so that one — through this server, the CLI on the same SQLite, or
//! another instance on a shared PostgreSQL — is seen at the next request: with SQLite by
//! one `stat` of the cache's purge marker (a change drops everything held), with
//! PostgreSQL by the entry's index row (no bytes; a row gone or naming other bytes drops
//! the entry).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use axum::http::{HeaderMap, HeaderValue, header};
use bytes::Bytes;
use lru::LruCache;
use tokio::sync::OnceCell;
use treeon_cache::{Entry, PurgeStamp};

/// A content coding treeon sends (besides identity).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Gzip,
    Br,
}

impl Encoding {
    /// The `Content-Encoding` token, also the suffix of the representation's ETag.
    pub fn name(self) -> &'static str {
        match self {
            Encoding::Gzip => "gzip",
            Encoding::Br => "br",
        }
    }

    /// The coding a request accepts best, by `Accept-Encoding` quality (brotli on a tie:
    /// it is the smaller one for glb and JSON); `None`: identity. `*` counts for both;
    /// `q=0` refuses.
    pub fn negotiate(headers: &HeaderMap) -> Option<Encoding> {
        let (mut gzip, mut br, mut any) = (None::<f32>, None::<f32>, None::<f32>);
        for value in headers.get_all(header::ACCEPT_ENCODING) {
            let Ok(value) = value.to_str() else { continue };
            for item in value.split(',') {
                let mut parts = item.split(';');
                let coding = parts.next().unwrap_or("").trim();
                let mut q = 1.0;
                for p in parts {
                    if let Some(v) = p.trim().strip_prefix("q=").or(p.trim().strip_prefix("Q=")) {
                        q = v.trim().parse().unwrap_or(0.0);
                    }
                }
                let slot = if coding.eq_ignore_ascii_case("gzip")
                    || coding.eq_ignore_ascii_case("x-gzip")
                {
                    &mut gzip
                } else if coding.eq_ignore_ascii_case("br") {
                    &mut br
                } else if coding == "*" {
                    &mut any
                } else {
                    continue;
                };
                *slot = Some(slot.map_or(q, |old: f32| old.max(q)));
            }
        }
        let gzip = gzip.or(any).unwrap_or(0.0);
        let br = br.or(any).unwrap_or(0.0);
        if br > 0.0 && br >= gzip {
            Some(Encoding::Br)
        } else if gzip > 0.0 {
            Some(Encoding::Gzip)
        } else {
            None
        }
    }

    /// Compresses `data`: gzip at level 6 (zlib's default), brotli at quality 5 with a
    /// 4 MiB window (measured on demo tiles: near quality 11's size at a fraction of its
    /// time; it runs once per entry, not per response).
    pub fn compress(self, data: &[u8]) -> Vec<u8> {
        use std::io::Write;
        match self {
            Encoding::Gzip => {
                let mut e = flate2::write::GzEncoder::new(
                    Vec::with_capacity(data.len() / 3),
                    flate2::Compression::new(6),
                );
                e.write_all(data).expect("writes into memory");
                e.finish().expect("writes into memory")
            }
            Encoding::Br => {
                let mut out = Vec::with_capacity(data.len() / 3);
                {
                    let mut w = brotli::CompressorWriter::new(&mut out, 64 * 1024, 5, 22);
                    w.write_all(data).expect("writes into memory");
                }
                out
            }
        }
    }
}

/// Bodies under this many bytes are sent as they are (as tower-http's default predicate).
const MIN_COMPRESS_BYTES: usize = 32;

/// One response's bytes with their tag and their compressed variants (made on demand).
pub struct Variants {
    pub entry: Entry,
    /// The identity ETag, ready to send.
    pub etag: HeaderValue,
    gzip: OnceCell<Option<Bytes>>,
    br: OnceCell<Option<Bytes>>,
    /// Bytes held: the entry's plus its variants'.
    size: AtomicUsize,
}

impl Variants {
    pub fn new(entry: Entry) -> Self {
        let etag = HeaderValue::from_str(&entry.etag()).expect("hex in quotes");
        let size = entry.bytes.len() + SLOT_OVERHEAD;
        Self {
            entry,
            etag,
            gzip: OnceCell::new(),
            br: OnceCell::new(),
            size: AtomicUsize::new(size),
        }
    }

    /// Bytes held by this response in memory.
    pub fn size(&self) -> usize {
        self.size.load(Ordering::Relaxed)
    }

    fn cell(&self, enc: Encoding) -> &OnceCell<Option<Bytes>> {
        match enc {
            Encoding::Gzip => &self.gzip,
            Encoding::Br => &self.br,
        }
    }

    /// The body in `enc`, compressed on a blocking thread by the first caller (concurrent
    /// callers wait for that one) and kept. `None` when compression does not shrink it (or
    /// the body is tiny): send identity. The second value is true for the caller that
    /// compressed.
    pub async fn encoded(&self, enc: Encoding) -> (Option<Bytes>, bool) {
        let made = std::sync::atomic::AtomicBool::new(false);
        let flag = &made;
        let body = self
            .cell(enc)
            .get_or_init(|| async move {
                flag.store(true, Ordering::Relaxed);
                let data = self.entry.bytes.clone();
                if data.len() < MIN_COMPRESS_BYTES {
                    return None;
                }
                let packed = tokio::task::spawn_blocking(move || {
                    let packed = enc.compress(&data);
                    (packed.len() < data.len()).then(|| Bytes::from(packed))
                })
                .await
                .ok()
                .flatten();
                if let Some(p) = &packed {
                    self.size.fetch_add(p.len(), Ordering::Relaxed);
                }
                packed
            })
            .await
            .clone();
        (body, made.load(Ordering::Relaxed))
    }

    /// The variant if it has been made already.
    pub fn encoded_now(&self, enc: Encoding) -> Option<Option<Bytes>> {
        self.cell(enc).get().cloned()
    }
}

/// Per-entry bookkeeping counted against the budget besides the bytes (key, tags, map).
const SLOT_OVERHEAD: usize = 256;

/// Counts of what the hot cache did, for the metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct HotStats {
    pub entries: usize,
    pub bytes: usize,
    pub evicted: u64,
}

struct Inner {
    /// Each response with the bytes counted for it (its size when kept, plus the
    /// variants [`Hot::account`] added since).
    lru: LruCache<String, (Arc<Variants>, usize)>,
    used: usize,
    evicted: u64,
}

/// The hot tile cache: cache-key id → the response in memory, least recently used out
/// first once the bytes pass the budget. A budget of 0 keeps nothing.
pub struct Hot {
    limit: usize,
    inner: Mutex<Inner>,
    /// The cache's purge stamp when the entries held were known good (SQLite only).
    stamp: Mutex<Option<PurgeStamp>>,
}

impl Hot {
    pub fn new(limit_bytes: usize) -> Self {
        Self {
            limit: limit_bytes,
            inner: Mutex::new(Inner {
                lru: LruCache::unbounded(),
                used: 0,
                evicted: 0,
            }),
            stamp: Mutex::new(None),
        }
    }

    /// Whether the cache's purge stamp is still `now`: if not (a purge by anyone since),
    /// everything held is dropped, `now` remembered, and the answer is false. With a
    /// stamp a hit costs one `stat` instead of an index query.
    pub fn unchanged_since_purge(&self, now: PurgeStamp) -> bool {
        let mut stamp = self.stamp.lock().unwrap_or_else(|p| p.into_inner());
        if *stamp == Some(now) {
            return true;
        }
        *stamp = Some(now);
        drop(stamp);
        self.clear();
        false
    }

    /// Whether `now` is the purge stamp the entries held were last known good at, without
    /// dropping anything when it is not (the fast path leaves that, and its counting, to
    /// the router's path).
    pub fn known_unchanged(&self, now: PurgeStamp) -> bool {
        *self.stamp.lock().unwrap_or_else(|p| p.into_inner()) == Some(now)
    }

    pub fn enabled(&self) -> bool {
        self.limit > 0
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // The counts are all a panic could leave off, and only by one entry.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The response for `id`, marked most recently used.
    pub fn get(&self, id: &str) -> Option<Arc<Variants>> {
        if !self.enabled() {
            return None;
        }
        self.lock().lru.get(id).map(|(v, _)| v.clone())
    }

    /// Keeps `v` under `id` (replacing what was there) and evicts past the budget. A
    /// response larger than the whole budget is not kept.
    pub fn insert(&self, id: String, v: Arc<Variants>) {
        let size = v.size();
        if size > self.limit {
            return;
        }
        let mut inner = self.lock();
        if let Some((_, (_, counted))) = inner.lru.push(id, (v, size)) {
            inner.used = inner.used.saturating_sub(counted);
        }
        inner.used += size;
        self.evict(&mut inner);
    }

    /// Counts `added` bytes that a variant of `v` (held under `id`) grew by; evicts past
    /// the budget. Nothing when `v` is no longer the entry held.
    pub fn account(&self, id: &str, v: &Arc<Variants>, added: usize) {
        let mut guard = self.lock();
        let inner = &mut *guard;
        let grew = match inner.lru.peek_mut(id) {
            Some((held, counted)) if Arc::ptr_eq(held, v) => {
                *counted += added;
                true
            }
            _ => false,
        };
        if grew {
            inner.used += added;
            self.evict(inner);
        }
    }

    fn evict(&self, inner: &mut Inner) {
        while inner.used > self.limit {
            let Some((_, (_, counted))) = inner.lru.pop_lru() else {
                inner.used = 0;
                break;
            };
            inner.used = inner.used.saturating_sub(counted);
            inner.evicted += 1;
        }
    }

    /// Drops `id` (its row is gone or names other bytes).
    pub fn remove(&self, id: &str) {
        let mut inner = self.lock();
        if let Some((_, counted)) = inner.lru.pop(id) {
            inner.used = inner.used.saturating_sub(counted);
        }
    }

    /// Drops everything (after a purge through this server).
    pub fn clear(&self) {
        let mut inner = self.lock();
        inner.lru.clear();
        inner.used = 0;
    }

    pub fn stats(&self) -> HotStats {
        let inner = self.lock();
        HotStats {
            entries: inner.lru.len(),
            bytes: inner.used,
            evicted: inner.evicted,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    fn headers(accept: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(
            header::ACCEPT_ENCODING,
            HeaderValue::from_str(accept).unwrap(),
        );
        h
    }

    #[test]
    fn negotiation_by_quality() {
        use Encoding::*;
        for (accept, want) in [
            ("gzip", Some(Gzip)),
            ("br", Some(Br)),
            ("gzip, deflate, br, zstd", Some(Br)),
            ("gzip;q=1.0, br;q=0.5", Some(Gzip)),
            ("br;q=0, gzip", Some(Gzip)),
            ("gzip;q=0", None),
            ("identity", None),
            ("deflate", None),
            ("*", Some(Br)),
            ("*;q=0.5, gzip", Some(Gzip)),
            ("x-gzip", Some(Gzip)),
            ("GZIP", Some(Gzip)),
        ] {
            assert_eq!(Encoding::negotiate(&headers(accept)), want, "{accept}");
        }
        assert_eq!(Encoding::negotiate(&HeaderMap::new()), None);
    }

    #[test]
    fn compressed_variants_decompress_to_the_bytes() {
        let data: Vec<u8> = (0..50_000u32)
            .flat_map(|i| (i % 251).to_le_bytes())
            .collect();
        let gz = Encoding::Gzip.compress(&data);
        let mut back = Vec::new();
        flate2::read::GzDecoder::new(&gz[..])
            .read_to_end(&mut back)
            .unwrap();
        assert_eq!(back, data);
        assert!(gz.len() < data.len() / 4);
        let br = Encoding::Br.compress(&data);
        let mut back = Vec::new();
        brotli::Decompressor::new(&br[..], 4096)
            .read_to_end(&mut back)
            .unwrap();
        assert_eq!(back, data);
        assert!(br.len() < data.len() / 4);
    }

    #[tokio::test]
    async fn variants_are_made_once_and_tiny_bodies_stay_identity() {
        let v = Variants::new(Entry::new(vec![7u8; 10_000], 1));
        let before = v.size();
        let (a, made_a) = v.encoded(Encoding::Gzip).await;
        let (b, made_b) = v.encoded(Encoding::Gzip).await;
        assert!(made_a && !made_b);
        assert_eq!(a, b);
        assert_eq!(v.size(), before + a.unwrap().len());
        assert!(v.encoded_now(Encoding::Br).is_none(), "not made yet");
        let tiny = Variants::new(Entry::new(b"{}".to_vec(), 0));
        assert_eq!(tiny.encoded(Encoding::Br).await.0, None);
    }

    #[tokio::test]
    async fn budget_evicts_least_recently_used() {
        let entry = |n: u8| Arc::new(Variants::new(Entry::new(vec![n; 1000], 0)));
        let one = entry(1).size();
        let hot = Hot::new(3 * one);
        for n in 0..3u8 {
            hot.insert(format!("k{n}"), entry(n));
        }
        assert_eq!(hot.stats().entries, 3);
        assert!(hot.get("k0").is_some()); // k1 is now the least recently used
        hot.insert("k3".into(), entry(3));
        assert!(hot.get("k1").is_none());
        assert!(hot.get("k0").is_some() && hot.get("k2").is_some() && hot.get("k3").is_some());
        let s = hot.stats();
        assert_eq!((s.entries, s.bytes, s.evicted), (3, 3 * one, 1));
        // A variant grows its entry: the budget is passed and the oldest goes.
        let v = hot.get("k2").unwrap();
        let (_, made) = v.encoded(Encoding::Gzip).await;
        assert!(made);
        hot.account("k2", &v, v.size() - one);
        assert!(hot.stats().bytes <= 3 * one);
        assert_eq!(hot.stats().entries, 2);
        hot.remove("k2");
        assert_eq!(hot.stats().entries, 1);
        hot.clear();
        assert_eq!(
            hot.stats(),
            HotStats {
                entries: 0,
                bytes: 0,
                evicted: 2
            }
        );
        // Off: keeps nothing.
        let off = Hot::new(0);
        off.insert("k".into(), entry(1));
        assert!(off.get("k").is_none());
        // Larger than the budget: not kept.
        let small = Hot::new(10);
        small.insert("k".into(), entry(1));
        assert_eq!(small.stats().entries, 0);
    }
}
