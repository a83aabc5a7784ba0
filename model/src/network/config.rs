//! The network's hyper-parameters, saved as JSON beside the weights.

use serde::{Deserialize, Serialize};

/// Shapes of the TreeON network. [`ModelConfig::paper`] is the paper's configuration,
/// [`ModelConfig::reference`] the authors' code, [`ModelConfig::small`] one that trains on
/// this project's 2-core CPU budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Side of the orthophoto crop fed to the image encoder, pixels.
    pub image_px: usize,
    /// ResNet-18 stem width (64 in ResNet-18; stages use 1, 2, 4, 8 × this).
    pub resnet_width: usize,
    /// Width of each encoder's latent (1024 in the paper; the fused latent is twice this).
    pub latent: usize,
    /// PointNet widths before the latent (64, 128 in the paper).
    pub pointnet: Vec<usize>,
    /// DSM points per tree.
    pub dsm_points: usize,
    /// Fourier bands of the query encoding (paper 25 → 153-d, reference code 8 → 51-d).
    pub fourier_bands: usize,
    /// Widths of the decoder's fully connected layers (six in the paper).
    pub decoder: Vec<usize>,
    /// Widths of the refinement module's hidden layers.
    pub refine: Vec<usize>,
    pub dropout: f64,
    pub leaky_slope: f64,
    /// Local conditioning: each query also gets the crown's surface height at its (x, y),
    /// its depth below it, the crown mask and the signed distance to the outline
    /// ([`crate::local`]). Off in the paper's network.
    #[serde(default)]
    pub height_features: bool,
    /// Local conditioning: each query also gets the image encoder's first-stage feature map
    /// (stride 4) and the image, sampled bilinearly at its ground position. Off in the
    /// paper's network.
    #[serde(default)]
    pub pixel_features: bool,
    /// With the height features, the crown surface's shape around each query: rings of
    /// neighbours' heights and the distance to the apex ([`crate::local::CONTEXT_FEATURES`]).
    #[serde(default)]
    pub height_context: bool,
    /// Width of a hidden layer in the colour head, added to its linear map (0: the linear
    /// map alone, the paper's head). The linear head coloured bark as foliage: it cannot
    /// tell a trunk from the leaves around it in the decoder's features
    /// (docs/evaluation.md, "Trunks the colour of bark").
    #[serde(default)]
    pub colour_hidden: usize,
}

impl ModelConfig {
    /// The paper's network (§3.2): 224 px, ResNet-18, 1024-d latents, 25 bands.
    pub fn paper() -> Self {
        Self {
            image_px: 224,
            resnet_width: 64,
            latent: 1024,
            pointnet: vec![64, 128],
            dsm_points: 6000,
            fourier_bands: 25,
            decoder: vec![512, 512, 256, 256, 128, 64],
            refine: vec![64, 32],
            dropout: 0.3,
            leaky_slope: 0.01,
            height_features: false,
            pixel_features: false,
            height_context: false,
            colour_hidden: 0,
        }
    }

    /// The authors' code: as the paper but 8 Fourier bands and 2500 DSM points.
    pub fn reference() -> Self {
        Self {
            fourier_bands: 8,
            dsm_points: 2500,
            ..Self::paper()
        }
    }

    /// A network small enough to train on a 2-core CPU: 64 px crops, a quarter-width
    /// ResNet-18, 128-d latents, 8 bands.
    pub fn small() -> Self {
        Self {
            image_px: 64,
            resnet_width: 16,
            latent: 128,
            pointnet: vec![32, 64],
            dsm_points: 1024,
            fourier_bands: 8,
            decoder: vec![128, 128, 96, 96, 64, 32],
            refine: vec![32, 16],
            dropout: 0.1,
            leaky_slope: 0.01,
            height_features: false,
            pixel_features: false,
            height_context: false,
            colour_hidden: 0,
        }
    }

    /// `small` with local conditioning: height-aligned and pixel-aligned features per query
    /// (issue 15), on 96 px crops (the synthetic orthophotos' own resolution at 0.3 m), so
    /// the stride-4 map has 24 × 24 cells.
    pub fn local() -> Self {
        Self {
            image_px: 96,
            height_features: true,
            pixel_features: true,
            ..Self::small()
        }
    }

