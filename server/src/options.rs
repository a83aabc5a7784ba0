//! One options struct, fed by flags, `TREEON_*` environment variables and an optional TOML
//! file, in that order of precedence (as meilisearch does).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use serde::Deserialize;
use treeon_tiles::DatasetConfig;

/// Why the options cannot be used: the file, or a value (the message names the option).
#[derive(Debug, thiserror::Error)]
pub enum OptionsError {
    #[error("reading config file {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("config file {}", path.display())]
    Parse {
        path: PathBuf,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("{0}")]
    Invalid(String),
}

/// `Err(OptionsError::Invalid(message))` unless `cond`.
macro_rules! ensure {
    ($cond:expr, $($message:tt)+) => {
        if !$cond {
            return Err(OptionsError::Invalid(format!($($message)+)));
        }
    };
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// `treeon serve` options. Every field is optional here; [`ServeOptions::resolve`] fills
/// the gaps from the config file and the defaults.
#[derive(Debug, Clone, Default, Args, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeOptions {
    /// TOML configuration file (its keys are the long flag names with `_`, plus `[[datasets]]`).
    #[arg(long, env = "TREEON_CONFIG", value_name = "FILE")]
    #[serde(skip)]
    pub config: Option<PathBuf>,

    /// Address to listen on [default: 127.0.0.1:8080].
    #[arg(long, env = "TREEON_LISTEN", value_name = "ADDR")]
    pub listen: Option<SocketAddr>,

    /// Folder for the demo region, the cache and other state [default: ./treeon-data].
    #[arg(long, env = "TREEON_DATA_DIR", value_name = "DIR")]
    pub data_dir: Option<PathBuf>,

    /// Log format [default: text].
    #[arg(long, env = "TREEON_LOG_FORMAT", value_enum)]
    pub log_format: Option<LogFormat>,

    /// Folder with the trained network (`config.json` + `model.safetensors`, and the
    /// inference settings its training calls for in an optional `inference.json`); without
    /// it the geometric stand-in serves.
    #[arg(long, env = "TREEON_MODEL", value_name = "DIR")]
    pub model: Option<PathBuf>,

    /// Compute backend for the network [default: auto = wgpu on a real GPU, else CPU].
    #[arg(long, env = "TREEON_BACKEND", value_enum)]
    pub backend: Option<Backend>,

    /// The DSM's measured crown surface added to the network's trees, this many points per
    /// network point (those within 5 m of the network's crown); 0: the network's points
    /// only, the paper's method [default: 0, since the `local` network; `small` needed 0.6;
    /// docs/evaluation.md].
    #[arg(long, env = "TREEON_OBSERVED_SURFACE", value_name = "FRACTION")]
    pub observed_surface: Option<f32>,

    /// Cache index: `sqlite:PATH`, `postgres://USER:PASS@HOST/DB` (shared by several
    /// instances, with an object store as --cache-store) or `off` [default:
    /// sqlite:DATA_DIR/cache/index.sqlite].
    #[arg(long, env = "TREEON_CACHE_INDEX", value_name = "URL")]
    pub cache_index: Option<String>,

    /// Where cached tiles are stored: a folder, or an object store URL (`s3://bucket/prefix`
    /// with AWS_* variables, `file:///path`) [default: DATA_DIR/cache/tiles].
    #[arg(long, env = "TREEON_CACHE_STORE", value_name = "DIR|URL")]
    pub cache_store: Option<String>,

    /// `Cache-Control: max-age` of tile and tileset responses, seconds [default: 3600].
    #[arg(long, env = "TREEON_CACHE_MAX_AGE", value_name = "SECONDS")]
    pub cache_max_age: Option<u64>,

    /// Memory for cached tile responses and their compressed variants, MiB; 0: none (every
    /// hit reads the cache's store) [default: 256].
    #[arg(long, env = "TREEON_HOT_CACHE_MB", value_name = "MIB")]
    pub hot_cache_mb: Option<u64>,

    /// Answer cached tiles held in memory in front of the router (the same responses,
    /// several times the throughput); false: every request takes the router [default: true].
    #[arg(long, env = "TREEON_FAST_PATH", value_name = "BOOL")]
    pub fast_path: Option<bool>,

    /// Bearer token for the admin endpoints (`POST /admin/purge`); none: they answer 403.
    #[arg(
        long,
        env = "TREEON_ADMIN_TOKEN",
        value_name = "TOKEN",
        hide_env_values = true
    )]
    pub admin_token: Option<String>,

    /// Origins allowed by CORS, comma-separated; `*` any, `none` no CORS headers [default: *].
    #[arg(
        long,
        env = "TREEON_CORS_ORIGINS",
        value_name = "LIST",
        value_delimiter = ','
    )]
    pub cors_origins: Option<Vec<String>>,

    /// Tiles computed at once [default: one per CPU core].
    #[arg(long, env = "TREEON_MAX_CONCURRENT_TILES", value_name = "N")]
    pub max_concurrent_tiles: Option<usize>,

    /// Tile computations that may wait for a slot; past that, 503 with Retry-After [default: 64].
    #[arg(long, env = "TREEON_MAX_QUEUED_TILES", value_name = "N")]
    pub max_queued_tiles: Option<usize>,

    /// Seconds (fractions allowed) a request may take before it is answered 504 (a tile
    /// computation goes on and lands in the cache) [default: 300].
    #[arg(long, env = "TREEON_REQUEST_TIMEOUT", value_name = "SECONDS")]
    pub request_timeout: Option<f64>,

    /// Seconds a client has to send a request's headers, counted from when the connection
    /// is ready for the next request — so also how long a kept-alive connection may sit idle.
    /// Past it the connection is closed [default: 30].
    #[arg(long, env = "TREEON_HEADER_TIMEOUT", value_name = "SECONDS")]
    pub header_timeout: Option<f64>,

    /// Open client connections at most; past it new ones wait in the listen backlog until
    /// one closes (lowered to fit the open-file limit) [default: 4096].
    #[arg(long, env = "TREEON_MAX_CONNECTIONS", value_name = "N")]
    pub max_connections: Option<usize>,

    /// The built map viewer served at `/` (`viewer/dist` after `make viewer`) [default: the
    /// first built one of ./viewer/dist, beside the binary in a checkout, and
    /// /usr/share/treeon/viewer].
    #[arg(long, env = "TREEON_VIEWER_DIR", value_name = "DIR")]
    pub viewer_dir: Option<PathBuf>,

    /// Datasets to serve (config file only). None: the embedded demo region.
    #[arg(skip)]
    #[serde(default)]
    pub datasets: Vec<DatasetConfig>,
}

