//! Cached tiles answered in front of the router.
//!
//! A tile held in memory ([`crate::hot`]) is the common request under load, and most of its
//! cost was the stack around it: the router's match, eight layers (each a boxed service
//! clone, several a future of their own), the metrics' label lookups. [`Front`] answers
//! such a request directly, with the very response the router would give — the same
//! status, body, validators, caching headers, CORS headers, request id and metrics — and
//! hands every other request to the router unchanged. It takes only what it can answer
//! from memory at once: a GET on a tile route with a valid tile, format and query, a tile
//! of the dataset's zoom range held in the hot cache, a SQLite cache whose purge marker is
//! unchanged (PostgreSQL needs an index query per hit: the router does that), and, when
//! the client accepts gzip or brotli, a compressed variant made already. Everything else —
//! errors included — goes the long way, so the two paths cannot disagree on it.

use std::convert::Infallible;
use std::future::Future;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;

use axum::Router;
use axum::body::Body;
use axum::extract::{Query, Request};
use axum::http::{HeaderMap, HeaderValue, Method, header};
use axum::response::Response;
use futures_util::future::{Either, Ready, ready};
use prometheus::{Histogram, IntCounter};
use tower::{Layer, Service};

use crate::hot::Variants;
use crate::http;
use crate::request_id::{X_REQUEST_ID, client_request_id, new_request_id};
use crate::routes::trees::{
    ROUTES, not_modified_tile, revalidated, tile_encoding, tile_request, tile_response_from,
};
use crate::routes::{self};
use crate::state::SharedState;
use crate::tile::{TileFormat, TileRequest};

/// The router with the cached-tile path in front of it (what `treeon serve` serves).
#[derive(Clone)]
pub struct Front {
    /// None: off (`--fast-path false`), every request takes the router.
    fast: Option<Arc<FastTiles>>,
    router: Router,
}

impl Front {
    pub fn new(state: SharedState) -> Self {
        Self {
            fast: state
                .http
                .fast_path
                .then(|| Arc::new(FastTiles::new(state.clone()))),
            router: routes::router(state),
        }
    }
}

impl Service<Request> for Front {
    type Response = Response;
    type Error = Infallible;
    type Future = Either<Ready<Result<Response, Infallible>>, <Router as Service<Request>>::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        <Router as Service<Request>>::poll_ready(&mut self.router, cx)
    }

    fn call(&mut self, req: Request) -> Self::Future {
        match self.fast.as_ref().and_then(|f| f.answer(&req)) {
            Some(resp) => Either::Left(ready(Ok(resp))),
            None => Either::Right(self.router.call(req)),
        }
    }
}

/// Metric handles resolved once (a labelled lookup hashes its labels per call).
struct RouteCounters {
    latency: Histogram,
    ok: IntCounter,
    not_modified: IntCounter,
}

struct FastTiles {
    state: SharedState,
    routes: [RouteCounters; 2],
    /// Per format (in [`TileFormat::ALL`]'s order): cache hits by format.
    hits: Vec<IntCounter>,
    hot_hits: IntCounter,
    read_bytes: IntCounter,
    not_modified_memory: IntCounter,
    /// What the CORS layer adds to a response, for a request without and with an `Origin`
    /// (None: it depends on the origin, so such requests take the router).
    cors_plain: HeaderMap,
    cors_origin: Option<HeaderMap>,
}

