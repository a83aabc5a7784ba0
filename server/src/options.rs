//! One options struct, fed by flags, `TREEON_*` environment variables and an optional TOML
//! file, in that order of precedence (as meilisearch does).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, ValueEnum};
use serde::Deserialize;
use treeon_tiles::DatasetConfig;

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

    /// Folder with the trained network (`config.json` + `model.safetensors`); without it
    /// the geometric stand-in serves.
    #[arg(long, env = "TREEON_MODEL", value_name = "DIR")]
    pub model: Option<PathBuf>,

    /// Compute backend for the network [default: auto = wgpu on a real GPU, else CPU].
    #[arg(long, env = "TREEON_BACKEND", value_enum)]
    pub backend: Option<Backend>,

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

/// The options after merging flags, environment, file and defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub listen: SocketAddr,
    pub data_dir: PathBuf,
    pub log_format: LogFormat,
    pub datasets: Vec<DatasetConfig>,
    pub model: Option<PathBuf>,
    pub backend: Backend,
}

impl ServeOptions {
    fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config file {}", path.display()))?;
        let mut opts: ServeOptions =
            toml::from_str(&text).with_context(|| format!("config file {}", path.display()))?;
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
        for dir in [&mut opts.data_dir, &mut opts.model].into_iter().flatten() {
            fix(dir);
        }
        Ok(opts)
    }

    /// Flags and environment (already in `self`, parsed by clap) win over the file, which
    /// wins over the defaults.
    pub fn resolve(self) -> anyhow::Result<Config> {
        let file = match &self.config {
            Some(p) => Self::from_file(p)?,
            None => ServeOptions::default(),
        };
        Ok(Config {
            listen: self
                .listen
                .or(file.listen)
                .unwrap_or_else(|| ([127, 0, 0, 1], 8080).into()),
            data_dir: self
                .data_dir
                .or(file.data_dir)
                .unwrap_or_else(|| PathBuf::from("treeon-data")),
            log_format: self.log_format.or(file.log_format).unwrap_or_default(),
            datasets: file.datasets,
            model: self.model.or(file.model),
            backend: self.backend.or(file.backend).unwrap_or_default(),
        })
    }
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
}
