//! The router: every route family's routes, the fallbacks and the layers, in one place.
//!
//! Families, one module each: [`trees`] (tree tiles), [`tileset`] (3D Tiles), [`implicit`]
//! (the implicit tileset's content and subtrees), [`rasters`]
//! (the viewer's orthophoto and height tiles), [`ops`] (health, readiness, metrics,
//! datasets, OpenAPI), [`admin`] (purge) and [`viewer`] (the map page's files).

use std::time::Instant;

use axum::Router;
use axum::body::Body;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::StatusCode;
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::routing::{MethodRouter, post};
use tower_http::request_id::{PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use crate::error::{ApiError, ErrorCode};
use crate::http;
use crate::request_id::{FastRequestId, X_REQUEST_ID, drop_odd_request_id};
use crate::state::SharedState;

pub mod admin;
mod compute;
mod extract;
mod implicit;
mod ops;
mod rasters;
mod represent;
mod tileset;
pub(crate) mod trees;
mod viewer;

pub use rasters::{RasterTile, encode_raster_tile};
pub use trees::parse_tile;

/// Every route with its handler (the OpenAPI document is checked against this list).
pub fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    let admin = (
        "/admin/purge",
        post(admin::purge).layer(DefaultBodyLimit::max(admin::MAX_BODY_BYTES)),
    );
    [
        trees::routes(),
        tileset::routes(),
        ops::routes(),
        vec![admin],
    ]
    .into_iter()
    .chain([viewer::routes(), rasters::routes(), implicit::routes()])
    .flatten()
    .collect()
}

/// Builds the router with every route, the metrics middleware, request ids and tracing.
pub fn router(state: SharedState) -> Router {
    let request_id = |req: &Request<Body>| {
        let id = req
            .headers()
            .get(&X_REQUEST_ID)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("-")
            .to_owned();
        tracing::info_span!("request", method = %req.method(), uri = %req.uri(), request_id = %id)
    };
    // Inner to outer: 304s, compression, tags of compressed bodies, then one layer for
    // metrics, URI limits and the timeout (so 304s, 414s and 504s are counted), CORS,
    // request ids, tracing. (Each layer costs a boxed service clone per request.)
    let mut app = routes()
        .into_iter()
        .fold(Router::new(), |r, (path, handler)| r.route(path, handler))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn(http::conditional))
        .layer(http::compression())
        .layer(middleware::from_fn(http::tag_encoded))
        .layer(middleware::from_fn_with_state(state.clone(), track));
    if let Some(cors) = http::cors(&state.http) {
        app = app.layer(cors);
    }
    app.layer(PropagateRequestIdLayer::new(X_REQUEST_ID.clone()))
        .layer(TraceLayer::new_for_http().make_span_with(request_id))
        .layer(SetRequestIdLayer::new(X_REQUEST_ID.clone(), FastRequestId))
        .layer(middleware::map_request(drop_odd_request_id))
        .with_state(state)
}

/// Counts and times every request by its route template (bounded label values), refuses
/// request targets that are too long (414) and bounds the rest by the timeout (504).
async fn track(State(state): State<SharedState>, req: Request, next: Next) -> Response {
    // MatchedPath holds an Arc<str>: cloning it allocates nothing.
    let matched = req.extensions().get::<MatchedPath>().cloned();
    let route = matched.as_ref().map_or("unmatched", MatchedPath::as_str);
    let start = Instant::now();
    let resp = match http::uri_too_long(req.uri()) {
        Some(refused) => refused,
        None => state.load.with_timeout(req, next).await,
    };
    let m = &state.metrics;
    m.latency
        .with_label_values(&[route])
        .observe(start.elapsed().as_secs_f64());
    m.requests
        .with_label_values(&[route, resp.status().as_str()])
        .inc();
    resp
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        ErrorCode::MethodNotAllowed,
        format!(
            "{} is not allowed on {}; use {}",
            req.method(),
            req.uri().path(),
            if req.uri().path().starts_with("/admin/") {
                "POST"
            } else {
                "GET"
            }
        ),
    )
}

async fn not_found(req: Request) -> ApiError {
    ApiError::not_found(
        ErrorCode::NotFound,
        format!("no route for {} {}", req.method(), req.uri().path()),
    )
}
