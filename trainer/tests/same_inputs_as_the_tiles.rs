//! The network must see real trees the way it saw synthetic ones: the generator's crop
//! rule and the tile pipeline's must agree (both centre on the apex).

use treeon_model::InputSpec;
use treeon_synth::sample::{Footprint, SampleSpec};

#[test]
fn crop_footprints_agree() {
    let spec = InputSpec::default();
    let Footprint::Scaled { .. } = SampleSpec::default().footprint else {
        panic!("the default footprint must be the scaled rule the tiles use");
    };
    for r in [0.5f32, 1.0, 2.0, 4.7, 9.0, 15.0] {
        let synth = SampleSpec::default().footprint.side_m(r as f64);
        let tiles = 2.0 * spec.half_extent_m(r) as f64;
        assert!(
            (synth - tiles).abs() < 1e-4,
            "crown radius {r}: synth {synth} m, tiles {tiles} m"
        );
    }
}
