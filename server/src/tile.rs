//! A tree tile as the service computes it, apart from HTTP: its format and options, its
//! cache key, the pipeline run and the encoding. The tile route, the fast path, seeding,
//! export and the benchmarks all go through [`TileRequest`].

use std::sync::Arc;
use std::time::{Duration, Instant};

use treeon_cache::{CacheKey, GEOGRAPHIC_VARIANT};
use treeon_model::{ModelInfo, Reconstructor};
use treeon_tiles::crs::PointCrs;
use treeon_tiles::geojson::FeatureGeometry;
use treeon_tiles::lod::{LodSpec, LodTile};
use treeon_tiles::{Dataset, TileId, TileOutput, TilesError, Tiling};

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
    /// XYZ web mercator (every route but one), or the implicit tileset's geographic tiles
    /// (its glb content).
    pub tiling: Tiling,
}

impl TileRequest {
    /// The cache key of the tile's bytes (what `treeon seed` fills and skips by).
    pub fn cache_key(&self, model: &ModelInfo) -> CacheKey {
        let mut key = self.key_of(self.tile, self.format.name(), model);
        if self.format == TileFormat::Glb {
            key.variant = self.lod_variant();
        }
        key
    }

    /// The XYZ leaf tiles whose level-of-detail tiles a glb is made of: the 4^ℓ leaves
    /// under a tile ℓ levels above the leaves, the tile itself at or below them; for a
    /// geographic tile, the leaves its square overlaps (each tree is reconstructed once,
    /// for its XYZ leaf, whichever tiling shows it).
    pub fn lod_leaves(&self) -> Vec<TileId> {
        let spec = LodSpec::of(&self.dataset);
        match self.tiling {
            Tiling::Mercator => spec.leaves_under(self.tile),
            Tiling::Geographic => {
                let b = self.tile.bounds_deg(Tiling::Geographic);
                let (w, s) = treeon_tiles::tile::lonlat_to_mercator(b.min_x, b.min_y);
                let (e, n) = treeon_tiles::tile::lonlat_to_mercator(b.max_x, b.max_y);
                let merc = treeon_tiles::Bounds::new(w, s, e, n);
                let Some([x0, x1, y0, y1]) = TileId::covering(spec.leaf_zoom, &merc) else {
                    return Vec::new();
                };
                (x0..=x1)
                    .flat_map(|x| {
                        (y0..=y1).map(move |y| TileId {
                            z: spec.leaf_zoom,
                            x,
                            y,
                        })
                    })
                    .collect()
            }
        }
    }

    /// Whether the bytes are made of level-of-detail tiles kept in the cache: a glb of the
    /// zooms with levels of detail (an XYZ one deeper or shallower is thinned from its own
    /// pipeline run, shallower ones to the coarsest level: no fan-out to 4^k leaves, and the
    /// `max_window_cells` guard holds).
    pub fn uses_lod_tiles(&self) -> bool {
        let spec = LodSpec::of(&self.dataset);
        let in_levels = spec.has_content(self.tile.z);
        self.format == TileFormat::Glb && (in_levels || self.tiling == Tiling::Geographic)
    }

    /// The cache key of an XYZ leaf's level-of-detail tile (format `lod`, never served).
    pub fn lod_key(&self, leaf: TileId, model: &ModelInfo) -> CacheKey {
        let mut key = self.key_of(leaf, "lod", model);
        key.variant = lod_variant(&self.dataset);
        key
    }

    /// [`lod_variant`], and the tiling where it is not XYZ (the same numbers name another
    /// tile).
    fn lod_variant(&self) -> String {
        match self.tiling {
            Tiling::Mercator => lod_variant(&self.dataset),
            Tiling::Geographic => format!("{}&{GEOGRAPHIC_VARIANT}", lod_variant(&self.dataset)),
        }
    }

