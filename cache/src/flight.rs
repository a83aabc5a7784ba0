//! Single-flight through the cache: the first request for a cold key starts one
//! computation in its own task; later requests for the key wait for that task's result
//! instead of computing again. The task runs to the end even when every waiter has gone
//! (a client that disconnected or timed out), so its result still lands in the cache.
//!
//! Written on tokio's `watch` channel because the crates that offer single-flight either
//! drop the computation with its first caller or are unmaintained.

use std::collections::HashMap;
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::watch;

use crate::{Cache, CacheKey, Damage, Entry, Read};

/// Where a response came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// Read from the cache.
    Hit,
    /// Computed for this request (and stored, unless the store failed).
    Miss,
    /// Computed once for several concurrent requests; this one waited for it.
    Joined,
}

impl Source {
    pub fn name(self) -> &'static str {
        match self {
            Source::Hit => "hit",
            Source::Miss => "miss",
            Source::Joined => "joined",
        }
    }
}

/// A cache operation that failed while serving (the response is still served).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CacheOp {
    Read,
    Write,
    /// Stored bytes that failed their digest (removed, and the tile recomputed).
    Verify,
}

impl CacheOp {
    pub fn name(self) -> &'static str {
        match self {
            CacheOp::Read => "read",
            CacheOp::Write => "write",
            CacheOp::Verify => "verify",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Fetched {
    pub entry: Entry,
    pub source: Source,
    /// Cache operations that failed on the way (logged; reported to the leader only).
    pub errors: Vec<CacheOp>,
}

/// Why a fetch gave no entry.
#[derive(Debug, Clone, PartialEq)]
pub enum FlightError<E> {
    /// The computation's own error, shared by every waiter.
    Compute(E),
    /// The computation panicked.
    Aborted,
}

#[derive(Clone)]
struct Outcome {
    entry: Entry,
    computed: bool,
    errors: Vec<CacheOp>,
}

type Slot<E> = watch::Receiver<Option<Result<Outcome, FlightError<E>>>>;

/// Single-flight computations, through a cache when there is one.
pub struct Flights<E> {
    cache: Option<Arc<Cache>>,
    inflight: Mutex<HashMap<String, Slot<E>>>,
}

/// Removes a flight from the map when its task ends, however it ends.
struct Landing<E: Send + Sync + 'static> {
    flights: Arc<Flights<E>>,
    id: String,
}

impl<E: Send + Sync + 'static> Drop for Landing<E> {
    fn drop(&mut self) {
        self.flights.map().remove(&self.id);
    }
}

impl<E> Flights<E> {
    fn map(&self) -> MutexGuard<'_, HashMap<String, Slot<E>>> {
        // The map holds no invariant a panic could break: take it back.
        self.inflight.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl<E: Clone + Send + Sync + 'static> Flights<E> {
    /// Without a cache every request computes, but concurrent ones still share.
    pub fn new(cache: Option<Arc<Cache>>) -> Self {
        Self {
            cache,
            inflight: Mutex::new(HashMap::new()),
        }
    }

    pub fn cache(&self) -> Option<&Arc<Cache>> {
        self.cache.as_ref()
    }

    /// Number of computations running now.
    pub fn in_flight(&self) -> usize {
        self.map().len()
    }

    /// The entry for `key`: from the cache, from a running computation of it, or from
    /// `compute`, whose result is then stored. A failing cache is logged and bypassed.
    pub async fn fetch<F, Fut>(
        self: &Arc<Self>,
        key: CacheKey,
        compute: F,
    ) -> Result<Fetched, FlightError<E>>
    where
        F: FnOnce() -> Fut + Send + 'static,
        Fut: Future<Output = Result<Entry, E>> + Send + 'static,
    {
        let id = key.id();
        let mut errors = Vec::new();
        if let Some(cache) = &self.cache {
            match cache.read_id(&id).await {
                Ok(Read::Found(entry)) => {
                    return Ok(Fetched {
                        entry,
                        source: Source::Hit,
                        errors,
                    });
                }
                Ok(Read::Repaired(Damage::Altered)) => errors.push(CacheOp::Verify),
                Ok(Read::Absent | Read::Repaired(Damage::Incomplete)) => {}
                Err(e) => {
                    tracing::warn!(error = %e, "cache read failed: computing instead");
                    errors.push(CacheOp::Read);
                }
            }
        }
        let (mut rx, leader) = {
            let mut map = self.map();
            match map.get(&id) {
                Some(rx) => (rx.clone(), false),
                None => {
                    let (tx, rx) = watch::channel(None);
                    map.insert(id.clone(), rx.clone());
                    let landing = Landing {
                        flights: self.clone(),
                        id: id.clone(),
                    };
                    tokio::spawn(async move {
                        let out = landing.flights.lead(key, &landing.id, compute).await;
                        drop(landing); // later requests find the cache, not this flight
                        let _ = tx.send(Some(out));
                    });
                    (rx, true)
                }
            }
        };
        let out = match rx.wait_for(Option::is_some).await {
            Ok(v) => v.clone().expect("waited for Some"),
            Err(_) => Err(FlightError::Aborted), // the task panicked before sending
        };
        let out = out?;
        if leader {
            errors.extend(out.errors);
        }
        let source = match (leader, out.computed) {
            (false, _) => Source::Joined,
            (true, true) => Source::Miss,
            (true, false) => Source::Hit,
        };
        Ok(Fetched {
            entry: out.entry,
            source,
            errors,
        })
    }

    async fn lead<F, Fut>(
        &self,
        key: CacheKey,
        id: &str,
        compute: F,
    ) -> Result<Outcome, FlightError<E>>
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<Entry, E>>,
    {
        let mut errors = Vec::new();
        if let Some(cache) = &self.cache {
            // A flight for this key may have landed between our lookup and our start.
            if let Ok(Some(entry)) = cache.get_id(id).await {
                return Ok(Outcome {
                    entry,
                    computed: false,
                    errors,
                });
            }
        }
        let entry = compute().await.map_err(FlightError::Compute)?;
        if let Some(cache) = &self.cache
            && let Err(e) = cache.put_id(&key, id, &entry).await
        {
            tracing::warn!(error = %e, "cache write failed: serving uncached");
            errors.push(CacheOp::Write);
        }
        Ok(Outcome {
            entry,
            computed: true,
            errors,
        })
    }
}