impl FastTiles {
    fn new(state: SharedState) -> Self {
        let m = &state.metrics;
        let routes = ROUTES.map(|r| RouteCounters {
            latency: m.latency.with_label_values(&[r]),
            ok: m.requests.with_label_values(&[r, "200"]),
            not_modified: m.requests.with_label_values(&[r, "304"]),
        });
        let hits = TileFormat::ALL
            .iter()
            .map(|f| {
                m.cache_requests
                    .with_label_values(&[f.name(), treeon_cache::Source::Hit.name()])
            })
            .collect();
        let (cors_plain, cors_origin) = match http::cors(&state.http) {
            None => (HeaderMap::new(), Some(HeaderMap::new())),
            Some(layer) => {
                let any = state
                    .http
                    .cors_origins
                    .as_ref()
                    .is_some_and(|o| o.is_empty());
                (
                    cors_headers(&layer, None),
                    any.then(|| cors_headers(&layer, Some("https://any.example"))),
                )
            }
        };
        Self {
            routes,
            hits,
            hot_hits: m.hot_requests.with_label_values(&["hit"]),
            read_bytes: m.cache_bytes.with_label_values(&["read"]),
            not_modified_memory: m.not_modified.with_label_values(&["memory"]),
            cors_plain,
            cors_origin,
            state,
        }
    }

    /// The response to `req` when it is a tile held in memory; None: the router answers.
    fn answer(&self, req: &Request) -> Option<Response> {
        let start = Instant::now();
        if req.method() != Method::GET || http::uri_too_long(req.uri()).is_some() {
            return None;
        }
        let cors = if req.headers().contains_key(header::ORIGIN) {
            self.cors_origin.as_ref()?
        } else {
            &self.cors_plain
        };
        let (route, request) = self.tile_request(req)?;
        let v = self.held(&request)?;
        let headers = req.headers();
        let wanted = http::if_none_match(headers);
        let counters = &self.routes[route];
        let format = request.format;
        let mut resp = if let Some(tag) = revalidated(&wanted, &v.etag) {
            self.not_modified_memory.inc();
            counters.not_modified.inc();
            not_modified_tile(&self.state, format, tag)
        } else {
            // A variant not made yet is made by the router's path (on a blocking thread).
            let body = match tile_encoding(format, headers) {
                None => None,
                Some(enc) => v.encoded_now(enc)?.map(|b| (b, enc)),
            };
            self.read_bytes.inc_by(v.entry.bytes.len() as u64);
            counters.ok.inc();
            tile_response_from(&self.state, format, &v, body, treeon_cache::Source::Hit)
        };
        self.hot_hits.inc();
        if let Some(i) = TileFormat::ALL.iter().position(|f| *f == format) {
            self.hits[i].inc();
        }
        finish(&mut resp, headers, cors);
        counters.latency.observe(start.elapsed().as_secs_f64());
        Some(resp)
    }

    /// The tile route (an index into [`ROUTES`]) and the valid tile request of `req`,
    /// parsed as the router parses it; None for anything else.
    fn tile_request(&self, req: &Request) -> Option<(usize, TileRequest)> {
        let state = &self.state;
        let path = req.uri().path();
        let (route, ds, rest) = if let Some(rest) = path.strip_prefix("/trees/") {
            (0, state.datasets.first()?, rest)
        } else {
            let (name, rest) = path.strip_prefix("/datasets/")?.split_once("/trees/")?;
            (1, state.datasets.iter().find(|d| d.name() == name)?, rest)
        };
        let mut parts = rest.split('/');
        let (z, x, file) = (parts.next()?, parts.next()?, parts.next()?);
        if parts.next().is_some() {
            return None;
        }
        let query = Query::<Vec<(String, String)>>::try_from_uri(req.uri());
        let request = tile_request(ds.clone(), z, x, file, query).ok()?;
        Some((route, request))
    }

    /// The response held in memory for `request`, while a SQLite cache's purge marker says
    /// nothing was purged since (PostgreSQL checks the index row per hit: the router).
    fn held(&self, request: &TileRequest) -> Option<Arc<Variants>> {
        let state = &self.state;
        let cache = state.flights.cache()?;
        let stamp = cache.purge_stamp()?;
        let id = request.cache_key(state.model.info()).id();
        // A purge since: the router's path drops what is held and counts it stale.
        if !state.hot.known_unchanged(stamp) {
            return None;
        }
        state.hot.get(&id)
    }
}