    fn key_of(&self, tile: TileId, format: &str, model: &ModelInfo) -> CacheKey {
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
            z: tile.z,
            x: tile.x,
            y: tile.y,
            format: format.to_owned(),
            variant: self.options.variant(),
        }
    }

    /// Computes and encodes the tile (blocking): the pipeline's output, the bytes and the
    /// encoding time. A glb above the leaves computes each leaf under it (no cache: what
    /// the benchmarks time; the routes and `seed` take the leaves' level-of-detail tiles
    /// from the cache, [`TileRequest::glb`]).
    pub fn run(
        &self,
        model: &dyn Reconstructor,
    ) -> Result<(TileOutput, Vec<u8>, Duration), TilesError> {
        let leaves = self.lod_leaves();
        if self.uses_lod_tiles() && leaves != [self.tile] {
            let mut out = TileOutput::default();
            let mut lods = Vec::with_capacity(leaves.len());
            for leaf in leaves {
                let (o, lod) = compute_lod(&self.dataset, model, leaf)?;
                out.timings += o.timings;
                lods.push(lod);
            }
            let t = Instant::now();
            let (glb_out, bytes) = self.glb(&lods)?;
            out.trees = glb_out.trees;
            out.clouds = glb_out.clouds;
            return Ok((out, bytes, t.elapsed()));
        }
        let out = compute_output(&self.dataset, model, self.tile, self.format.needs_clouds())?;
        let t = Instant::now();
        let bytes = self.encode(&out)?;
        Ok((out, bytes, t.elapsed()))
    }

    /// The glb of the tile from the level-of-detail tiles of its leaves
    /// ([`Self::lod_leaves`], in that order): the trees at the tile's level (of a
    /// geographic tile, those whose apex it owns), and the bytes.
    pub fn glb(&self, lods: &[LodTile]) -> Result<(TileOutput, Vec<u8>), TilesError> {
        let spec = LodSpec::of(&self.dataset);
        let level = spec.level(self.tile.z).unwrap_or(spec.levels);
        let mut out = LodTile::output(lods, level, Some(self.tile));
        if self.tiling == Tiling::Geographic {
            let mut apexes: Vec<(f64, f64)> = out.trees.iter().map(|t| (t.x, t.y)).collect();
            treeon_tiles::crs::transform_points(
                &self.dataset.wkt,
                treeon_tiles::crs::WGS84,
                &mut apexes,
            )?;
            let keep: Vec<bool> = apexes
                .iter()
                .map(|&(lon, lat)| self.tile.owns_deg(lon, lat))
                .collect();
            let mut k = keep.iter();
            out.trees.retain(|_| *k.next().expect("one per tree"));
            let mut k = keep.iter();
            out.clouds.retain(|_| *k.next().expect("one per tree"));
        }
        let bytes = treeon_tiles::glb::encode(&out, &self.dataset.wkt)?;
        Ok((out, bytes))
    }

    /// Encodes a computed tile: the bytes a tile route answers with (a glb: of a tile at
    /// or below the leaves, whose output this is).
    pub fn encode(&self, out: &TileOutput) -> Result<Vec<u8>, TilesError> {
        let wkt = &self.dataset.wkt;
        match self.format {
            TileFormat::Las | TileFormat::Laz => {
                let compressed = self.format == TileFormat::Laz;
                treeon_tiles::las::encode(out, wkt, self.options.crs, compressed)
            }
            TileFormat::Glb => {
                let lod = LodTile::from_output(out, &LodSpec::of(&self.dataset));
                Ok(self.glb(&[lod])?.1)
            }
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

/// An XYZ leaf's level-of-detail tile (blocking): the pipeline over it, and its trees
/// thinned.
pub fn compute_lod(
    dataset: &Dataset,
    model: &dyn Reconstructor,
    leaf: TileId,
) -> Result<(TileOutput, LodTile), TilesError> {
    let out = treeon_tiles::compute_tile(dataset, leaf, model)?;
    let lod = LodTile::from_output(&out, &LodSpec::of(dataset));
    Ok((out, lod))
}

/// The cache variant of glb and level-of-detail tiles: their content's layout and the
/// dataset's thinning settings (a change of either makes new entries).
pub(crate) fn lod_variant(ds: &Dataset) -> String {
    let spec = LodSpec::of(ds);
    format!(
        "content=2&leaf={}&levels={}&spacing={}",
        spec.leaf_zoom, spec.levels, spec.spacing_m
    )
}

/// `asset.tilesetVersion` of a dataset's tileset: the data and model versions.
pub fn tileset_version(ds: &Dataset, model: &ModelInfo) -> String {
    format!("{}/{}", ds.data_version, model.key())
}
