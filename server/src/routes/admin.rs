//! Admin endpoints, behind a bearer token from the configuration: `POST /admin/purge`.
//! Without a configured token they answer 403 `admin_disabled`.

use axum::Json;
use axum::extract::State;
use axum::extract::rejection::JsonRejection;
use axum::http::{HeaderMap, StatusCode, header};
use serde::{Deserialize, Serialize};
use serde_json::json;
use sha2::{Digest, Sha256};
use treeon_cache::{Purge, TileRange};
use treeon_tiles::tile::{MAX_ZOOM, lonlat_to_mercator};
use treeon_tiles::{Bounds, TileId};

use crate::error::{ApiError, ErrorCode, chain};
use crate::state::SharedState;

/// The largest admin request body accepted (a purge request is under 200 bytes).
pub const MAX_BODY_BYTES: usize = 16 * 1024;

/// What to purge, as JSON: `{"all": true}`, or any of `dataset`, `bbox` (WGS84 west,
/// south, east, north) and `min_zoom`/`max_zoom` (default 0 and 30, with a bbox only).
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PurgeRequest {
    #[serde(default)]
    pub all: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dataset: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bbox: Option<[f64; 4]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_zoom: Option<u8>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_zoom: Option<u8>,
}

impl PurgeRequest {
    /// The cache's purge: a bbox becomes, per zoom, the range of tiles it overlaps.
    pub fn to_purge(&self) -> Result<Purge, String> {
        let selective = self.dataset.is_some() || self.bbox.is_some();
        if self.all == selective {
            return Err(if self.all {
                "all: true purges everything; give it alone".into()
            } else {
                "say what to purge: all: true, a dataset, a bbox, or a dataset and a bbox".into()
            });
        }
        if self.bbox.is_none() && (self.min_zoom.is_some() || self.max_zoom.is_some()) {
            return Err("min_zoom and max_zoom go with a bbox".into());
        }
        let (z0, z1) = (
            self.min_zoom.unwrap_or(0),
            self.max_zoom.unwrap_or(MAX_ZOOM),
        );
        if z0 > z1 || z1 > MAX_ZOOM {
            return Err(format!(
                "zoom range {z0}..{z1}: need min_zoom <= max_zoom <= {MAX_ZOOM}"
            ));
        }
        let tiles = match self.bbox {
            None => None,
            Some([w, s, e, n]) => {
                let ok = [w, s, e, n].iter().all(|v| v.is_finite())
                    && (-180.0..=180.0).contains(&w)
                    && (-180.0..=180.0).contains(&e)
                    && (-90.0..=90.0).contains(&s)
                    && (-90.0..=90.0).contains(&n)
                    && w <= e
                    && s <= n;
                if !ok {
                    return Err(format!(
                        "bbox {:?}: need [west, south, east, north] in WGS84 degrees, west <= east, south <= north",
                        [w, s, e, n]
                    ));
                }
                let (x0, y0) = lonlat_to_mercator(w, s);
                let (x1, y1) = lonlat_to_mercator(e, n);
                let b = Bounds::new(x0, y0, x1, y1);
                let ranges = (z0..=z1)
                    .filter_map(|z| {
                        TileId::covering(z, &b).map(|[x_min, x_max, y_min, y_max]| TileRange {
                            z,
                            x_min,
                            x_max,
                            y_min,
                            y_max,
                        })
                    })
                    .collect();
                Some(ranges)
            }
        };
        Ok(Purge {
            dataset: self.dataset.clone(),
            tiles,
        })
    }
}

/// Compares digests of the two tokens (equal lengths whatever was sent) in constant time,
/// so the comparison's time says nothing about how much of the token was right.
fn token_matches(given: &str, expected: &str) -> bool {
    use subtle::ConstantTimeEq;
    let (given, expected) = (
        Sha256::digest(given.as_bytes()),
        Sha256::digest(expected.as_bytes()),
    );
    given.as_slice().ct_eq(expected.as_slice()).into()
}

/// The credentials of an `Authorization: Bearer TOKEN` header; the scheme's name is
/// case-insensitive (RFC 9110 §11.1), the spaces after it any number.
fn bearer(value: &str) -> Option<&str> {
    let (scheme, token) = value.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim())
        .filter(|t| !t.is_empty())
}

/// 403 without a configured token; 401 (with `WWW-Authenticate`) for a missing or wrong one.
pub fn authorize(state: &SharedState, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(expected) = state.admin_token.as_deref() else {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            ErrorCode::AdminDisabled,
            "no admin token is configured (admin_token / TREEON_ADMIN_TOKEN): admin endpoints are off",
        ));
    };
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(bearer);
    match given {
        Some(t) if token_matches(t, expected) => Ok(()),
        _ => Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            ErrorCode::Unauthorized,
            "send the admin token as Authorization: Bearer TOKEN",
        )
        .with_challenge("Bearer realm=\"treeon admin\"")),
    }
}

