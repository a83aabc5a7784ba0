//! `treeon segmentation-eval` and `treeon quality-eval`: the measurements behind
//! docs/segmentation.md and docs/evaluation.md, each printing a Markdown report.

pub mod quality;
pub mod segmentation;