/// `--backend` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    #[default]
    Auto,
    Wgpu,
    Cpu,
}

impl From<Backend> for treeon_model::BackendChoice {
    fn from(b: Backend) -> Self {
        match b {
            Backend::Auto => Self::Auto,
            Backend::Wgpu => Self::Wgpu,
            Backend::Cpu => Self::Cpu,
        }
    }
}

/// Where the tile cache lives (`None` in [`Config::cache`]: no cache).
#[derive(Debug, Clone, PartialEq)]
pub struct CacheLocation {
    pub index: String,
    pub store: String,
}

/// The options after merging flags, environment, file and defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub listen: SocketAddr,
    pub data_dir: PathBuf,
    pub log_format: LogFormat,
    pub datasets: Vec<DatasetConfig>,
    pub model: Option<PathBuf>,
    pub backend: Backend,
    /// [`treeon_model::InferenceParams::surface_fraction`] for the network.
    pub observed_surface: f32,
    pub cache: Option<CacheLocation>,
    pub http: HttpConfig,
    pub load: LoadConfig,
    pub conn: ConnConfig,
    pub admin_token: Option<String>,
    /// The built viewer; none found: `/` answers 404 `viewer_not_installed`.
    pub viewer_dir: Option<PathBuf>,
}

/// Response headers.
#[derive(Debug, Clone, PartialEq)]
pub struct HttpConfig {
    pub max_age: u64,
    /// `None`: no CORS; `Some(empty)`: any origin; else these origins.
    pub cors_origins: Option<Vec<String>>,
    /// The hot cache's budget (cached responses and their compressed variants in memory).
    pub hot_cache_bytes: usize,
    /// Cached tiles answered in front of the router ([`crate::fast`]).
    pub fast_path: bool,
}

