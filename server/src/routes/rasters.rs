//! `GET /ortho/{z}/{x}/{y}.{png|jpg}` and `GET /heights/{z}/{x}/{y}.f32?surface=dsm|dtm`
//! (and their `/datasets/{name}/…` forms): the rasters the map viewer draws on.
//!
//! - ortho: the orthophoto reprojected into the XYZ tile through GDAL ([`treeon_tiles::warp`]);
//! - heights: a 65 × 65 heightmap of the DSM or the DTM over the tile, little-endian
//!   float32, NaN where there is no data: the viewer's terrain (the DSM for the 2.5D view,
//!   the DTM under the 3D trees).
//!
//! They go through the tile cache and its single flight like the tree tiles (format `png`,
//! `jpg` or `f32`, no model version: they reconstruct nothing), and a cold one takes a
//! compute slot of the load control.

use std::sync::Arc;

use axum::extract::State;
use axum::response::Response;
use axum::routing::{MethodRouter, get};
use treeon_cache::{CacheKey, Entry};
use treeon_tiles::warp::{self, ImageFormat, Surface};
use treeon_tiles::{Dataset, TileId, TilesError};

use super::compute::{fetch, run_admitted};
use super::extract::{QueryPairs, TileTarget, check_zoom, pairs, tile_parts};
use super::represent::fetched_response;
use crate::error::{ApiError, ErrorCode, chain};
use crate::state::SharedState;

pub(crate) fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    vec![
        ("/ortho/{z}/{x}/{file}", get(ortho)),
        ("/datasets/{name}/ortho/{z}/{x}/{file}", get(ortho)),
        ("/heights/{z}/{x}/{file}", get(heights)),
        ("/datasets/{name}/heights/{z}/{x}/{file}", get(heights)),
    ]
}

/// What a raster tile request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RasterTile {
    Ortho(ImageFormat),
    Heights(Surface),
}

impl RasterTile {
    /// The cache key's format.
    fn format(self) -> &'static str {
        match self {
            RasterTile::Ortho(f) => f.extension(),
            RasterTile::Heights(_) => "f32",
        }
    }

    fn content_type(self) -> &'static str {
        match self {
            RasterTile::Ortho(f) => f.content_type(),
            RasterTile::Heights(_) => "application/octet-stream",
        }
    }

    /// The cache key's variant.
    fn variant(self) -> String {
        match self {
            RasterTile::Ortho(_) => String::new(),
            RasterTile::Heights(s) => format!("surface={}", s.name()),
        }
    }
}

/// Which route family a request came in on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Family {
    Ortho,
    Heights,
}

/// Parses `z`, `x`, `y.ext` and the query of an ortho or heights tile.
fn parse_raster_tile(
    family: Family,
    z: &str,
    x: &str,
    file: &str,
    pairs: &[(String, String)],
) -> Result<(TileId, RasterTile), ApiError> {
    let formats = match family {
        Family::Ortho => "png, jpg",
        Family::Heights => "f32",
    };
    let ((z, x, y), ext) = tile_parts(z, x, file, formats)?;
    let unknown = || {
        ApiError::bad_request(
            ErrorCode::UnknownFormat,
            format!("unknown format {ext:?}; supported: {formats}"),
        )
    };
    let bad = |m: String| ApiError::bad_request(ErrorCode::InvalidQuery, m);
    let mut seen = Vec::new();
    let mut surface = Surface::default();
    for (k, v) in pairs {
        if seen.contains(&k.as_str()) {
            return Err(bad(format!("query parameter {k:?} given twice")));
        }
        seen.push(k);
        match (family, k.as_str()) {
            (Family::Heights, "surface") => {
                surface = Surface::parse(v)
                    .ok_or_else(|| bad(format!("surface must be dsm or dtm, got {v:?}")))?;
            }
            (Family::Heights, _) => {
                return Err(bad(format!(
                    "unknown query parameter {k:?}; known: surface"
                )));
            }
            (Family::Ortho, _) => {
                return Err(bad(format!(
                    "unknown query parameter {k:?}; orthophoto tiles take none"
                )));
            }
        }
    }
    let raster = match family {
        Family::Ortho => RasterTile::Ortho(
            // One URL per tile: `jpg`, not `jpeg`.
            ImageFormat::parse(ext)
                .filter(|f| f.extension() == ext)
                .ok_or_else(unknown)?,
        ),
        Family::Heights if ext == "f32" => RasterTile::Heights(surface),
        Family::Heights => return Err(unknown()),
    };
    let tile = TileId::new(z, x, y)
        .map_err(|e| ApiError::bad_request(ErrorCode::InvalidTile, e.to_string()))?;
    Ok((tile, raster))
}

async fn ortho(
    State(state): State<SharedState>,
    target: TileTarget,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let TileTarget { ds, z, x, file } = target;
    raster_tile(state, ds, Family::Ortho, &z, &x, &file, query).await
}

async fn heights(
    State(state): State<SharedState>,
    target: TileTarget,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let TileTarget { ds, z, x, file } = target;
    raster_tile(state, ds, Family::Heights, &z, &x, &file, query).await
}

/// Computes one raster tile (blocking): its bytes, or `None` outside the data.
pub fn encode_raster_tile(
    ds: &Dataset,
    tile: TileId,
    raster: RasterTile,
) -> Result<Option<Vec<u8>>, TilesError> {
    match raster {
        RasterTile::Ortho(f) => warp::ortho_tile(ds, tile, f),
        RasterTile::Heights(s) => {
            Ok(warp::height_tile(ds, tile, s)?.map(|h| warp::heights_to_bytes(&h)))
        }
    }
}

