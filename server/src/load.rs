//! Load control for tile computations: at most `max_concurrent` run at once, at most
//! `max_queued` more wait for a slot, and any further one is refused at once with 503 and
//! a `Retry-After` estimated from recent computation times. Cache hits and requests that
//! join a running computation take no slot.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use axum::extract::Request;
use axum::http::StatusCode;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use prometheus::IntGauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::{ApiError, ErrorCode};
use crate::metrics::Metrics;
use crate::options::LoadConfig;

pub struct Load {
    config: LoadConfig,
    /// `max_concurrent + max_queued` permits: holding one = admitted.
    admission: Arc<Semaphore>,
    compute: Arc<Semaphore>,
    /// Exponential moving average of a computation's duration, milliseconds.
    mean_ms: Arc<AtomicU64>,
    in_flight: IntGauge,
    queued: IntGauge,
    metrics: Metrics,
}

/// A gauge held up while this lives.
struct Held(IntGauge);

impl Held {
    fn new(g: &IntGauge) -> Self {
        g.inc();
        Held(g.clone())
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        self.0.dec();
    }
}

/// Admitted, waiting for a slot.
pub struct Admitted {
    admission: OwnedSemaphorePermit,
    _queued: Held,
    compute: Arc<Semaphore>,
    in_flight: IntGauge,
    mean_ms: Arc<AtomicU64>,
}

/// A running computation's slot; released (and timed) when dropped, which is when the
/// blocking work that holds it ends.
pub struct Slot {
    _admission: OwnedSemaphorePermit,
    _compute: OwnedSemaphorePermit,
    _in_flight: Held,
    started: Instant,
    mean_ms: Arc<AtomicU64>,
}

impl Drop for Slot {
    fn drop(&mut self) {
        let ms = self.started.elapsed().as_millis() as u64;
        let _ = self
            .mean_ms
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |m| {
                Some(if m == 0 { ms } else { (m * 7 + ms) / 8 })
            });
    }
}

impl Load {
    pub fn new(config: LoadConfig, metrics: &Metrics) -> Self {
        Self {
            config,
            admission: Arc::new(Semaphore::new(config.max_concurrent + config.max_queued)),
            compute: Arc::new(Semaphore::new(config.max_concurrent)),
            mean_ms: Arc::new(AtomicU64::new(0)),
            in_flight: metrics.tiles_in_flight.clone(),
            queued: metrics.tiles_queued.clone(),
            metrics: metrics.clone(),
        }
    }

    pub fn config(&self) -> LoadConfig {
        self.config
    }

    /// Seconds until a slot is likely free: the waiting work spread over the slots, from
    /// the mean computation time; at least 1.
    pub fn retry_after(&self) -> u64 {
        let mean = self.mean_ms.load(Ordering::Relaxed) as f64 / 1000.0;
        let waiting = (self.config.max_queued + self.config.max_concurrent) as f64;
        ((mean * waiting / self.config.max_concurrent as f64).ceil() as u64).clamp(1, 600)
    }

    /// Admits a computation or refuses it (503 `overloaded` with `Retry-After`).
    pub fn admit(&self) -> Result<Admitted, ApiError> {
        let admission = self.admission.clone().try_acquire_owned().map_err(|_| {
            self.metrics
                .rejected
                .with_label_values(&["queue_full"])
                .inc();
            let after = self.retry_after();
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                ErrorCode::Overloaded,
                format!(
                    "{} tiles are being computed and {} wait; retry in {after} s",
                    self.config.max_concurrent, self.config.max_queued
                ),
            )
            .with_retry_after(after)
        })?;
        Ok(Admitted {
            admission,
            _queued: Held::new(&self.queued),
            compute: self.compute.clone(),
            in_flight: self.in_flight.clone(),
            mean_ms: self.mean_ms.clone(),
        })
    }

    /// Runs the rest of the request under the configured time limit: past it, 504
    /// `timeout`. Dropping the handler does not stop a tile computation: it runs in its
    /// own task and is cached.
    pub async fn with_timeout(&self, req: Request, next: Next) -> Response {
        let limit = self.config.timeout;
        match tokio::time::timeout(limit, next.run(req)).await {
            Ok(resp) => resp,
            Err(_) => {
                self.metrics.rejected.with_label_values(&["timeout"]).inc();
                timeout_error(limit).into_response()
            }
        }
    }
}

impl Admitted {
    /// Waits for a compute slot.
    pub async fn start(self) -> Result<Slot, ApiError> {
        let compute = self.compute.clone().acquire_owned().await.map_err(|_| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                ErrorCode::ShuttingDown,
                "the server is shutting down",
            )
        })?;
        Ok(Slot {
            _admission: self.admission,
            _compute: compute,
            _in_flight: Held::new(&self.in_flight),
            started: Instant::now(),
            mean_ms: self.mean_ms,
        })
        // `_queued` drops here: no longer waiting.
    }
}

/// The 504 answer to a request that ran past the timeout.
fn timeout_error(limit: Duration) -> ApiError {
    ApiError::new(
        StatusCode::GATEWAY_TIMEOUT,
        ErrorCode::Timeout,
        format!(
            "the request took longer than {} s; a tile still being computed is cached when done, so retry later",
            limit.as_secs_f64()
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use treeon_model::ModelInfo;

    fn metrics() -> Metrics {
        Metrics::new(&ModelInfo {
            name: "m".into(),
            version: "1".into(),
            is_network: false,
            backend: "cpu".into(),
        })
    }

    #[tokio::test]
    async fn admits_up_to_slots_plus_queue_then_refuses_with_retry_after() {
        let m = metrics();
        let load = Load::new(
            LoadConfig {
                max_concurrent: 1,
                max_queued: 1,
                timeout: Duration::from_secs(1),
            },
            &m,
        );
        let first = load.admit().unwrap().start().await.unwrap();
        let second = load.admit().unwrap();
        assert_eq!((m.tiles_in_flight.get(), m.tiles_queued.get()), (1, 1));
        let e = load.admit().err().expect("full");
        assert_eq!((e.status.as_u16(), e.code), (503, "overloaded"));
        assert!(e.retry_after.unwrap() >= 1);
        assert_eq!(m.rejected.with_label_values(&["queue_full"]).get(), 1);
        // The queued one runs when the first ends; then there is room again.
        let waiting = tokio::spawn(second.start());
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(!waiting.is_finished(), "no slot while the first runs");
        drop(first);
        let running = waiting.await.unwrap().unwrap();
        assert_eq!((m.tiles_in_flight.get(), m.tiles_queued.get()), (1, 0));
        let third = load.admit().unwrap();
        drop(running);
        drop(third);
        assert_eq!((m.tiles_in_flight.get(), m.tiles_queued.get()), (0, 0));
    }

    #[test]
    fn retry_after_follows_the_mean_computation_time() {
        let m = metrics();
        let load = Load::new(
            LoadConfig {
                max_concurrent: 2,
                max_queued: 6,
                timeout: Duration::from_secs(1),
            },
            &m,
        );
        assert_eq!(load.retry_after(), 1, "nothing measured yet");
        load.mean_ms.store(2500, Ordering::Relaxed);
        assert_eq!(load.retry_after(), 10, "8 × 2.5 s over 2 slots");
    }
}