/// Client connections ([`crate::listen`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConnConfig {
    /// Time to send a request's headers (and the idle limit between requests).
    pub header_timeout: std::time::Duration,
    pub max_connections: usize,
    /// Request line and headers together, bytes; more: 431.
    pub max_header_bytes: usize,
}

impl Default for ConnConfig {
    fn default() -> Self {
        Self {
            header_timeout: std::time::Duration::from_secs(30),
            max_connections: 4096,
            // Browsers send 1–2 KiB; nginx's default tops out at 4 × 8 KiB lines.
            max_header_bytes: 32 * 1024,
        }
    }
}

/// The hot cache's default budget, MiB.
pub const DEFAULT_HOT_CACHE_MB: u64 = 256;

/// Load control.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoadConfig {
    pub max_concurrent: usize,
    pub max_queued: usize,
    pub timeout: std::time::Duration,
}

impl Default for LoadConfig {
    fn default() -> Self {
        Self {
            max_concurrent: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2),
            max_queued: 64,
            // The network on a CPU can take minutes for a dense tile; a 504 loses no work
            // (the computation goes on and is cached), but a client should rarely see one.
            timeout: std::time::Duration::from_secs(300),
        }
    }
}

/// A duration option given in seconds (fractions allowed), checked to lie in `range`.
fn seconds(
    name: &str,
    value: Option<f64>,
    range: std::ops::RangeInclusive<f64>,
) -> Result<Option<std::time::Duration>, OptionsError> {
    let Some(t) = value else {
        return Ok(None);
    };
    ensure!(
        t.is_finite() && range.contains(&t),
        "{name} must be between {} and {} seconds, got {t}",
        range.start(),
        range.end()
    );
    Ok(Some(std::time::Duration::from_secs_f64(t)))
}

/// `*` alone (or nothing): any origin; `none` alone: no CORS; else a list of origins.
fn cors_origins(list: Option<Vec<String>>) -> Result<Option<Vec<String>>, OptionsError> {
    let list: Vec<String> = list
        .unwrap_or_default()
        .into_iter()
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .collect();
    match list.iter().map(String::as_str).collect::<Vec<_>>()[..] {
        [] | ["*"] => Ok(Some(vec![])),
        ["none"] => Ok(None),
        _ => {
            for o in &list {
                ensure!(
                    o.starts_with("http://") || o.starts_with("https://"),
                    "cors_origins: {o:?} is not an origin (scheme://host[:port]), * or none"
                );
                ensure!(
                    axum::http::HeaderValue::from_str(o).is_ok(),
                    "cors_origins: {o:?} is not a valid header value"
                );
            }
            Ok(Some(list))
        }
    }
}

