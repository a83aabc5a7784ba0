//! The accept loop. `axum::serve` exposes neither a header-read timeout nor a connection
//! limit, so a client that sends nothing, or a byte a second, held its connection forever
//! and enough of them exhausted the file descriptors. Here hyper's HTTP/1 connection is
//! built with both: headers must arrive within `header_timeout` of the connection being
//! ready for a request (which also bounds how long a kept-alive connection sits idle), and
//! at most `max_connections` are open — past that, new ones wait in the kernel's backlog
//! until one closes, so `/healthz` is answered as soon as a slot frees. Requests hyper
//! cannot parse it answers itself, with an empty body; [`JsonParseErrors`] gives those the
//! JSON error body every other answer has.

use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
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
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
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
        let io = TokioIo::new(JsonParseErrors::new(stream));
        let connection = graceful.watch(builder.serve_connection(io, service));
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

/// A connection whose writes pass through unchanged, except hyper's own answers to requests
/// it could not parse — 400 (a malformed request line or header), 414 (a target over its
/// buffer), 431 (headers over `max_header_bytes`) — which hyper writes before any service
/// runs, with no body and no hook to give them one. Those heads have one fixed shape
/// (`connection: close`, `content-length: 0`, which no response of treeon's has with these
/// statuses: they all carry a JSON body), and are rewritten into the same head with the
/// JSON error body of every other answer.
pub struct JsonParseErrors<T> {
    io: T,
    /// A rewritten answer being written: its bytes, how many are out, and how many of
    /// hyper's bytes it stands for (reported once all of it is out).
    pending: Option<(Vec<u8>, usize, usize)>,
}

impl<T> JsonParseErrors<T> {
    pub fn new(io: T) -> Self {
        Self { io, pending: None }
    }
}

/// The head hyper writes for a parse error ends its first lines with this.
const CANNED: &[u8] = b"\r\nconnection: close\r\ncontent-length: 0\r\n";

/// `buf` rewritten with a JSON body when it is hyper's own parse-error answer.
fn with_json_body(buf: &[u8]) -> Option<Vec<u8>> {
    let (code, message) = if buf.starts_with(b"HTTP/1.1 400 ") {
        ("bad_request", "the request is not valid HTTP/1.1")
    } else if buf.starts_with(b"HTTP/1.1 414 ") {
        ("uri_too_long", "the request target is too long")
    } else if buf.starts_with(b"HTTP/1.1 431 ") {
        (
            "headers_too_large",
            "the request line and headers are over the server's limit",
        )
    } else {
        return None;
    };
    let end = buf.windows(4).position(|w| w == b"\r\n\r\n")? + 4;
    let at = buf[..end].windows(CANNED.len()).position(|w| w == CANNED)?;
    let body = serde_json::json!({ "error": code, "message": message }).to_string();
    let mut out = Vec::with_capacity(buf.len() + body.len() + 64);
    out.extend_from_slice(&buf[..at]);
    out.extend_from_slice(
        format!(
            "\r\nconnection: close\r\ncontent-type: application/json\r\ncontent-length: {}\r\n",
            body.len()
        )
        .as_bytes(),
    );
    out.extend_from_slice(&buf[at + CANNED.len()..end]);
    out.extend_from_slice(body.as_bytes());
    out.extend_from_slice(&buf[end..]);
    Some(out)
}

impl<T: AsyncRead + Unpin> AsyncRead for JsonParseErrors<T> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_read(cx, buf)
    }
}

impl<T: AsyncWrite + Unpin> JsonParseErrors<T> {
    /// Writes out the rewritten answer; ready with the count of hyper's bytes it replaced.
    fn poll_pending(&mut self, cx: &mut Context<'_>) -> Poll<io::Result<usize>> {
        let Some((bytes, written, consumed)) = self.pending.as_mut() else {
            return Poll::Ready(Ok(0));
        };
        while *written < bytes.len() {
            match Pin::new(&mut self.io).poll_write(cx, &bytes[*written..]) {
                Poll::Ready(Ok(0)) => return Poll::Ready(Err(io::ErrorKind::WriteZero.into())),
                Poll::Ready(Ok(n)) => *written += n,
                Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
                Poll::Pending => return Poll::Pending,
            }
        }
        let consumed = *consumed;
        self.pending = None;
        Poll::Ready(Ok(consumed))
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for JsonParseErrors<T> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if this.pending.is_none() {
            match with_json_body(buf) {
                Some(bytes) => this.pending = Some((bytes, 0, buf.len())),
                None => return Pin::new(&mut this.io).poll_write(cx, buf),
            }
        }
        this.poll_pending(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let first = bufs.iter().find(|b| !b.is_empty()).map(|b| &**b);
        if this.pending.is_none() {
            match first.and_then(with_json_body) {
                Some(bytes) => {
                    let n = first.map_or(0, <[u8]>::len);
                    this.pending = Some((bytes, 0, n));
                }
                None => return Pin::new(&mut this.io).poll_write_vectored(cx, bufs),
            }
        }
        this.poll_pending(cx)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().io).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// hyper's canned answers get a JSON body and its length; every other write — treeon's
    /// own 400s included — passes unchanged.
    #[test]
    fn parse_errors_get_a_json_body() {
        let canned = b"HTTP/1.1 431 Request Header Fields Too Large\r\nconnection: close\r\ncontent-length: 0\r\ndate: Thu, 17 Dec 2026 18:30:25 GMT\r\n\r\n";
        let out = String::from_utf8(with_json_body(canned).unwrap()).unwrap();
        let (head, body) = out.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"));
        assert!(head.contains("\r\ncontent-type: application/json\r\n"));
        assert!(head.ends_with("\r\ndate: Thu, 17 Dec 2026 18:30:25 GMT"));
        assert!(head.contains(&format!("\r\ncontent-length: {}\r\n", body.len())));
        let v: serde_json::Value = serde_json::from_str(body).unwrap();
        assert_eq!(v["error"], "headers_too_large");
        let ours = b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/json\r\ncontent-length: 52\r\n\r\n";
        assert!(with_json_body(ours).is_none());
        assert!(
            with_json_body(b"HTTP/1.1 200 OK\r\nconnection: close\r\ncontent-length: 0\r\n\r\n")
                .is_none()
        );
        assert!(with_json_body(b"\x00\x01 tile bytes").is_none());
    }

    /// Through the wrapper, in one write or many (a socket that takes a few bytes at a time),
    /// hyper is told its whole buffer went out, and the peer gets the JSON answer.
    #[tokio::test]
    async fn the_rewritten_answer_is_written_whole() {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let (client, server) = tokio::io::duplex(7);
        let mut wrapped = JsonParseErrors::new(server);
        let canned = b"HTTP/1.1 400 Bad Request\r\nconnection: close\r\ncontent-length: 0\r\ndate: x\r\n\r\n";
        let reader = tokio::spawn(async move {
            let mut client = client;
            let mut got = Vec::new();
            client.read_to_end(&mut got).await.unwrap();
            got
        });
        let n = wrapped.write(canned).await.unwrap();
        assert_eq!(n, canned.len());
        wrapped.write_all(b"next").await.unwrap();
        wrapped.shutdown().await.unwrap();
        drop(wrapped);
        let got = String::from_utf8(reader.await.unwrap()).unwrap();
        assert!(got.contains("\"error\":\"bad_request\""), "{got}");
        assert!(got.ends_with("}next"), "{got}");
    }
}
