//! The accept loop. `axum::serve` exposes neither a header-read timeout nor a connection
//! limit, so a client that sends nothing, or a byte a second, held its connection forever
//! and enough of them exhausted the file descriptors. Here hyper's HTTP/1 connection is
//! built with both: headers must arrive within `header_timeout` of the connection being
//! ready for a request (which also bounds how long a kept-alive connection sits idle), and
//! at most `max_connections` are open — past that, new ones wait in the kernel's backlog
//! until one closes, so `/healthz` is answered as soon as a slot frees.

use std::convert::Infallible;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use axum::response::Response;
use hyper::body::Incoming;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::service::TowerToHyperService;
use prometheus::{IntCounter, IntGauge};
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tower::{Service, ServiceExt};

use crate::options::ConnConfig;

/// The connection gauges of [`crate::metrics::Metrics`].
#[derive(Clone)]
pub struct ConnMetrics {
    pub open: IntGauge,
    /// Accepts that had to wait for a connection to close (the limit was reached).
    pub limited: IntCounter,
}

/// The open-file limit raised to its hard maximum (a server holds one descriptor per
/// connection), and the connection limit lowered to fit it with room for the rasters, the
/// cache and the logs. Returns the limit to use.
pub fn fit_open_files(wanted: usize) -> usize {
    /// Descriptors kept for everything that is not a client connection.
    const RESERVE: u64 = 256;
    let soft = match rlimit::increase_nofile_limit(u64::MAX) {
        Ok(soft) => soft,
        Err(e) => {
            tracing::warn!(error = %e, "the open-file limit could not be read or raised");
            return wanted;
        }
    };
    let room = soft.saturating_sub(RESERVE).max(16);
    if (wanted as u64) > room {
        tracing::warn!(
            max_connections = wanted,
            open_file_limit = soft,
            using = room,
            "max_connections does not fit the open-file limit (ulimit -n): lowered"
        );
        return room as usize;
    }
    wanted
}

/// Serves `service` on `listener` until `shutdown` resolves; then stops accepting, lets
/// every open connection finish its request in progress, and returns.
pub async fn serve<S>(
    listener: TcpListener,
    service: S,
    conn: ConnConfig,
    metrics: ConnMetrics,
    shutdown: impl Future<Output = ()>,
) where
    S: Service<Request, Response = Response, Error = Infallible> + Clone + Send + 'static,
    S::Future: Send + 'static,
{
    let slots = Arc::new(Semaphore::new(conn.max_connections));
    let graceful = GracefulShutdown::new();
    let mut builder = http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(conn.header_timeout)
        .max_header_size(conn.max_header_bytes);
    tokio::pin!(shutdown);
    loop {
        let permit = match slots.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                metrics.limited.inc();
                tokio::select! {
                    p = slots.clone().acquire_owned() => p.expect("the semaphore is never closed"),
                    () = &mut shutdown => break,
                }
            }
        };
        let stream = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // EMFILE and the like: back off instead of spinning (as axum does).
                    tracing::error!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(
            service
                .clone()
                .map_request(|req: hyper::Request<Incoming>| req.map(Body::new)),
        );
        let connection = graceful.watch(builder.serve_connection(TokioIo::new(stream), service));
        let open = metrics.open.clone();
        open.inc();
        tokio::spawn(async move {
            // Errors here are the client's (reset, a header timeout, a malformed request,
            // which hyper answers 400/431 itself): nothing for the operator.
            if let Err(e) = connection.await {
                tracing::debug!(error = %e, "connection closed with an error");
            }
            open.dec();
            drop(permit);
        });
    }
    drop(listener);
    graceful.shutdown().await;
}