impl ServeOptions {
    fn from_file(path: &Path) -> Result<Self, OptionsError> {
        let text = std::fs::read_to_string(path).map_err(|source| OptionsError::Read {
            path: path.to_owned(),
            source,
        })?;
        let mut opts: ServeOptions =
            toml::from_str(&text).map_err(|source| OptionsError::Parse {
                path: path.to_owned(),
                source: Box::new(source),
            })?;
        // Relative raster paths are relative to the config file.
        let base = path.parent().unwrap_or(Path::new("."));
        let fix = |p: &mut PathBuf| {
            if p.is_relative() && !p.to_string_lossy().starts_with("/vsi") {
                *p = base.join(&*p);
            }
        };
        for d in &mut opts.datasets {
            fix(&mut d.orthophoto);
            for p in [&mut d.dsm, &mut d.dtm, &mut d.chm].into_iter().flatten() {
                fix(p);
            }
        }
        for dir in [&mut opts.data_dir, &mut opts.model, &mut opts.viewer_dir]
            .into_iter()
            .flatten()
        {
            fix(dir);
        }
        if let Some(index) = &mut opts.cache_index
            && let Some(path) = index.strip_prefix("sqlite:")
            && !path.starts_with('/')
            && !path.starts_with(':')
        {
            let mut p = PathBuf::from(path.trim_start_matches("//"));
            fix(&mut p);
            *index = format!("sqlite:{}", p.display());
        }
        if let Some(store) = &mut opts.cache_store
            && !store.contains("://")
        {
            let mut p = PathBuf::from(&*store);
            fix(&mut p);
            *store = p.to_string_lossy().into_owned();
        }
        Ok(opts)
    }

    /// Flags and environment (already in `self`, parsed by clap) win over the file, which
    /// wins over the defaults.
    pub fn resolve(self) -> Result<Config, OptionsError> {
        let file = match &self.config {
            Some(p) => Self::from_file(p)?,
            None => ServeOptions::default(),
        };
        let o = self.over(file);
        let data_dir = o
            .data_dir
            .clone()
            .unwrap_or_else(|| PathBuf::from("treeon-data"));
        Ok(Config {
            listen: o.listen.unwrap_or_else(|| ([127, 0, 0, 1], 8080).into()),
            cache: o.cache_location(&data_dir),
            data_dir,
            log_format: o.log_format.unwrap_or_default(),
            model: o.model.clone(),
            backend: o.backend.unwrap_or_default(),
            // In this order, as errors are reported.
            load: o.load()?,
            conn: o.conn()?,
            admin_token: o.admin_token()?,
            viewer_dir: o.viewer_dir()?,
            observed_surface: o.observed_surface()?,
            http: o.http()?,
            datasets: o.datasets,
        })
    }

    /// Every option of `self` that is set, else the file's (the datasets: the file's).
    fn over(self, file: ServeOptions) -> ServeOptions {
        ServeOptions {
            config: self.config,
            listen: self.listen.or(file.listen),
            data_dir: self.data_dir.or(file.data_dir),
            log_format: self.log_format.or(file.log_format),
            model: self.model.or(file.model),
            backend: self.backend.or(file.backend),
            observed_surface: self.observed_surface.or(file.observed_surface),
            cache_index: self.cache_index.or(file.cache_index),
            cache_store: self.cache_store.or(file.cache_store),
            cache_max_age: self.cache_max_age.or(file.cache_max_age),
            hot_cache_mb: self.hot_cache_mb.or(file.hot_cache_mb),
            fast_path: self.fast_path.or(file.fast_path),
            admin_token: self.admin_token.or(file.admin_token),
            cors_origins: self.cors_origins.or(file.cors_origins),
            max_concurrent_tiles: self.max_concurrent_tiles.or(file.max_concurrent_tiles),
            max_queued_tiles: self.max_queued_tiles.or(file.max_queued_tiles),
            request_timeout: self.request_timeout.or(file.request_timeout),
            header_timeout: self.header_timeout.or(file.header_timeout),
            max_connections: self.max_connections.or(file.max_connections),
            viewer_dir: self.viewer_dir.or(file.viewer_dir),
            datasets: file.datasets,
        }
    }

    /// The cache's index and store (under the data dir by default); None: `off`.
    fn cache_location(&self, data_dir: &Path) -> Option<CacheLocation> {
        let index = self.cache_index.clone();
        match index.as_deref() {
            Some("off") => None,
            _ => Some(CacheLocation {
                index: index.unwrap_or_else(|| {
                    format!("sqlite:{}", data_dir.join("cache/index.sqlite").display())
                }),
                store: self
                    .cache_store
                    .clone()
                    .unwrap_or_else(|| data_dir.join("cache/tiles").to_string_lossy().into_owned()),
            }),
        }
    }

