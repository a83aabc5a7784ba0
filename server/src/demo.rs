//! The embedded demo region: a deterministic synthetic landscape near Mistelbach (Lower
//! Austria, EPSG:31287) made on first start into the data dir and reused after.

use std::path::Path;

use treeon_synth::{GENERATOR_VERSION, GeneratedRegion, RegionSpec, SynthError, generate_region};
use treeon_tiles::DatasetConfig;

/// Name of the demo dataset.
pub const DEMO_NAME: &str = "demo";

/// Makes (or reuses) the demo region under `data_dir` and returns its dataset entry.
pub fn ensure(data_dir: &Path) -> Result<(DatasetConfig, GeneratedRegion), SynthError> {
    let spec = RegionSpec::demo();
    // The generator version is in the name: a newer treeon makes its own demo beside an
    // older one instead of refusing the old folder.
    let dir = data_dir.join(format!(
        "demo-region-v{GENERATOR_VERSION}-seed{}",
        spec.seed
    ));
    let region = generate_region(&spec, &dir)?;
    let config = DatasetConfig::new(DEMO_NAME, &region.orthophoto, &region.dsm, &region.dtm);
    Ok((config, region))
}
