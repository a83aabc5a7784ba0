//! What operators and clients ask of the service itself: `/healthz`, `/readyz`,
//! `/metrics`, `/datasets` and `/openapi.json`.

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, get};
use serde_json::{Value, json};
use treeon_tiles::Dataset;

use crate::error::{ErrorCode, chain};
use crate::state::{AppState, SharedState};
use crate::tile::TileFormat;

pub(crate) fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    vec![
        ("/datasets", get(datasets)),
        ("/healthz", get(healthz)),
        ("/readyz", get(readyz)),
        ("/metrics", get(metrics)),
        ("/openapi.json", get(openapi)),
    ]
}

async fn openapi() -> Json<Value> {
    Json(crate::openapi::document())
}

async fn datasets(State(state): State<SharedState>) -> Json<Value> {
    let list: Vec<_> = state.datasets.iter().map(|d| describe(&state, d)).collect();
    Json(json!({ "datasets": list }))
}

/// One dataset as `/datasets` lists it: its CRS, bounds, zooms, versions and URLs.
fn describe(state: &AppState, d: &Dataset) -> Value {
    let info = state.model.info();
    let b = d.bounds_lonlat;
    json!({
        "name": d.name(),
        "crs": {
            "epsg": d.epsg,
            "name": d.crs_name,
            "wkt": d.wkt,
        },
        "bounds": [b.min_x, b.min_y, b.max_x, b.max_y],
        "bounds_crs": [d.bounds.min_x, d.bounds.min_y, d.bounds.max_x, d.bounds.max_y],
        "min_zoom": d.config.min_zoom,
        "max_zoom": d.config.max_zoom,
        "trees": d.config.trees,
        "model_version": info.key(),
        "model_is_network": info.is_network,
        "data_version": d.data_version,
        "tiles": format!("/datasets/{}/trees/{{z}}/{{x}}/{{y}}.las", d.name()),
        "formats": TileFormat::ALL.map(TileFormat::name),
        "tileset": format!("/datasets/{}/tileset.json", d.name()),
        "tileset_zoom": d.tileset_zoom(),
        "ortho": format!("/datasets/{}/ortho/{{z}}/{{x}}/{{y}}.png", d.name()),
        "heights": format!("/datasets/{}/heights/{{z}}/{{x}}/{{y}}.f32", d.name()),
        "height_surfaces": treeon_tiles::warp::surfaces(d).iter().map(|s| s.name()).collect::<Vec<_>>(),
        "ortho_native_zoom": treeon_tiles::warp::ortho_native_zoom(d),
        "heights_native_zoom": treeon_tiles::warp::heights_native_zoom(d),
    })
}

async fn healthz() -> Json<Value> {
    Json(json!({ "status": "ok" }))
}

/// One readiness check: what, of which target, and why it failed.
type Check = (&'static str, String, Result<(), String>);

/// The readiness checks (blocking): every dataset's rasters read, the model is loaded and
/// the data dir is writable.
fn checks(state: &AppState) -> Vec<Check> {
    let mut checks = Vec::new();
    for d in &state.datasets {
        let r = d.check_readable().map_err(|e| chain(&e));
        checks.push(("rasters", d.name().to_owned(), r));
    }
    let info = state.model.info();
    checks.push((
        "model",
        format!("{}/{} on {}", info.name, info.version, info.backend),
        Ok(()),
    ));
    static PROBE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = PROBE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let probe = state
        .data_dir
        .join(format!(".readyz-probe-{}-{n}", std::process::id()));
    let w = std::fs::write(&probe, b"ok")
        .and_then(|_| std::fs::remove_file(&probe))
        .map_err(|e| format!("{}: {e}", state.data_dir.display()));
    checks.push(("data_dir_writable", state.data_dir.display().to_string(), w));
    checks
}

/// Ready when every check passes; degraded (still 200) when the cache is off for damage.
async fn readyz(State(state): State<SharedState>) -> Response {
    let st = state.clone();
    let checks = tokio::task::spawn_blocking(move || checks(&st))
        .await
        .unwrap_or_else(|e| vec![("readiness", "probe".into(), Err(e.to_string()))]);
    let failed: Vec<String> = checks
        .iter()
        .filter_map(|(k, what, r)| r.as_ref().err().map(|e| format!("{k} {what}: {e}")))
        .collect();
    let mut body: Vec<_> = checks
        .iter()
        .map(|(k, what, r)| json!({"check": k, "target": what, "ok": r.is_ok(), "error": r.as_ref().err()}))
        .collect();
    let model = state.model.info();
    let model_json = json!({"name": model.name, "version": model.version, "backend": model.backend, "is_network": model.is_network});
    if !failed.is_empty() {
        state.metrics.errors.with_label_values(&["not_ready"]).inc();
        let error = ErrorCode::NotReady.as_str();
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"error": error, "message": failed.join("; "), "model": model_json, "checks": body})),
        )
            .into_response();
    }
    // A damaged cache index turned the cache off: tiles are still served (computed), so
    // the instance stays ready, but says so.
    let status = match &state.cache_damage {
        None => "ready",
        Some(damage) => {
            body.push(json!({"check": "cache_index", "target": "the tile cache", "ok": false, "error": damage}));
            "degraded"
        }
    };
    (
        StatusCode::OK,
        Json(json!({"status": status, "model": model_json, "checks": body})),
    )
        .into_response()
}

async fn metrics(State(state): State<SharedState>) -> Response {
    state.metrics.observe_hot(state.hot.stats());
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.metrics.render(),
    )
        .into_response()
}