    fn observed_surface(&self) -> Result<f32, OptionsError> {
        let f = self
            .observed_surface
            .unwrap_or(treeon_model::InferenceParams::default().surface_fraction);
        ensure!(
            (0.0..=10.0).contains(&f),
            "observed_surface must be between 0 and 10 points per network point, got {f}"
        );
        Ok(f)
    }

    fn http(&self) -> Result<HttpConfig, OptionsError> {
        let mb = self.hot_cache_mb.unwrap_or(DEFAULT_HOT_CACHE_MB);
        ensure!(
            mb <= 1 << 20,
            "hot_cache_mb must be at most 1048576 (1 TiB), got {mb}"
        );
        Ok(HttpConfig {
            max_age: self.cache_max_age.unwrap_or(3600),
            cors_origins: cors_origins(self.cors_origins.clone())?,
            hot_cache_bytes: (mb as usize) << 20,
            fast_path: self.fast_path.unwrap_or(true),
        })
    }

    fn load(&self) -> Result<LoadConfig, OptionsError> {
        let defaults = LoadConfig::default();
        let timeout = seconds("request_timeout", self.request_timeout, 0.001..=86_400.0)?;
        let load = LoadConfig {
            max_concurrent: self.max_concurrent_tiles.unwrap_or(defaults.max_concurrent),
            max_queued: self.max_queued_tiles.unwrap_or(defaults.max_queued),
            timeout: timeout.unwrap_or(defaults.timeout),
        };
        ensure!(
            load.max_concurrent >= 1,
            "max_concurrent_tiles must be at least 1"
        );
        Ok(load)
    }

    fn conn(&self) -> Result<ConnConfig, OptionsError> {
        let defaults = ConnConfig::default();
        let header_timeout = seconds("header_timeout", self.header_timeout, 0.1..=3_600.0)?;
        let conn = ConnConfig {
            header_timeout: header_timeout.unwrap_or(defaults.header_timeout),
            max_connections: self.max_connections.unwrap_or(defaults.max_connections),
            ..defaults
        };
        ensure!(
            conn.max_connections >= 1,
            "max_connections must be at least 1"
        );
        Ok(conn)
    }

    /// The admin token, checked; an empty value is no token (compose's
    /// `${TREEON_ADMIN_TOKEN:-}` when unset).
    fn admin_token(&self) -> Result<Option<String>, OptionsError> {
        let token = self.admin_token.clone().filter(|t| !t.is_empty());
        if let Some(t) = &token {
            ensure!(
                t.len() >= 16 && t.bytes().all(|b| b.is_ascii_graphic()),
                "admin_token must be at least 16 printable ASCII characters, without spaces"
            );
        }
        Ok(token)
    }

    /// The viewer folder given (checked to hold a built viewer), else the one found.
    fn viewer_dir(&self) -> Result<Option<PathBuf>, OptionsError> {
        Ok(match &self.viewer_dir {
            Some(d) => {
                ensure!(
                    is_viewer_dir(d),
                    "viewer_dir {}: no built viewer there (index.html and cesium/Cesium.js); build it with `make viewer`",
                    d.display()
                );
                Some(d.clone())
            }
            None => default_viewer_dir(),
        })
    }
}

/// Where the built viewer is looked for when `viewer_dir` is not set: beside the working
/// directory (a checkout), beside the binary (`target/{debug,release}/treeon` of a
/// checkout), and where the container image installs it.
pub fn default_viewer_dir() -> Option<PathBuf> {
    let mut candidates = vec![PathBuf::from("viewer/dist")];
    if let Ok(exe) = std::env::current_exe()
        && let Some(bin) = exe.parent()
    {
        candidates.push(bin.join("../../viewer/dist"));
        candidates.push(bin.join("../share/treeon/viewer"));
    }
    candidates.push(PathBuf::from("/usr/share/treeon/viewer"));
    candidates
        .into_iter()
        .find(|d| is_viewer_dir(d))
        .map(|d| d.canonicalize().unwrap_or(d))
}

