//! Weights on disk: `model.safetensors` (burn's store) beside `config.json`. The model
//! version is a content hash of both, so every cache key changes when either does.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use sha2::{Digest, Sha256};
use thiserror::Error;

use super::{ModelConfig, Network};

pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const CONFIG_FILE: &str = "config.json";

/// Why weights could not be saved or loaded.
#[derive(Debug, Error)]
pub enum WeightsError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid model config: {problem}")]
    Config { path: PathBuf, problem: String },
    #[error("{path}: the weights do not match {config}: {problem}")]
    Mismatch {
        path: PathBuf,
        config: PathBuf,
        problem: String,
    },
    #[error("{path}: {problem}")]
    Store { path: PathBuf, problem: String },
    #[error("{path}: invalid inference settings: {problem}")]
    Settings { path: PathBuf, problem: String },
}

/// A network with its configuration and version.
#[derive(Debug)]
pub struct LoadedWeights {
    pub network: Network,
    pub config: ModelConfig,
    /// 16 hex digits of SHA-256 over the config JSON and the weights file.
    pub version: String,
}

fn version_of(config_json: &[u8], weights: &[u8]) -> String {
    let mut h = Sha256::new();
    h.update((config_json.len() as u64).to_le_bytes());
    h.update(config_json);
    h.update(weights);
    h.finalize()
        .iter()
        .take(8)
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Writes `config.json` and `model.safetensors` into `dir` (created); returns the version.
pub fn save_weights(
    network: &Network,
    config: &ModelConfig,
    dir: &Path,
) -> Result<String, WeightsError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| WeightsError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let cfg_path = dir.join(CONFIG_FILE);
    let json = serde_json::to_vec_pretty(config).expect("a config serialises");
    std::fs::write(&cfg_path, &json).map_err(io(&cfg_path))?;
    let path = dir.join(WEIGHTS_FILE);
    let mut store = SafetensorsStore::from_file(&path).overwrite(true);
    network
        .save_into(&mut store)
        .map_err(|e| WeightsError::Store {
            path: path.clone(),
            problem: e.to_string(),
        })?;
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    Ok(version_of(&json, &bytes))
}

/// Loads `dir`'s config and weights onto `device`. A weights file that does not match its
/// config (missing, extra or differently shaped tensors) is refused.
pub fn load_weights(dir: &Path, device: &Device) -> Result<LoadedWeights, WeightsError> {
    let cfg_path = dir.join(CONFIG_FILE);
    let path = dir.join(WEIGHTS_FILE);
    let json = std::fs::read(&cfg_path).map_err(|source| WeightsError::Io {
        path: cfg_path.clone(),
        source,
    })?;
    let config: ModelConfig = serde_json::from_slice(&json).map_err(|e| WeightsError::Config {
        path: cfg_path.clone(),
        problem: e.to_string(),
    })?;
    config.validate().map_err(|problem| WeightsError::Config {
        path: cfg_path.clone(),
        problem,
    })?;
    let bytes = std::fs::read(&path).map_err(|source| WeightsError::Io {
        path: path.clone(),
        source,
    })?;
    let mut network = Network::new(&config, device);
    let mut store = SafetensorsStore::from_bytes(Some(bytes.clone()));
    let mismatch = |problem: String| WeightsError::Mismatch {
        path: path.clone(),
        config: cfg_path.clone(),
        problem,
    };
    let result = network
        .load_from(&mut store)
        .map_err(|e| mismatch(e.to_string()))?;
    if !result.errors.is_empty() || !result.missing.is_empty() || !result.unused.is_empty() {
        return Err(mismatch(format!(
            "{} errors ({}), {} tensors missing ({}), {} unknown ({})",
            result.errors.len(),
            result
                .errors
                .iter()
                .take(3)
                .map(|e| e.to_string())
                .collect::<Vec<_>>()
                .join("; "),
            result.missing.len(),
            result
                .missing
                .iter()
                .take(3)
                .map(|m| m.0.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            result.unused.len(),
            result
                .unused
                .iter()
                .take(3)
                .map(String::as_str)
                .collect::<Vec<_>>()
                .join(", "),
        )));
    }
    Ok(LoadedWeights {
        network,
        config,
        version: version_of(&json, &bytes),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> ModelConfig {
        ModelConfig {
            decoder: vec![16, 8],
            ..ModelConfig::tiny()
        }
    }

    #[test]
    fn round_trip_same_outputs_same_version() {
        let device = Device::flex();
        let tmp = tempfile::tempdir().unwrap();
        let net = Network::new(&tiny(), &device);
        let v1 = save_weights(&net, &tiny(), tmp.path()).unwrap();
        let loaded = load_weights(tmp.path(), &device).unwrap();
        assert_eq!(loaded.version, v1);
        assert_eq!(loaded.config, tiny());
        let u = |s: [usize; 3]| {
            Tensor::<3>::random(s, burn::tensor::Distribution::Uniform(0.0, 1.0), &device)
        };
        let img = Tensor::<4>::random(
            [1, 3, 32, 32],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &device,
        );
        let (d, q) = (u([1, 50, 3]), u([1, 30, 3]));
        let a = net
            .forward(img.clone(), d.clone(), q.clone())
            .logits
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let b = loaded
            .network
            .forward(img, d, q)
            .logits
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(a, b);
        // Other weights, other version.
        let other = Network::new(&tiny(), &device);
        let tmp2 = tempfile::tempdir().unwrap();
        assert_ne!(save_weights(&other, &tiny(), tmp2.path()).unwrap(), v1);
    }

    #[test]
    fn weights_that_do_not_match_their_config_are_refused() {
        let device = Device::flex();
        let tmp = tempfile::tempdir().unwrap();
        save_weights(&Network::new(&tiny(), &device), &tiny(), tmp.path()).unwrap();
        // Someone edits the config: a wider latent.
        let wider = ModelConfig {
            latent: 24,
            ..tiny()
        };
        std::fs::write(
            tmp.path().join(CONFIG_FILE),
            serde_json::to_vec(&wider).unwrap(),
        )
        .unwrap();
        let e = load_weights(tmp.path(), &device).unwrap_err();
        assert!(matches!(e, WeightsError::Mismatch { .. }), "{e}");
        assert!(e.to_string().contains("model.safetensors"), "{e}");
        // A deeper decoder: tensors missing.
        let deeper = ModelConfig {
            decoder: vec![16, 8, 8],
            ..tiny()
        };
        std::fs::write(
            tmp.path().join(CONFIG_FILE),
            serde_json::to_vec(&deeper).unwrap(),
        )
        .unwrap();
        assert!(matches!(
            load_weights(tmp.path(), &device).unwrap_err(),
            WeightsError::Mismatch { .. }
        ));
        // A broken config names its file.
        std::fs::write(tmp.path().join(CONFIG_FILE), b"{").unwrap();
        assert!(
            load_weights(tmp.path(), &device)
                .unwrap_err()
                .to_string()
                .contains("config.json")
        );
    }
}