/// The purge request of a JSON body (413 past [`MAX_BODY_BYTES`]).
fn purge_request(
    body: Result<Json<PurgeRequest>, JsonRejection>,
) -> Result<PurgeRequest, ApiError> {
    match body {
        Ok(Json(r)) => Ok(r),
        Err(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            ErrorCode::BodyTooLarge,
            format!("admin request bodies are at most {MAX_BODY_BYTES} bytes"),
        )),
        Err(e) => Err(ApiError::bad_request(
            ErrorCode::InvalidPurge,
            e.body_text(),
        )),
    }
}

/// `POST /admin/purge`: removes the selected cache entries; answers `{"purged": N}`.
pub async fn purge(
    State(state): State<SharedState>,
    headers: HeaderMap,
    body: Result<Json<PurgeRequest>, JsonRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    authorize(&state, &headers)?;
    let request = purge_request(body)?;
    let purge = request
        .to_purge()
        .map_err(|m| ApiError::bad_request(ErrorCode::InvalidPurge, m))?;
    let cache = state.flights.cache().ok_or_else(|| {
        ApiError::new(
            StatusCode::CONFLICT,
            ErrorCode::NoCache,
            "the cache is off (cache_index = off): nothing to purge",
        )
    })?;
    let purged = cache.purge(&purge).await;
    // Hot entries of purged rows would be dropped at their next hit (each hit checks the
    // index); dropping them all now frees their memory at once.
    state.hot.clear();
    let n = purged.map_err(|e| {
        state
            .metrics
            .cache_errors
            .with_label_values(&["purge"])
            .inc();
        let e = chain(&e);
        tracing::error!(error = %e, "purge failed");
        ApiError::internal(ErrorCode::PurgeFailed, e)
    })?;
    state
        .metrics
        .cache_purged
        .with_label_values(&["http"])
        .inc_by(n);
    tracing::info!(purged = n, ?request, "cache purged");
    Ok(Json(json!({ "purged": n })))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(json: &str) -> Result<Purge, String> {
        serde_json::from_str::<PurgeRequest>(json)
            .map_err(|e| e.to_string())?
            .to_purge()
    }

    #[test]
    fn purge_requests() {
        assert_eq!(req(r#"{"all": true}"#).unwrap(), Purge::default());
        assert_eq!(
            req(r#"{"dataset": "demo"}"#).unwrap(),
            Purge {
                dataset: Some("demo".into()),
                tiles: None
            }
        );
        // One z18 tile's own box, zooms 17..18: its parent and itself.
        let t = TileId::new(18, 143137, 90501).unwrap().lonlat_bounds();
        let inset = 1e-7;
        let json = format!(
            r#"{{"dataset": "demo", "bbox": [{}, {}, {}, {}], "min_zoom": 17, "max_zoom": 18}}"#,
            t.min_x + inset,
            t.min_y + inset,
            t.max_x - inset,
            t.max_y - inset
        );
        let p = req(&json).unwrap();
        assert_eq!(
            p.tiles.unwrap(),
            vec![
                TileRange {
                    z: 17,
                    x_min: 71568,
                    x_max: 71568,
                    y_min: 45250,
                    y_max: 45250
                },
                TileRange {
                    z: 18,
                    x_min: 143137,
                    x_max: 143137,
                    y_min: 90501,
                    y_max: 90501
                },
            ]
        );
        let all_zooms = req(r#"{"bbox": [16.5, 48.5, 16.6, 48.6]}"#).unwrap();
        assert_eq!(all_zooms.tiles.unwrap().len(), 31);
        for bad in [
            r#"{}"#,
            r#"{"all": false}"#,
            r#"{"all": true, "dataset": "demo"}"#,
            r#"{"dataset": "demo", "min_zoom": 3}"#,
            r#"{"bbox": [16.6, 48.5, 16.5, 48.6]}"#,
            r#"{"bbox": [16.5, 48.5, 16.6, 98.0]}"#,
            r#"{"bbox": [16.5, 48.5, 16.6, 48.6], "min_zoom": 19, "max_zoom": 18}"#,
            r#"{"bbox": [16.5, 48.5, 16.6, 48.6], "max_zoom": 31}"#,
            r#"{"bbox": [16.5, 48.5, 16.6]}"#,
            r#"{"everything": true}"#,
        ] {
            assert!(req(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn tokens_compare_whole() {
        assert!(token_matches("0123456789abcdef", "0123456789abcdef"));
        assert!(!token_matches("0123456789abcde", "0123456789abcdef"));
        assert!(!token_matches("", "0123456789abcdef"));
        for header in ["Bearer t0k", "bearer t0k", "BEARER  t0k ", "BeArEr t0k"] {
            assert_eq!(bearer(header), Some("t0k"), "{header:?}");
        }
        for header in ["Basic t0k", "Bearer", "Bearer ", "Bearert0k", "t0k"] {
            assert_eq!(bearer(header), None, "{header:?}");
        }
    }
}