/// A built viewer: `index.html` and Cesium beside it.
pub fn is_viewer_dir(dir: &Path) -> bool {
    dir.join("index.html").is_file() && dir.join("cesium/Cesium.js").is_file()
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        opts: ServeOptions,
    }

    fn write_config(dir: &Path) -> PathBuf {
        let p = dir.join("treeon.toml");
        std::fs::write(
            &p,
            r#"
listen = "127.0.0.1:9000"
data_dir = "state"
[[datasets]]
name = "wienerwald"
orthophoto = "ortho.tif"
dsm = "/data/dsm.tif"
dtm = "/data/dtm.tif"
max_zoom = 20
"#,
        )
        .unwrap();
        p
    }

    #[test]
    fn defaults() {
        let c = ServeOptions::default().resolve().unwrap();
        assert_eq!(c.listen, "127.0.0.1:8080".parse().unwrap());
        assert_eq!(c.data_dir, PathBuf::from("treeon-data"));
        assert!(c.datasets.is_empty());
        let cache = c.cache.unwrap();
        assert_eq!(cache.index, "sqlite:treeon-data/cache/index.sqlite");
        assert_eq!(cache.store, "treeon-data/cache/tiles");
        assert_eq!(c.http.max_age, 3600);
        assert_eq!(c.http.cors_origins, Some(vec![]), "any origin");
        assert_eq!(c.http.hot_cache_bytes, 256 << 20);
        assert!(c.http.fast_path);
        assert_eq!(c.observed_surface, 0.0);
        assert_eq!(c.load.max_queued, 64);
        assert!(c.load.max_concurrent >= 1);
        assert_eq!(c.conn, ConnConfig::default());
        assert_eq!(c.conn.header_timeout, std::time::Duration::from_secs(30));
        assert_eq!(c.admin_token, None);
        let empty = ServeOptions {
            admin_token: Some(String::new()),
            ..Default::default()
        };
        assert_eq!(empty.resolve().unwrap().admin_token, None, "empty = none");
    }

    #[test]
    fn observed_surface_out_of_range_is_refused() {
        for f in [-0.1, 10.5, f32::NAN] {
            let o = ServeOptions {
                observed_surface: Some(f),
                ..Default::default()
            };
            let e = o.resolve().unwrap_err().to_string();
            assert!(e.contains("observed_surface"), "{e}");
        }
    }

    #[test]
    fn cache_http_and_load_options() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("t.toml");
        std::fs::write(
            &p,
            r#"
cache_index = "off"
cache_store = "tiles"
cache_max_age = 60
cors_origins = ["https://a.example", "http://b.example:8080"]
max_concurrent_tiles = 1
max_queued_tiles = 0
hot_cache_mb = 0
fast_path = false
observed_surface = 0
request_timeout = 2.5
header_timeout = 0.5
max_connections = 64
admin_token = "0123456789abcdef0123"
"#,
        )
        .unwrap();
        let cli = Cli::try_parse_from(["t", "--config", p.to_str().unwrap()]).unwrap();
        let c = cli.opts.resolve().unwrap();
        assert_eq!(c.cache, None);
        assert_eq!(c.http.max_age, 60);
        assert_eq!(c.http.cors_origins.as_ref().unwrap().len(), 2);
        assert_eq!((c.load.max_concurrent, c.load.max_queued), (1, 0));
        assert_eq!(c.http.hot_cache_bytes, 0);
        assert!(!c.http.fast_path);
        assert_eq!(c.observed_surface, 0.0);
        assert_eq!(c.load.timeout, std::time::Duration::from_millis(2500));
        assert_eq!(c.conn.header_timeout, std::time::Duration::from_millis(500));
        assert_eq!(c.conn.max_connections, 64);
        assert_eq!(c.admin_token.as_deref(), Some("0123456789abcdef0123"));
        let cli = Cli::try_parse_from([
            "t",
            "--config",
            p.to_str().unwrap(),
            "--cache-index",
            "postgres://u@h/db",
            "--cors-origins",
            "none",
        ])
        .unwrap();
        let c = cli.opts.resolve().unwrap();
        let cache = c.cache.unwrap();
        assert_eq!(cache.index, "postgres://u@h/db");
        assert_eq!(cache.store, tmp.path().join("tiles").to_string_lossy());
        assert_eq!(c.http.cors_origins, None);
        let p2 = tmp.path().join("s.toml");
        std::fs::write(&p2, "cache_index = \"sqlite:state/index.sqlite\"\n").unwrap();
        let cli = Cli::try_parse_from(["t", "--config", p2.to_str().unwrap()]).unwrap();
        let index = cli.opts.resolve().unwrap().cache.unwrap().index;
        assert_eq!(
            index,
            format!("sqlite:{}", tmp.path().join("state/index.sqlite").display()),
            "relative to the file"
        );
        for bad in [
            "--cors-origins=a.example",
            "--admin-token=short",
            "--max-concurrent-tiles=0",
            "--request-timeout=0",
            "--request-timeout=nan",
            "--header-timeout=0",
            "--header-timeout=7200",
            "--max-connections=0",
        ] {
            let cli = Cli::try_parse_from(["t", bad]).unwrap();
            assert!(cli.opts.resolve().is_err(), "{bad}");
        }
    }

    #[test]
    fn file_then_flags_win() {
        let tmp = tempfile::tempdir().unwrap();
        let p = write_config(tmp.path());
        let cli = Cli::try_parse_from(["t", "--config", p.to_str().unwrap()]).unwrap();
        let c = cli.opts.resolve().unwrap();
        assert_eq!(c.listen, "127.0.0.1:9000".parse().unwrap());
        assert_eq!(c.data_dir, tmp.path().join("state"));
        assert_eq!(c.datasets.len(), 1);
        assert_eq!(c.datasets[0].orthophoto, tmp.path().join("ortho.tif"));
        assert_eq!(
            c.datasets[0].dsm.as_deref(),
            Some(Path::new("/data/dsm.tif"))
        );
        assert_eq!(c.datasets[0].max_zoom, 20);
        assert_eq!(c.datasets[0].min_zoom, 15);

        let cli = Cli::try_parse_from([
            "t",
            "--config",
            p.to_str().unwrap(),
            "--listen",
            "0.0.0.0:1234",
        ])
        .unwrap();
        assert_eq!(
            cli.opts.resolve().unwrap().listen,
            "0.0.0.0:1234".parse().unwrap()
        );
    }

    #[test]
    fn bad_files_are_errors_naming_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("bad.toml");
        std::fs::write(&p, "listen = 5\nunknown_key = 1\n").unwrap();
        let opts = ServeOptions {
            config: Some(p.clone()),
            ..Default::default()
        };
        let e = format!("{:#}", opts.resolve().unwrap_err());
        assert!(e.contains("bad.toml"), "{e}");
        let opts = ServeOptions {
            config: Some(tmp.path().join("none.toml")),
            ..Default::default()
        };
        assert!(format!("{:#}", opts.resolve().unwrap_err()).contains("none.toml"));
    }

    #[test]
    fn viewer_dirs_need_the_page_and_cesium() {
        let tmp = tempfile::tempdir().unwrap();
        assert!(!is_viewer_dir(tmp.path()));
        std::fs::write(tmp.path().join("index.html"), "<html>").unwrap();
        assert!(!is_viewer_dir(tmp.path()));
        std::fs::create_dir(tmp.path().join("cesium")).unwrap();
        std::fs::write(tmp.path().join("cesium/Cesium.js"), "").unwrap();
        assert!(is_viewer_dir(tmp.path()));
    }
}
