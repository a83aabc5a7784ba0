//! The OpenAPI 3 document served at `/openapi.json`, maintained by hand beside the router;
//! the tests check it against [`crate::routes::routes`] (every route documented, nothing
//! documented that is not routed, every path parameter declared) and send a request to
//! every documented path.

use serde_json::{Value, json};

use treeon_tiles::warp::ImageFormat;

use crate::error::ErrorCode::{self, *};
use crate::tile::TileFormat;

/// What a tile request can get wrong (400), on every tile route.
const TILE_REQUEST: &[ErrorCode] = &[
    InvalidTile,
    InvalidPath,
    InvalidQuery,
    UnknownFormat,
    MissingFormat,
    TileTooLarge,
];

fn path_param(name: &str, description: &str, schema: Value) -> Value {
    json!({"name": name, "in": "path", "required": true, "description": description, "schema": schema})
}

fn error(description: &str) -> Value {
    json!({"description": description,
           "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}})
}

/// The path parameters of a tile route: the dataset's name where the route has one, z, x,
/// y and the format extension (`format`: its description and schema).
fn tile_path_params(named: bool, format: (&str, Value)) -> Vec<Value> {
    let mut params = Vec::new();
    if named {
        params.push(path_param(
            "name",
            "Dataset name (see /datasets)",
            json!({"type": "string"}),
        ));
    }
    let int = json!({"type": "integer", "minimum": 0});
    params.extend([
        path_param(
            "z",
            "Zoom (within the dataset's min_zoom..max_zoom)",
            json!({"type": "integer", "minimum": 0, "maximum": 30}),
        ),
        path_param(
            "x",
            "Column, 0 at the antimeridian, growing eastwards",
            int.clone(),
        ),
        path_param("y", "Row, 0 at the north edge, growing southwards", int),
        path_param("format", format.0, format.1),
    ]);
    params
}

fn tile_operation(named: bool) -> Value {
    let mut params = tile_path_params(
        named,
        (
            "Output format",
            json!({"type": "string", "enum": TileFormat::ALL.map(TileFormat::name)}),
        ),
    );
    params.extend([
        json!({"name": "crs", "in": "query", "required": false,
               "description": "las, laz only: CRS of the coordinates (dataset: the dataset's own; 4978: WGS84 ECEF; 3857: web mercator)",
               "schema": {"type": "string", "enum": ["dataset", "4978", "3857"], "default": "dataset"}}),
        json!({"name": "v", "in": "query", "required": false,
               "description": "glb only, ignored: the cache buster CesiumJS appends to content requests (the tileset's asset.tilesetVersion)",
               "schema": {"type": "string"}}),
        json!({"name": "geometry", "in": "query", "required": false,
               "description": "json only: each feature's geometry, the apex Point or the crown Polygon",
               "schema": {"type": "string", "enum": ["apex", "crown"], "default": "apex"}}),
    ]);
    let content: serde_json::Map<String, Value> = TileFormat::ALL
        .iter()
        .map(|f| {
            let schema = match f {
                TileFormat::Json => json!({"$ref": "#/components/schemas/FeatureCollection"}),
                _ => json!({"type": "string", "format": "binary"}),
            };
            (f.content_type().to_owned(), json!({"schema": schema}))
        })
        .collect();
    json!({
        "summary": if named { "The trees of one XYZ tile of a named dataset" } else { "The trees of one XYZ tile of the first dataset" },
        "description": "The trees whose apex lies in the web-mercator tile: LAS 1.4 / LAZ point clouds, 3D Tiles 1.1 glb content (ECEF, EXT_mesh_features, EXT_structural_metadata) or a GeoJSON inventory (RFC 7946, WGS84). A tile without trees is a valid empty file.",
        "parameters": params,
        "responses": {
            "200": {"description": "The tile", "content": content,
                    "headers": {"X-Treeon-Trees": {"description": "Number of trees", "schema": {"type": "integer"}},
                                "X-Treeon-Model": {"description": "The model that made the points", "schema": {"type": "string"}},
                                "X-Treeon-Cache": {"description": "hit, miss (computed) or joined (computed once for concurrent requests)", "schema": {"type": "string", "enum": ["hit", "miss", "joined"]}},
                                "ETag": {"description": "Strong tag from the content hash; -gzip / -br appended for compressed bodies", "schema": {"type": "string"}},
                                "Cache-Control": {"description": "public, max-age=N (cache_max_age)", "schema": {"type": "string"}}}},
            "304": {"description": "Not Modified: If-None-Match names the current ETag"},
            "400": error(&ErrorCode::list(TILE_REQUEST)),
            "404": error(&ErrorCode::list(&[ZoomOutOfRange, UnknownDataset, NoDataset])),
            "414": error(UriTooLong.as_str()),
            "500": error(TileFailed.as_str()),
            "503": {"description": format!("{}: every compute slot busy and the queue full", Overloaded.as_str()),
                    "headers": {"Retry-After": {"description": "Seconds", "schema": {"type": "integer"}}},
                    "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}},
            "504": error(&format!(
                "{}: the request ran past request_timeout (the tile is still cached when done)",
                Timeout.as_str()
            )),
        }
    })
}

fn tileset_operation(named: bool) -> Value {
    let params: Vec<Value> = if named {
        vec![path_param(
            "name",
            "Dataset name",
            json!({"type": "string"}),
        )]
    } else {
        vec![]
    };
    let mut params = params;
    params.push(json!({"name": "tiling", "in": "query", "required": false,
        "description": "implicit (default): 3D Tiles 1.1 implicit tiling of the geographic quadtree (one root: the globe; y from the south), subtrees/{level}/{x}/{y}.subtree and content/{level}/{x}/{y}.glb, each tile's region and error as tile metadata; explicit: the whole quadtree of XYZ web-mercator tiles down to the dataset's tileset_zoom, content URIs trees/{z}/{x}/{y}.glb (what treeon export writes)",
        "schema": {"type": "string", "enum": ["implicit", "explicit"]}}));
    json!({
        "summary": "The dataset's 3D Tiles 1.1 tileset",
        "description": "Levels of detail: the leaves at tileset_zoom and lod_levels zooms above them carry the trees thinned, refine REPLACE; every URI is relative to this document.",
        "parameters": params,
        "responses": {
            "200": {"description": "tileset.json", "content": {"application/json": {"schema": {"type": "object"}}},
                    "headers": {"ETag": {"description": "Strong tag from the content hash", "schema": {"type": "string"}}}},
            "304": {"description": "Not Modified: If-None-Match names the current ETag"},
            "400": error(InvalidQuery.as_str()),
            "404": error(&ErrorCode::list(&[UnknownDataset, NoDataset])),
            "500": error(TilesetFailed.as_str()),
        }
    })
}

/// `/subtrees/…` and `/content/…` of the implicit tileset.
fn implicit_operation(named: bool, subtree: bool) -> Value {
    let ext = if subtree { "subtree" } else { "glb" };
    let mut params = tile_path_params(
        named,
        ("The extension", json!({"type": "string", "enum": [ext]})),
    );
    for p in &mut params {
        if p["name"] == "y" {
            p["description"] = json!(
                "Tile row counted from the south (2^z − 1 − the XYZ row), as implicit tiling counts it"
            );
        }
    }
    let (summary, content, not_found) = if subtree {
        (
            "A subtree of the implicit tileset: tile, content and child-subtree availability, each tile's region and geometric error (binary .subtree)",
            "application/octet-stream",
            format!(
                "{} (no tile of the dataset there), {}",
                OutsideData.as_str(),
                ErrorCode::list(&[ZoomOutOfRange, UnknownDataset, NoDataset])
            ),
        )
    } else {
        (
            "Content of the implicit tileset: the tree tile trees/{z}/{x}/{2^z − 1 − y}.glb",
            "model/gltf-binary",
            ErrorCode::list(&[ZoomOutOfRange, UnknownDataset, NoDataset]),
        )
    };
    json!({
        "summary": if named { format!("{summary}, of a named dataset") } else { format!("{summary}, of the first dataset") },
        "parameters": params,
        "responses": {
            "200": {"description": summary, "content": {content: {"schema": {"type": "string", "format": "binary"}}},
                    "headers": {"ETag": {"description": "Strong tag from the content hash", "schema": {"type": "string"}}}},
            "304": {"description": "Not Modified: If-None-Match names the current ETag"},
            "400": error(&ErrorCode::list(&[InvalidTile, MissingFormat, UnknownFormat, InvalidQuery])),
            "404": error(&not_found),
            "500": error(if subtree { TilesetFailed } else { TileFailed }.as_str()),
        }
    })
}

fn raster_operation(named: bool, heights: bool) -> Value {
    let formats: Vec<&str> = if heights {
        vec!["f32"]
    } else {
        ImageFormat::ALL.map(ImageFormat::extension).to_vec()
    };
    let mut params = tile_path_params(
        named,
        ("Encoding", json!({"type": "string", "enum": formats})),
    );
    if heights {
        params.push(json!({"name": "surface", "in": "query", "required": false,
            "description": "dsm: the surface model (the 2.5D view; the CHM for CHM-only datasets); dtm: the ground (0 for CHM-only datasets; 404 no_dtm for DSM-only ones)",
            "schema": {"type": "string", "enum": ["dsm", "dtm"], "default": "dsm"}}));
    }
    let content = if heights {
        json!({"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}})
    } else {
        ImageFormat::ALL
            .iter()
            .map(|f| {
                (
                    f.content_type().to_owned(),
                    json!({"schema": {"type": "string", "format": "binary"}}),
                )
            })
            .collect::<serde_json::Map<String, Value>>()
            .into()
    };
    let (summary, description) = if heights {
        (
            "A heightmap of the DSM or DTM over one XYZ tile",
            "65 × 65 little-endian float32 heights (metres, the rasters' values) at points spaced evenly from the tile's west to east and north to south edge, both included, row-major from the north-west corner; NaN where the raster has no data. Warped to web mercator through GDAL (bilinear).",
        )
    } else {
        (
            "The orthophoto over one XYZ tile",
            "256 × 256 pixels reprojected to web mercator through GDAL (bilinear, from the overview level nearest the tile's resolution). png: RGBA, transparent outside the data; jpg: RGB, black outside the data.",
        )
    };
    json!({
        "summary": if named { format!("{summary} of a named dataset") } else { format!("{summary} of the first dataset") },
        "description": description,
        "parameters": params,
        "responses": {
            "200": {"description": "The tile", "content": content,
                    "headers": {"ETag": {"description": "Strong tag from the content hash; -gzip / -br appended for compressed bodies", "schema": {"type": "string"}},
                                "Cache-Control": {"description": "public, max-age=N (cache_max_age)", "schema": {"type": "string"}},
                                "X-Treeon-Cache": {"description": "hit, miss or joined", "schema": {"type": "string", "enum": ["hit", "miss", "joined"]}}}},
            "304": {"description": "Not Modified: If-None-Match names the current ETag"},
            "400": error(&format!(
                "{} (the tile would read more than 4096² source pixels: add overviews)",
                ErrorCode::list(TILE_REQUEST)
            )),
            "404": error(&if heights {
                format!("{} (the tile misses the raster), {}", OutsideData.as_str(), ErrorCode::list(&[NoDtm, ZoomOutOfRange, UnknownDataset, NoDataset]))
            } else {
                format!("{} (the tile misses the orthophoto), {}", OutsideData.as_str(), ErrorCode::list(&[ZoomOutOfRange, UnknownDataset, NoDataset]))
            }),
            "414": error(UriTooLong.as_str()),
            "500": error(if heights { HeightsFailed } else { OrthoFailed }.as_str()),
            "503": {"description": format!("{}: every compute slot busy and the queue full", Overloaded.as_str()),
                    "headers": {"Retry-After": {"description": "Seconds", "schema": {"type": "integer"}}},
                    "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}},
            "504": error(Timeout.as_str()),
        }
    })
}

fn viewer_operations() -> (Value, Value) {
    let page = json!({
        "summary": "The map viewer (CesiumJS): the orthophoto, the 3D trees of tileset.json, a 2.5D DSM toggle; ?dataset=NAME picks the dataset",
        "responses": {
            "200": {"description": "The page", "content": {"text/html": {"schema": {"type": "string"}}},
                    "headers": {"ETag": {"description": "From the file's path, size and modification time", "schema": {"type": "string"}},
                                "Cache-Control": {"description": "no-cache (revalidated on every load)", "schema": {"type": "string"}}}},
            "304": {"description": "Not Modified"},
            "404": error(&format!(
                "{}: no built viewer (make viewer, or viewer_dir)",
                ViewerNotInstalled.as_str()
            )),
        }
    });
    let asset = json!({
        "summary": "A file of the built viewer (Cesium's Build/Cesium under cesium/, the page's script and styles); precompressed br/gzip served as the client accepts",
        "parameters": [path_param("path", "File path inside the built viewer", json!({"type": "string"}))],
        "responses": {
            "200": {"description": "The file", "content": {"*/*": {"schema": {"type": "string", "format": "binary"}}},
                    "headers": {"Cache-Control": {"description": "public, max-age=N (cache_max_age)", "schema": {"type": "string"}}}},
            "206": {"description": "Partial Content (Range)"},
            "304": {"description": "Not Modified"},
            "404": error(&format!(
                "{} (no such file; paths cannot leave the folder) or {}",
                FileNotFound.as_str(),
                ViewerNotInstalled.as_str()
            )),
        }
    });
    (page, asset)
}

fn purge_operation() -> Value {
    json!({
        "summary": "Removes tile cache entries: all, a dataset's, or those overlapping a bbox in a zoom range",
        "security": [{"bearer": []}],
        "requestBody": {"required": true, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/PurgeRequest"}}}},
        "responses": {
            "200": {"description": "{\"purged\": N}", "content": {"application/json": {"schema": {"type": "object",
                    "properties": {"purged": {"type": "integer"}}}}}},
            "400": error(InvalidPurge.as_str()),
            "401": error(&format!("{}: no or a wrong bearer token", Unauthorized.as_str())),
            "403": error(&format!("{}: no admin token is configured", AdminDisabled.as_str())),
            "409": error(&format!("{}: the cache is off", NoCache.as_str())),
            "413": error(BodyTooLarge.as_str()),
            "500": error(PurgeFailed.as_str()),
        }
    })
}

fn simple(summary: &str, content_type: &str) -> Value {
    json!({"summary": summary, "responses": {"200": {"description": summary,
        "content": {content_type: {"schema": {"type": if content_type == "application/json" { "object" } else { "string" }}}}}}})
}

/// The document.
pub fn document() -> Value {
    let (page, asset) = viewer_operations();
    json!({
        "openapi": "3.0.3",
        "info": {
            "title": "treeon",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "3D tree point clouds from orthophotos and surface models, served as web-map tiles. All errors are JSON {\"error\": CODE, \"message\": ...}.",
        },
        "paths": {
            "/trees/{z}/{x}/{y}.{format}": {"get": tile_operation(false)},
            "/datasets/{name}/trees/{z}/{x}/{y}.{format}": {"get": tile_operation(true)},
            "/tileset.json": {"get": tileset_operation(false)},
            "/datasets/{name}/tileset.json": {"get": tileset_operation(true)},
            "/subtrees/{z}/{x}/{y}.{format}": {"get": implicit_operation(false, true)},
            "/datasets/{name}/subtrees/{z}/{x}/{y}.{format}": {"get": implicit_operation(true, true)},
            "/content/{z}/{x}/{y}.{format}": {"get": implicit_operation(false, false)},
            "/datasets/{name}/content/{z}/{x}/{y}.{format}": {"get": implicit_operation(true, false)},
            "/datasets": {"get": simple("The datasets served, with CRS, bounds, zoom range and model", "application/json")},
            "/healthz": {"get": simple("Liveness: 200 while the process serves", "application/json")},
            "/readyz": {"get": {"summary": "Readiness: rasters readable, model loaded, data dir writable",
                "responses": {"200": {"description": "ready", "content": {"application/json": {"schema": {"type": "object"}}}},
                              "503": error(NotReady.as_str())}}},
            "/metrics": {"get": simple("Prometheus metrics", "text/plain")},
            "/openapi.json": {"get": simple("This document", "application/json")},
            "/admin/purge": {"post": purge_operation()},
            "/": {"get": page},
            "/viewer/{path}": {"get": asset},
            "/ortho/{z}/{x}/{y}.{format}": {"get": raster_operation(false, false)},
            "/datasets/{name}/ortho/{z}/{x}/{y}.{format}": {"get": raster_operation(true, false)},
            "/heights/{z}/{x}/{y}.{format}": {"get": raster_operation(false, true)},
            "/datasets/{name}/heights/{z}/{x}/{y}.{format}": {"get": raster_operation(true, true)},
        },
        "components": {"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}, "schemas": {
            "Error": {"type": "object", "required": ["error", "message"],
                      "properties": {"error": {"type": "string", "description": "Stable code"},
                                     "message": {"type": "string"}}},
            "PurgeRequest": {"type": "object", "additionalProperties": false,
                "description": "{\"all\": true}, or a dataset and/or a bbox (WGS84 west, south, east, north) with an optional zoom range (default 0..30)",
                "properties": {"all": {"type": "boolean"}, "dataset": {"type": "string"},
                               "bbox": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
                               "min_zoom": {"type": "integer", "minimum": 0, "maximum": 30},
                               "max_zoom": {"type": "integer", "minimum": 0, "maximum": 30}}},
            "FeatureCollection": {"type": "object", "description": "RFC 7946 FeatureCollection; one feature per tree with properties id, height_m, crown_diameter_m, isolated, confidence",
                "required": ["type", "features"],
                "properties": {"type": {"type": "string", "enum": ["FeatureCollection"]},
                               "features": {"type": "array", "items": {"type": "object"}}}},
        }},
    })
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;
    use std::sync::Arc;

    use axum::body::Body;
    use axum::http::Request;
    use tower::ServiceExt;
    use treeon_model::{GeometricStandIn, Reconstructor};

    use super::*;
    use crate::routes::routes;

    /// An OpenAPI path as the router spells it: the tile routes take `{y}.{format}` as one
    /// segment, `{file}`; the viewer's files are a wildcard, `{*path}`.
    fn router_path(openapi_path: &str) -> String {
        openapi_path
            .replace("{y}.{format}", "{file}")
            .replace("/viewer/{path}", "/viewer/{*path}")
    }

    use crate::state::AppState;

    fn paths() -> Vec<String> {
        document()["paths"]
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect()
    }

    #[test]
    fn every_route_documented_and_only_those() {
        let documented: BTreeSet<String> = paths().iter().map(|p| router_path(p)).collect();
        let routed: BTreeSet<String> = routes().iter().map(|(p, _)| p.to_string()).collect();
        assert_eq!(documented, routed);
    }

    #[test]
    fn every_path_parameter_declared() {
        let doc = document();
        for (path, item) in doc["paths"].as_object().unwrap() {
            let (_, op) = item.as_object().unwrap().iter().next().unwrap();
            assert!(op["responses"]["200"].is_object(), "{path}");
            let declared: BTreeSet<&str> = op["parameters"]
                .as_array()
                .map(|ps| {
                    ps.iter()
                        .filter(|p| p["in"] == "path")
                        .map(|p| p["name"].as_str().unwrap())
                        .collect()
                })
                .unwrap_or_default();
            let in_path: BTreeSet<&str> = path.split(['{', '}']).skip(1).step_by(2).collect();
            assert_eq!(declared, in_path, "{path}");
        }
        let tile = &doc["paths"]["/trees/{z}/{x}/{y}.{format}"]["get"];
        let types: BTreeSet<&str> = tile["responses"]["200"]["content"]
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(
            types,
            BTreeSet::from([
                "application/vnd.las",
                "application/vnd.laszip",
                "model/gltf-binary",
                "application/geo+json"
            ])
        );
    }

    /// Each documented path, with sample values, reaches a handler (no dataset is
    /// configured, so the dataset routes answer `no_dataset` / `unknown_dataset`, never the
    /// router's `not_found`).
    #[tokio::test]
    async fn every_documented_path_is_routed() {
        let model: Arc<dyn Reconstructor> = Arc::new(GeometricStandIn::default());
        let tmp = tempfile::tempdir().unwrap();
        let state = Arc::new(AppState::new(
            vec![],
            model,
            tmp.path().to_owned(),
            None,
            crate::HttpConfig {
                max_age: 60,
                cors_origins: Some(vec![]),
                hot_cache_bytes: 0,
                fast_path: true,
            },
            crate::LoadConfig::default(),
            None,
        ));
        let app = crate::routes::router(state);
        let doc = document();
        for p in paths() {
            let method = doc["paths"][&p]
                .as_object()
                .unwrap()
                .keys()
                .next()
                .unwrap()
                .to_uppercase();
            let uri = p
                .replace("{name}", "demo")
                .replace("{z}", "18")
                .replace("{x}", "143137")
                .replace("{y}", "90501")
                .replace("{format}", "glb")
                .replace("{path}", "index.html");
            let resp = app
                .clone()
                .oneshot(
                    Request::builder()
                        .method(method.as_str())
                        .uri(&uri)
                        .body(Body::empty())
                        .unwrap(),
                )
                .await
                .unwrap();
            let status = resp.status();
            let body = axum::body::to_bytes(resp.into_body(), 1 << 20)
                .await
                .unwrap();
            if status.is_success() {
                continue;
            }
            let err: Value = serde_json::from_slice(&body).unwrap();
            assert_ne!(err["error"], "not_found", "{uri} is not routed");
            assert_ne!(err["error"], "method_not_allowed", "{method} {uri}");
        }
    }
}