    /// `local` without the pixel-aligned features: the height features carry the gain of
    /// local conditioning (docs/evaluation.md, the ablation) at less cost per query.
    pub fn local_height() -> Self {
        Self {
            pixel_features: false,
            ..Self::local()
        }
    }

    /// `local` with the crown surface's shape around each query added to its height
    /// features; `--init` grows it from `local` weights (the new inputs start at zero).
    pub fn local_context() -> Self {
        Self {
            height_context: true,
            ..Self::local()
        }
    }

    /// `local-context` with a hidden layer of 32 in the colour head; `--init` grows it from
    /// `local` weights (the new inputs and the new layer's output start at zero), `fit
    /// --colour-only` trains the colour head alone. The context gives the colour head the
    /// query's distance to the apex's column, where a trunk stands: from the Fourier
    /// features alone, which are separable in x and y, the head drew bark along a cross
    /// through the crown (docs/evaluation.md, "Trunks the colour of bark").
    pub fn local_colour() -> Self {
        Self {
            colour_hidden: 32,
            ..Self::local_context()
        }
    }

    /// The smallest sensible network: for tests and smoke checks, not for trees.
    pub fn tiny() -> Self {
        Self {
            image_px: 32,
            resnet_width: 4,
            latent: 16,
            pointnet: vec![8],
            dsm_points: 64,
            fourier_bands: 2,
            decoder: vec![16, 16, 8],
            refine: vec![8],
            dropout: 0.0,
            leaky_slope: 0.01,
            height_features: false,
            pixel_features: false,
            height_context: false,
            colour_hidden: 0,
        }
    }

    /// `tiny` with the height- and pixel-aligned features: smoke tests of the local path.
    pub fn tiny_local() -> Self {
        Self {
            height_features: true,
            pixel_features: true,
            ..Self::tiny()
        }
    }

    /// The named configurations, for command lines.
    pub const PRESETS: [&'static str; 8] = [
        "paper",
        "reference",
        "small",
        "local",
        "local-height",
        "local-context",
        "local-colour",
        "tiny",
    ];

    /// The configuration called `name` (one of [`ModelConfig::PRESETS`]).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "reference" => Some(Self::reference()),
            "small" => Some(Self::small()),
            "local" => Some(Self::local()),
            "local-height" => Some(Self::local_height()),
            "local-context" => Some(Self::local_context()),
            "local-colour" => Some(Self::local_colour()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Width of the Fourier encoding of a query point: 3 + 6 × bands.
    pub fn query_dims(&self) -> usize {
        3 + 6 * self.fourier_bands
    }

    /// Side of the pixel map the pixel-aligned features are sampled from (stride 4).
    pub fn pixel_map_side(&self) -> usize {
        self.image_px / 4
    }

    /// Width of the per-query height features (0 without them).
    pub fn height_dims(&self) -> usize {
        usize::from(self.height_features) * crate::local::height_dims(self.height_context)
    }

    /// Width of the per-query local inputs: the height features, and the first stage's
    /// channels plus RGB for the pixel features.
    pub fn local_dims(&self) -> usize {
        self.height_dims() + usize::from(self.pixel_features) * (self.resnet_width + 3)
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.height_context && !self.height_features {
            return Err("height_context needs height_features".into());
        }
        if self.pixel_features && !self.image_px.is_multiple_of(8) {
            return Err(format!(
                "image_px {} must be a multiple of 8 for pixel features",
                self.image_px
            ));
        }
        if self.image_px < 32 || self.image_px > 1024 {
            return Err(format!("image_px {} must be 32–1024", self.image_px));
        }
        if self.resnet_width == 0 || self.latent == 0 || self.dsm_points == 0 {
            return Err("resnet_width, latent and dsm_points must be positive".into());
        }
        if self.decoder.is_empty()
            || self.refine.is_empty()
            || self.decoder.contains(&0)
            || self.refine.contains(&0)
        {
            return Err("decoder and refine need at least one positive width".into());
        }
        if self.pointnet.contains(&0) {
            return Err("pointnet widths must be positive".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} must be in [0, 1)", self.dropout));
        }
        Ok(())
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self::small()
    }
}