async fn raster_tile(
    state: SharedState,
    ds: Arc<Dataset>,
    family: Family,
    z: &str,
    x: &str,
    file: &str,
    query: QueryPairs,
) -> Result<Response, ApiError> {
    let (tile, raster) = parse_raster_tile(family, z, x, file, &pairs(query)?)?;
    check_zoom(&ds, tile.z)?;
    let key = CacheKey {
        dataset: ds.name().to_owned(),
        data_version: ds.data_version.clone(),
        // The rasters alone: a new model keeps these tiles.
        model_version: String::new(),
        z: tile.z,
        x: tile.x,
        y: tile.y,
        format: raster.format().to_owned(),
        variant: raster.variant(),
    };
    let st = state.clone();
    let fetched = fetch(&state, key, raster.format(), move || {
        compute(st, ds, tile, raster)
    })
    .await?;
    Ok(fetched_response(&state, raster.content_type(), &fetched))
}

/// A cold raster tile: a compute slot, then GDAL on a blocking thread.
async fn compute(
    state: SharedState,
    ds: Arc<Dataset>,
    tile: TileId,
    raster: RasterTile,
) -> Result<Entry, ApiError> {
    let dataset = ds.clone();
    let result = run_admitted(&state, tile, move || {
        encode_raster_tile(&dataset, tile, raster).map(|b| b.map(|b| Entry::new(b, 0)))
    })
    .await?;
    let (what, failed) = match raster {
        RasterTile::Ortho(_) => ("orthophoto", ErrorCode::OrthoFailed),
        RasterTile::Heights(s) => (s.name(), ErrorCode::HeightsFailed),
    };
    let entry = result
        .inspect_err(|e| {
            if !matches!(
                e,
                TilesError::TileTooLarge { .. } | TilesError::Unavailable { .. }
            ) {
                state.metrics.errors.with_label_values(&["tile"]).inc();
                tracing::error!(error = %chain(e), %tile, dataset = ds.name(), "raster tile failed");
            }
        })
        .map_err(|e| ApiError::from(e).failed(failed, format!("tile {tile}")))?
        .ok_or_else(|| {
            ApiError::not_found(
                ErrorCode::OutsideData,
                format!(
                    "tile {tile} does not overlap the {what} nor the bounds of dataset {:?}",
                    ds.name()
                ),
            )
        })?;
    state
        .metrics
        .tiles
        .with_label_values(&[ds.name(), raster.format()])
        .inc();
    Ok(entry)
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::StatusCode;

    fn q(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn raster_tile_paths() {
        let ok = |f, file: &str, pairs: &[(&str, &str)]| {
            parse_raster_tile(f, "18", "143137", file, &q(pairs)).unwrap()
        };
        let t = TileId::new(18, 143_137, 90_501).unwrap();
        assert_eq!(
            ok(Family::Ortho, "90501.png", &[]),
            (t, RasterTile::Ortho(ImageFormat::Png))
        );
        assert_eq!(
            ok(Family::Ortho, "90501.jpg", &[]).1,
            RasterTile::Ortho(ImageFormat::Jpeg)
        );
        assert_eq!(
            ok(Family::Heights, "90501.f32", &[]).1,
            RasterTile::Heights(Surface::Dsm)
        );
        assert_eq!(
            ok(Family::Heights, "90501.f32", &[("surface", "dtm")]).1,
            RasterTile::Heights(Surface::Dtm)
        );
        for (f, z, file, pairs, code) in [
            (Family::Ortho, "18", "90501.jpeg", vec![], "unknown_format"),
            (Family::Ortho, "18", "90501.tif", vec![], "unknown_format"),
            (Family::Ortho, "18", "90501.f32", vec![], "unknown_format"),
            (Family::Heights, "18", "90501.png", vec![], "unknown_format"),
            (Family::Ortho, "18", "90501", vec![], "missing_format"),
            (Family::Ortho, "018", "90501.png", vec![], "invalid_tile"),
            (Family::Ortho, "18", "-1.png", vec![], "invalid_tile"),
            (Family::Ortho, "2", "0.png", vec![], "invalid_tile"),
            (Family::Ortho, "31", "0.png", vec![], "invalid_tile"),
            (
                Family::Ortho,
                "18",
                "90501.png",
                vec![("crs", "4978")],
                "invalid_query",
            ),
            (
                Family::Heights,
                "18",
                "90501.f32",
                vec![("surface", "chm")],
                "invalid_query",
            ),
            (
                Family::Heights,
                "18",
                "90501.f32",
                vec![("surface", "dsm"), ("surface", "dtm")],
                "invalid_query",
            ),
        ] {
            let x = if z == "2" { "9" } else { "143137" };
            let e = parse_raster_tile(f, z, x, file, &q(&pairs)).unwrap_err();
            assert_eq!(e.code, code, "{f:?} {z}/{file} {pairs:?}");
            assert_eq!(e.status, StatusCode::BAD_REQUEST);
        }
    }

    #[test]
    fn cache_keys_tell_the_rasters_apart() {
        let all = [
            RasterTile::Ortho(ImageFormat::Png),
            RasterTile::Ortho(ImageFormat::Jpeg),
            RasterTile::Heights(Surface::Dsm),
            RasterTile::Heights(Surface::Dtm),
        ];
        let keys: std::collections::BTreeSet<_> =
            all.iter().map(|r| (r.format(), r.variant())).collect();
        assert_eq!(keys.len(), all.len());
        // None of them collides with a tree tile format.
        for r in all {
            assert!(!["las", "laz", "glb", "json"].contains(&r.format()));
        }
    }
}
