//! A tree tile as the service computes it, apart from HTTP: its format and options, its
//! cache key, the pipeline run and the encoding. The tile route, the fast path, seeding,
//! export and the benchmarks all go through [`TileRequest`].

use std::sync::Arc;
use std::time::{Duration, Instant};

use treeon_cache::CacheKey;
use treeon_model::{ModelInfo, Reconstructor};
use treeon_tiles::crs::PointCrs;
use treeon_tiles::geojson::FeatureGeometry;
use treeon_tiles::{Dataset, TileId, TileOutput, TilesError};

/// Output formats of `/trees/{z}/{x}/{y}.{format}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TileFormat {
    Las,
    Laz,
    /// 3D Tiles 1.1 content (glTF binary).
    Glb,
    /// The GeoJSON tree inventory.
    Json,
}

impl TileFormat {
    pub const ALL: [TileFormat; 4] = [Self::Las, Self::Laz, Self::Glb, Self::Json];

    /// The format of an extension (`las`, `laz`, `glb`, `json`).
    pub fn parse(ext: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == ext)
    }

    /// Whether the format holds the reconstructed clouds (the inventory holds trees only).
    pub fn needs_clouds(self) -> bool {
        self != Self::Json
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Las => "las",
            Self::Laz => "laz",
            Self::Glb => "glb",
            Self::Json => "json",
        }
    }

    /// Whether responses are sent compressed when the client accepts it: not LAZ, which
    /// is compressed already (gzip saves 1.2–1.6 % of it).
    pub fn compressible(self) -> bool {
        self != Self::Laz
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Self::Las => "application/vnd.las",
            Self::Laz => "application/vnd.laszip",
            Self::Glb => "model/gltf-binary",
            Self::Json => "application/geo+json",
        }
    }
}

/// The options of a tile, each valid for some formats only (parsed from a request's query
/// in `routes::trees`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TileOptions {
    /// `crs` (las, laz): `dataset` (default), `4978` or `3857`.
    pub crs: PointCrs,
    /// `geometry` (json): `apex` (default) or `crown`.
    pub geometry: FeatureGeometry,
}

impl TileOptions {
    /// The options in canonical form for the cache key: empty for the defaults.
    pub fn variant(&self) -> String {
        let mut parts = Vec::new();
        match self.crs {
            PointCrs::Dataset => {}
            PointCrs::Ecef => parts.push("crs=4978"),
            PointCrs::WebMercator => parts.push("crs=3857"),
        }
        match self.geometry {
            FeatureGeometry::Apex => {}
            FeatureGeometry::Crown => parts.push("geometry=crown"),
        }
        parts.join("&")
    }
}

/// One tile of one dataset in one format.
#[derive(Clone)]
pub struct TileRequest {
    pub dataset: Arc<Dataset>,
    pub tile: TileId,
    pub format: TileFormat,
    pub options: TileOptions,
}

impl TileRequest {
    /// The cache key of the tile's bytes (what `treeon seed` fills and skips by).
    pub fn cache_key(&self, model: &ModelInfo) -> CacheKey {
        let ds = &self.dataset;
        CacheKey {
            dataset: ds.name().to_owned(),
            data_version: ds.data_version.clone(),
            // The inventory reconstructs nothing: a new model keeps it.
            model_version: if self.format.needs_clouds() {
                model.key()
            } else {
                String::new()
            },
            z: self.tile.z,
            x: self.tile.x,
            y: self.tile.y,
            format: self.format.name().to_owned(),
            variant: self.options.variant(),
        }
    }

    /// Computes and encodes the tile (blocking): the pipeline's output, the bytes and the
    /// encoding time.
    pub fn run(
        &self,
        model: &dyn Reconstructor,
    ) -> Result<(TileOutput, Vec<u8>, Duration), TilesError> {
        let out = compute_output(&self.dataset, model, self.tile, self.format.needs_clouds())?;
        let t = Instant::now();
        let bytes = self.encode(&out)?;
        Ok((out, bytes, t.elapsed()))
    }

    /// Encodes a computed tile: the bytes a tile route answers with.
    pub fn encode(&self, out: &TileOutput) -> Result<Vec<u8>, TilesError> {
        let wkt = &self.dataset.wkt;
        match self.format {
            TileFormat::Las | TileFormat::Laz => {
                let compressed = self.format == TileFormat::Laz;
                treeon_tiles::las::encode(out, wkt, self.options.crs, compressed)
            }
            TileFormat::Glb => treeon_tiles::glb::encode(out, wkt),
            TileFormat::Json => treeon_tiles::geojson::encode(out, wkt, self.options.geometry),
        }
    }
}

/// Runs the pipeline over one tile (blocking): the trees with their clouds, or the trees
/// only when no cloud is needed (the inventory), which skips the reconstruction. Both give
/// the same trees in the same order, so one output serves every format of a tile.
pub fn compute_output(
    dataset: &Dataset,
    model: &dyn Reconstructor,
    tile: TileId,
    clouds: bool,
) -> Result<TileOutput, TilesError> {
    if clouds {
        treeon_tiles::compute_tile(dataset, tile, model)
    } else {
        treeon_tiles::tile_trees(dataset, tile)
    }
}

/// `asset.tilesetVersion` of a dataset's tileset: the data and model versions.
pub fn tileset_version(ds: &Dataset, model: &ModelInfo) -> String {
    format!("{}/{}", ds.data_version, model.key())
}
