//! Admin endpoints, behind a bearer token from the configuration: `POST /admin/purge`.
//! Without a configured token they answer 403 `admin_disabled`.

use axum::Json;
use axum::extract::State;
use axum::extract::rejection::JsonRejection;
use axum::http::{HeaderMap, StatusCode, header};
use serde::{Deserialize, Serialize};
use serde_json::json;
use sha2::{Digest, Sha256};
use treeon_cache::{Numbering, Purge, TileRange};
use treeon_tiles::dataset::DEFAULT_TILESET_ZOOM;
use treeon_tiles::tile::{MAX_ZOOM, lonlat_to_mercator};
use treeon_tiles::{Bounds, DatasetConfig, TileId};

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
    /// The tileset zooms (the leaves) of the datasets the request purges (all of them
    /// without a `dataset`), [`DEFAULT_TILESET_ZOOM`] when none of `datasets` is one.
    pub fn leaf_zooms<'a>(&self, datasets: impl IntoIterator<Item = &'a DatasetConfig>) -> Vec<u8> {
        let mut zooms: Vec<u8> = datasets
            .into_iter()
            .filter(|d| self.dataset.as_ref().is_none_or(|name| *name == d.name))
            .map(DatasetConfig::tileset_zoom)
            .collect();
        zooms.sort_unstable();
        zooms.dedup();
        if zooms.is_empty() {
            zooms.push(DEFAULT_TILESET_ZOOM);
        }
        zooms
    }

    /// The cache's purge. A bbox becomes, per zoom, the range of XYZ tiles it overlaps, and
    /// the range of the implicit tileset's geographic tiles (content and subtrees) that
    /// overlap it or the XYZ leaves purged with it (at each of `leaf_zooms`, the datasets'
    /// tileset zooms, within the zoom range): the content tiles are cut from those leaves.
    pub fn to_purge(&self, leaf_zooms: &[u8]) -> Result<Purge, String> {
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
                let range = |z, numbering, [x_min, x_max, y_min, y_max]: [u32; 4]| TileRange {
                    z,
                    x_min,
                    x_max,
                    y_min,
                    y_max,
                    numbering,
                };
                // The geographic tiles' reach: the bbox, and the leaves purged with it.
                let mut reach = Bounds::new(w, s, e, n);
                for &leaf in leaf_zooms.iter().filter(|z| (z0..=z1).contains(*z)) {
                    if let Some([xa, xb, ya, yb]) = TileId::covering(leaf, &b) {
                        for (x, y) in [(xa, ya), (xb, yb)] {
                            let t = TileId::new(leaf.into(), x.into(), y.into())
                                .map_err(|e| e.to_string())?;
                            reach = reach.union(&t.lonlat_bounds());
                        }
                    }
                }
                let mut ranges = Vec::new();
                for z in z0..=z1 {
                    if let Some(r) = TileId::covering(z, &b) {
                        ranges.push(range(z, Numbering::Xyz, r));
                    }
                    if let Some(r) = TileId::covering_deg(z, &reach) {
                        ranges.push(range(z, Numbering::Geographic, r));
                    }
                }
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
        .to_purge(&request.leaf_zooms(state.datasets.iter().map(|d| &d.config)))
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
    use treeon_tiles::Tiling;

    fn req(json: &str) -> Result<Purge, String> {
        serde_json::from_str::<PurgeRequest>(json)
            .map_err(|e| e.to_string())?
            .to_purge(&[DEFAULT_TILESET_ZOOM])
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
        // A small box inside one z18 tile, zooms 17..18: its parent and itself.
        let t = TileId::new(18, 143137, 90501).unwrap().lonlat_bounds();
        let (cx, cy) = ((t.min_x + t.max_x) / 2.0, (t.min_y + t.max_y) / 2.0);
        let small = Bounds::new(cx - 1e-5, cy - 1e-5, cx + 1e-5, cy + 1e-5);
        let json = format!(
            r#"{{"dataset": "demo", "bbox": [{}, {}, {}, {}], "min_zoom": 17, "max_zoom": 18}}"#,
            small.min_x, small.min_y, small.max_x, small.max_y
        );
        let p = req(&json).unwrap();
        let (xyz, geographic): (Vec<TileRange>, Vec<TileRange>) = p
            .tiles
            .unwrap()
            .into_iter()
            .partition(|r| r.numbering == Numbering::Xyz);
        assert_eq!(
            xyz,
            vec![
                TileRange {
                    z: 17,
                    x_min: 71568,
                    x_max: 71568,
                    y_min: 45250,
                    y_max: 45250,
                    numbering: Numbering::Xyz,
                },
                TileRange {
                    z: 18,
                    x_min: 143137,
                    x_max: 143137,
                    y_min: 90501,
                    y_max: 90501,
                    numbering: Numbering::Xyz,
                },
            ]
        );
        // The geographic tiles at both zooms that overlap the purged leaf (their content is
        // cut from it), not only the box, and none beside them.
        assert_eq!(geographic.iter().map(|r| r.z).collect::<Vec<_>>(), [17, 18]);
        // (Inset: the leaf's west and east edges are geographic tiles' edges too, which
        // the two tilings compute with different rounding.)
        let leaf = Bounds::new(
            t.min_x + 1e-9,
            t.min_y + 1e-9,
            t.max_x - 1e-9,
            t.max_y - 1e-9,
        );
        for r in &geographic {
            let overlaps = |x: u32, y: u32| {
                TileId::new(r.z.into(), x.into(), y.into())
                    .unwrap()
                    .bounds_deg(Tiling::Geographic)
                    .intersects(&leaf)
            };
            for x in r.x_min - 1..=r.x_max + 1 {
                for y in r.y_min - 1..=r.y_max + 1 {
                    let inside =
                        (r.x_min..=r.x_max).contains(&x) && (r.y_min..=r.y_max).contains(&y);
                    assert_eq!(overlaps(x, y), inside, "z{} {x} {y}", r.z);
                }
            }
        }
        // Datasets with leaves at z16 and z18: the z18 leaves (in the range) widen it as
        // before; z16 leaves alone (outside it) leave the box as it is.
        let parsed: PurgeRequest = serde_json::from_str(&json).unwrap();
        assert_eq!(
            parsed.to_purge(&[16, 18]).unwrap(),
            parsed.to_purge(&[18]).unwrap()
        );
        let narrow = parsed.to_purge(&[16]).unwrap().tiles.unwrap();
        let z18 = |r: &TileRange| [r.x_min, r.x_max, r.y_min, r.y_max];
        assert_eq!(
            (narrow[3].z, narrow[3].numbering),
            (18, Numbering::Geographic)
        );
        assert_eq!(z18(&narrow[3]), TileId::covering_deg(18, &small).unwrap());
        assert_ne!(
            z18(&narrow[3]),
            z18(&geographic[1]),
            "the z18 leaf reaches further"
        );
        // Below the leaves' zoom, the box alone: a z19 purge reaches no further.
        let deep = req(&json.replace(
            "\"min_zoom\": 17, \"max_zoom\": 18",
            "\"min_zoom\": 19, \"max_zoom\": 19",
        ))
        .unwrap();
        let g = deep.tiles.unwrap()[1];
        assert_eq!((g.z, g.numbering), (19, Numbering::Geographic));
        assert_eq!(
            [g.x_min, g.x_max, g.y_min, g.y_max],
            TileId::covering_deg(19, &small).unwrap()
        );
        assert_ne!(
            [g.x_min, g.x_max, g.y_min, g.y_max],
            TileId::covering_deg(19, &leaf).unwrap()
        );
        let all_zooms = req(r#"{"bbox": [16.5, 48.5, 16.6, 48.6]}"#).unwrap();
        assert_eq!(all_zooms.tiles.unwrap().len(), 2 * 31);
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