/// What the router's layers add to a tile response: `Content-Length`, the encoding's tag,
/// the CORS headers and the request id.
fn finish(resp: &mut Response, headers: &HeaderMap, cors: &HeaderMap) {
    // As the router's response (axum sets it from the body's exact size, 0 on a 304).
    if let Some(n) = axum::body::HttpBody::size_hint(resp.body()).exact() {
        resp.headers_mut()
            .insert(header::CONTENT_LENGTH, HeaderValue::from(n));
    }
    let h = resp.headers_mut();
    http::tag_encoding(h);
    for (name, value) in cors {
        h.append(name, value.clone());
    }
    let request_id = client_request_id(headers).cloned().or_else(new_request_id);
    if let Some(id) = request_id {
        h.insert(X_REQUEST_ID.clone(), id);
    }
}

/// The headers `layer` adds to a GET's response (with `Origin: origin` when given).
fn cors_headers(layer: &tower_http::cors::CorsLayer, origin: Option<&str>) -> HeaderMap {
    let mut svc = layer.layer(tower::service_fn(|_: Request| async {
        Ok::<_, Infallible>(Response::new(Body::empty()))
    }));
    let mut req = Request::new(Body::empty());
    if let Some(o) = origin
        && let Ok(v) = HeaderValue::from_str(o)
    {
        req.headers_mut().insert(header::ORIGIN, v);
    }
    // The CORS layer answers a GET synchronously around an immediately ready service.
    let fut = svc.call(req);
    let waker = std::task::Waker::noop();
    let mut cx = Context::from_waker(waker);
    let mut fut = std::pin::pin!(fut);
    match fut.as_mut().poll(&mut cx) {
        Poll::Ready(Ok(resp)) => resp.headers().clone(),
        _ => HeaderMap::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{HttpConfig, LoadConfig};
    use tower::ServiceExt;
    use treeon_model::{GeometricStandIn, Reconstructor};

    async fn state(dir: &std::path::Path, cors_origins: Option<Vec<String>>) -> SharedState {
        let d = dir.to_owned();
        let (cfg, _) = tokio::task::spawn_blocking(move || crate::demo::ensure(&d))
            .await
            .unwrap()
            .unwrap();
        let ds = Arc::new(treeon_tiles::Dataset::open(cfg).unwrap());
        let index = format!("sqlite:{}", dir.join("index.sqlite").display());
        let store = dir.join("store");
        let cache = treeon_cache::Cache::open(&index, store.to_str().unwrap())
            .await
            .unwrap();
        let model: Arc<dyn Reconstructor> = Arc::new(GeometricStandIn::default());
        Arc::new(AppState::new(
            vec![ds],
            model,
            dir.to_owned(),
            Some(Arc::new(cache)),
            HttpConfig {
                max_age: 60,
                cors_origins,
                hot_cache_bytes: 64 << 20,
                fast_path: true,
            },
            LoadConfig::default(),
            None,
        ))
    }

    use crate::state::AppState;

    fn get(uri: &str, headers: &[(&str, &str)]) -> Request {
        let mut b = Request::builder().uri(uri);
        for (k, v) in headers {
            b = b.header(*k, *v);
        }
        b.body(Body::empty()).unwrap()
    }

    /// Status, headers (without the request id's value) and body.
    async fn parts(resp: Response) -> (u16, Vec<(String, String)>, Vec<u8>) {
        let status = resp.status().as_u16();
        let mut headers: Vec<(String, String)> = resp
            .headers()
            .iter()
            .map(|(k, v)| {
                let v = if k == X_REQUEST_ID {
                    "<id>".to_owned()
                } else {
                    v.to_str().unwrap().to_owned()
                };
                (k.as_str().to_owned(), v)
            })
            .collect();
        headers.sort();
        let body = axum::body::to_bytes(resp.into_body(), 64 << 20)
            .await
            .unwrap()
            .to_vec();
        (status, headers, body)
    }

    /// The tile of the demo's centre at z18.
    fn centre_tile(state: &SharedState) -> (u8, u32, u32) {
        let c = state.datasets[0].bounds_mercator.centre();
        let t = treeon_tiles::TileId::containing(18, c[0], c[1]).unwrap();
        (t.z, t.x, t.y)
    }

    #[tokio::test]
    async fn cached_tiles_get_the_routers_very_responses_and_the_rest_goes_to_it() {
        let tmp = tempfile::tempdir().unwrap();
        for cors in [
            Some(vec![]),
            None,
            Some(vec!["https://a.example".to_owned()]),
        ] {
            let state = state(tmp.path(), cors.clone()).await;
            let (z, x, y) = centre_tile(&state);
            let router = routes::router(state.clone());
            let front = FastTiles::new(state.clone());
            let cases: Vec<(String, Vec<(&str, &str)>)> = vec![
                (format!("/trees/{z}/{x}/{y}.las"), vec![]),
                (
                    format!("/trees/{z}/{x}/{y}.laz"),
                    vec![("accept-encoding", "gzip")],
                ),
                (
                    format!("/trees/{z}/{x}/{y}.glb"),
                    vec![("accept-encoding", "br")],
                ),
                (format!("/trees/{z}/{x}/{y}.glb?v=3"), vec![]),
                (
                    format!("/trees/{z}/{x}/{y}.json"),
                    vec![("accept-encoding", "gzip, br")],
                ),
                (format!("/trees/{z}/{x}/{y}.json?geometry=crown"), vec![]),
                (format!("/trees/{z}/{x}/{y}.las?crs=4978"), vec![]),
                (format!("/datasets/demo/trees/{z}/{x}/{y}.las"), vec![]),
                (
                    format!("/trees/{z}/{x}/{y}.las"),
                    vec![("origin", "https://a.example")],
                ),
                (
                    format!("/trees/{z}/{x}/{y}.glb"),
                    vec![("origin", "https://b.example"), ("accept-encoding", "gzip")],
                ),
            ];
            // Nothing is held before the router computed it.
            assert!(front.answer(&get(&cases[0].0, &[])).is_none());
            for (uri, headers) in &cases {
                // The router computes the tile (and makes the variant) the long way.
                let first = parts(router.clone().oneshot(get(uri, headers)).await.unwrap()).await;
                assert_eq!(first.0, 200, "{uri}");
                let origin_listed = cors.as_ref().is_some_and(|o| !o.is_empty());
                let with_origin = headers.iter().any(|(k, _)| *k == "origin");
                let fast = front.answer(&get(uri, headers));
                if origin_listed && with_origin {
                    // The CORS answer depends on the origin: the router's.
                    assert!(fast.is_none(), "{uri} {headers:?}");
                    continue;
                }
                let fast = parts(fast.unwrap_or_else(|| panic!("{uri} {headers:?} held"))).await;
                let slow = parts(router.clone().oneshot(get(uri, headers)).await.unwrap()).await;
                assert_eq!(fast.0, slow.0, "{uri} {headers:?}");
                assert_eq!(fast.1, slow.1, "{uri} {headers:?}");
                assert!(fast.2 == slow.2, "{uri} {headers:?}: bodies differ");
                // A revalidation with the tag received: the same 304 both ways.
                let tag = fast.1.iter().find(|(k, _)| k == "etag").unwrap().1.clone();
                let mut again = headers.clone();
                again.push(("if-none-match", &tag));
                let fast = parts(front.answer(&get(uri, &again)).unwrap()).await;
                let slow = parts(router.clone().oneshot(get(uri, &again)).await.unwrap()).await;
                assert_eq!(fast.0, 304, "{uri}");
                assert_eq!(fast.1, slow.1, "{uri} 304");
                assert!(fast.2.is_empty());
            }
            // A request id given is echoed.
            let uri = format!("/trees/{z}/{x}/{y}.las");
            let resp = front
                .answer(&get(&uri, &[("x-request-id", "abc")]))
                .unwrap();
            assert_eq!(resp.headers()[&X_REQUEST_ID], "abc");
            // Not for the fast path: other methods, routes, zooms, bad queries, unknown
            // datasets, variants not made yet.
            for (method, uri, headers) in [
                (Method::HEAD, uri.clone(), vec![]),
                (Method::GET, "/healthz".to_owned(), vec![]),
                (Method::GET, format!("/trees/{z}/{x}/{y}.las?crs=9"), vec![]),
                (Method::GET, format!("/trees/{z}/{x}/{y}.las/x"), vec![]),
                (Method::GET, "/trees/1/0/0.las".to_owned(), vec![]),
                (
                    Method::GET,
                    format!("/datasets/nope/trees/{z}/{x}/{y}.las"),
                    vec![],
                ),
                (
                    Method::GET,
                    format!("/trees/{z}/{x}/{y}.las"),
                    vec![("accept-encoding", "br")],
                ),
            ] {
                let mut req = get(&uri, &headers);
                *req.method_mut() = method.clone();
                assert!(front.answer(&req).is_none(), "{method} {uri} {headers:?}");
            }
            // A purge (by anyone on this SQLite cache) is seen at the next request.
            let cache = state.flights.cache().unwrap();
            cache
                .purge(&treeon_cache::Purge {
                    dataset: None,
                    tiles: None,
                })
                .await
                .unwrap();
            assert!(front.answer(&get(&uri, &[])).is_none(), "purged");
            let stale = state
                .metrics
                .hot_requests
                .with_label_values(&["stale"])
                .get();
            let resp = router.clone().oneshot(get(&uri, &[])).await.unwrap();
            assert_eq!(resp.headers()["x-treeon-cache"], "miss");
            assert_eq!(
                state
                    .metrics
                    .hot_requests
                    .with_label_values(&["stale"])
                    .get(),
                stale + 1,
                "the router's path sees the purge and counts the entry stale"
            );
            drop(router);
        }
    }

    #[tokio::test]
    async fn the_fast_path_counts_what_the_router_counts() {
        let tmp = tempfile::tempdir().unwrap();
        let state = state(tmp.path(), Some(vec![])).await;
        let (z, x, y) = centre_tile(&state);
        let uri = format!("/trees/{z}/{x}/{y}.json");
        let mut front = Front::new(state.clone());
        let send = |front: &mut Front, uri: &str| {
            let req = get(uri, &[]);
            let fut = front.call(req);
            async move { fut.await.unwrap() }
        };
        assert_eq!(send(&mut front, &uri).await.status(), 200);
        let m = &state.metrics;
        let route = ROUTES[0];
        let before = (
            m.requests.with_label_values(&[route, "200"]).get(),
            m.hot_requests.with_label_values(&["hit"]).get(),
            m.cache_requests.with_label_values(&["json", "hit"]).get(),
            m.latency.with_label_values(&[route]).get_sample_count(),
        );
        for _ in 0..3 {
            assert_eq!(send(&mut front, &uri).await.status(), 200);
        }
        let after = (
            m.requests.with_label_values(&[route, "200"]).get(),
            m.hot_requests.with_label_values(&["hit"]).get(),
            m.cache_requests.with_label_values(&["json", "hit"]).get(),
            m.latency.with_label_values(&[route]).get_sample_count(),
        );
        assert_eq!(after.0 - before.0, 3);
        assert_eq!(after.1 - before.1, 3);
        assert_eq!(after.2 - before.2, 3);
        assert_eq!(after.3 - before.3, 3);
        // Everything else still goes to the router.
        assert_eq!(send(&mut front, "/healthz").await.status(), 200);
        assert_eq!(send(&mut front, "/trees/1/5/0.las").await.status(), 400);
    }
}
