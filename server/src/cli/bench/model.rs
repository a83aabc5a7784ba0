//! `treeon bench model`: the network's per-tree latency and throughput, including the
//! post-processing, per configuration, backend and batch size, beside its counted FLOPs, the
//! fraction of this machine's measured matrix-product rate it achieves, and the peak memory.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::Context;
use treeon_model::network::{LoadedWeights, ModelConfig, Network, load_weights, matmul_gflops};
use treeon_model::{
    BackendChoice, InferenceParams, InferenceSettings, NetworkReconstructor, choose_device,
    fixtures,
};

/// What to measure.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchModelArgs {
    /// Network configurations by preset name (paper, reference, small, local, local-height,
    /// local-context, local-colour, tiny).
    #[arg(long, value_delimiter = ',', default_value = "small,paper")]
    pub presets: Vec<String>,
    /// Trained weights to measure as well (a folder with config.json + model.safetensors).
    #[arg(long)]
    pub weights: Vec<std::path::PathBuf>,
    /// Backends: cpu (burn flex) and/or wgpu.
    #[arg(long, value_delimiter = ',', default_value = "cpu")]
    pub backends: Vec<String>,
    /// Trees per forward pass; each run reconstructs one batch.
    #[arg(long, value_delimiter = ',', default_value = "1,16")]
    pub batches: Vec<usize>,
    /// Timed runs per row (the best counts); one untimed warm-up precedes them.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Crown radius of the benchmark trees (domes 2.5 × as tall), metres.
    #[arg(long, default_value_t = 5.0)]
    pub radius_m: f32,
    /// The spread's crown fit, TARGET,LOWEST (0: off) [default: the weights folder's
    /// inference.json, else the engine's], to time
    /// what it costs.
    #[arg(long, value_delimiter = ',')]
    pub crown_cover: Option<Vec<f32>>,
    /// Queries under the measured surface per tree: N spread over the crown's cells, up
    /// to DEPTH_M metres under each cell's height (N,DEPTH_M; 0: none) [default: the weights
    /// folder's inference.json, else the engine's], to time what they cost.
    #[arg(long, value_delimiter = ',')]
    pub surface_queries: Option<Vec<f32>>,
    /// Queries along the stem per tree: N in a cylinder of RADIUS_M about the crown's
    /// centre, and each 0.5 m under the cloud's lowest point keeps its most probable ones
    /// (N,RADIUS_M; 0: none) [default: the weights
    /// folder's inference.json, else the engine's], to time what they cost.
    #[arg(long, value_delimiter = ',')]
    pub stem_queries: Option<Vec<f32>>,
    /// Ask the network only in query cells that can hold a point the height envelope
    /// admits (true/false) [default: the weights folder's inference.json, else the
    /// engine's], to time what it saves.
    #[arg(long)]
    pub envelope_queries: Option<bool>,
    /// Draw the bare trunk under the crown as a straight trunk (true/false) [default: the
    /// weights folder's inference.json, else the engine's], to time what it costs.
    #[arg(long)]
    pub trunk: Option<bool>,
    /// Average the network's answers over this many views of each tree, turned and
    /// mirrored about the vertical (1, 2, 4 or 8; 1: the tree as it is) [default: the weights
    /// folder's inference.json, else the engine's].
    #[arg(long)]
    pub symmetries: Option<usize>,
}

/// One measured row.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub network: String,
    pub backend: String,
    pub batch: usize,
    pub ms_per_tree: f64,
    pub network_ms_per_tree: f64,
    pub post_ms_per_tree: f64,
    pub trees_per_s: f64,
    pub gflop_per_tree: f64,
    pub achieved_gflops: f64,
    pub matmul_fraction: f64,
    pub points_per_tree: usize,
    pub peak_rss_mib: Option<f64>,
}

/// The process's peak resident set since the last [`reset_peak_rss`], MiB (Linux).
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// Resets the peak resident set to the current one (Linux ≥ 4.0: `clear_refs` value 5).
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// A network to measure: its label, configuration and weights (none: untrained).
type Candidate = (String, ModelConfig, Option<std::path::PathBuf>);

/// The presets and weights asked for.
fn candidates(args: &BenchModelArgs) -> anyhow::Result<Vec<Candidate>> {
    let mut networks = Vec::new();
    for p in &args.presets {
        let c = ModelConfig::preset(p).with_context(|| {
            format!(
                "unknown preset {p:?} (known: {})",
                ModelConfig::PRESETS.join(", ")
            )
        })?;
        networks.push((p.clone(), c, None));
    }
    for w in &args.weights {
        let c = load_weights(w, &choose_device(BackendChoice::Cpu)?.0)
            .with_context(|| format!("loading {}", w.display()))?;
        networks.push((
            format!("{} ({})", w.display(), c.version),
            c.config,
            Some(w.clone()),
        ));
    }
    Ok(networks)
}

/// Runs the benchmark and returns a Markdown report.
pub fn run(args: &BenchModelArgs) -> anyhow::Result<String> {
    let networks = candidates(args)?;
    let mut out = String::new();
    let mut rows = Vec::new();
    for backend in &args.backends {
        let choice = match backend.as_str() {
            "cpu" => BackendChoice::Cpu,
            "wgpu" => BackendChoice::Wgpu,
            other => anyhow::bail!("unknown backend {other:?} (cpu or wgpu)"),
        };
        let (device, label) = choose_device(choice)?;
        let rate = matmul_gflops(&device, 1024, 5);
        writeln!(
            out,
            "backend {backend}: {label}; 1024² f32 matmul {rate:.1} GFLOP/s"
        )?;
        eprintln!("backend {backend}: {label}; matmul {rate:.1} GFLOP/s");
        for (name, config, weights) in &networks {
            let mut engine = match weights {
                Some(w) => NetworkReconstructor::load(w, device.clone(), label.clone())?,
                None => NetworkReconstructor::new(
                    LoadedWeights {
                        network: Network::new(config, &device),
                        config: config.clone(),
                        version: "untrained".into(),
                    },
                    device.clone(),
                    label.clone(),
                ),
            };
            let flags = InferenceSettings {
                crown_cover: args.crown_cover.clone(),
                surface_queries: args.surface_queries.clone(),
                stem_queries: args.stem_queries.clone(),
                envelope_queries: args.envelope_queries,
                trunk: args.trunk,
                symmetries: args.symmetries,
                ..Default::default()
            };
            let params = flags
                .apply(engine.params())
                .map_err(|e| anyhow::anyhow!(e.as_flag()))?;
            engine.set_params(params);
            let flops = engine.flops();
            for &batch in &args.batches {
                let (n, secs, timings, points, peak) = measure(&mut engine, batch, args)?;
                // The queries the network answered (cells outside the envelope are not asked).
                let queries = (timings.queries as f64 / timings.trees.max(1) as f64).round();
                let gflop = flops.per_tree(queries as usize) as f64 / 1e9;
                let row = Row {
                    network: name.clone(),
                    backend: backend.clone(),
                    batch,
                    ms_per_tree: secs * 1e3 / n,
                    network_ms_per_tree: timings.network_s * 1e3 / n,
                    post_ms_per_tree: timings.post_s * 1e3 / n,
                    trees_per_s: n / secs,
                    gflop_per_tree: gflop,
                    achieved_gflops: gflop * n / timings.network_s.max(1e-12),
                    matmul_fraction: gflop * n / timings.network_s.max(1e-12) / rate,
                    points_per_tree: points / n as usize,
                    peak_rss_mib: peak,
                };
                eprintln!("{row:?}");
                rows.push(row);
            }
        }
    }
    writeln!(out)?;
    table(&mut out, &rows)?;
    Ok(out)
}

/// The best of `args.runs` reconstructions of a batch of `batch` dome trees (after a
/// warm-up): trees, seconds, the timings, points, and the peak RSS during the runs.
fn measure(
    engine: &mut NetworkReconstructor,
    batch: usize,
    args: &BenchModelArgs,
) -> anyhow::Result<(f64, f64, treeon_model::InferenceTimings, usize, Option<f64>)> {
    engine.set_params(InferenceParams {
        batch: batch.max(1),
        ..engine.params().clone()
    });
    let trees: Vec<_> = (0..batch.max(1) as u64)
        .map(|i| fixtures::dome_tree(i + 1, args.radius_m))
        .collect();
    engine.reconstruct_timed(&trees)?; // warm-up
    let reset = reset_peak_rss();
    let mut best: Option<(f64, treeon_model::InferenceTimings, usize)> = None;
    for _ in 0..args.runs.max(1) {
        let t = Instant::now();
        let (clouds, timings) = engine.reconstruct_timed(&trees)?;
        let secs = t.elapsed().as_secs_f64();
        let points = clouds.iter().map(|c| c.len()).sum::<usize>();
        if best.as_ref().is_none_or(|b| secs < b.0) {
            best = Some((secs, timings, points));
        }
    }
    let (secs, timings, points) = best.expect("at least one run");
    let peak = if reset { peak_rss_mib() } else { None };
    Ok((trees.len() as f64, secs, timings, points, peak))
}

/// The report's table and what its columns count.
fn table(out: &mut String, rows: &[Row]) -> std::fmt::Result {
    writeln!(
        out,
        "| network | backend | batch | ms/tree | network ms | post ms | trees/s | GFLOP/tree | GFLOP/s | of matmul | points/tree | peak RSS MiB |"
    )?;
    writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|---|")?;
    for r in rows {
        writeln!(
            out,
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.1} | {:.0} % | {} | {} |",
            r.network,
            r.backend,
            r.batch,
            r.ms_per_tree,
            r.network_ms_per_tree,
            r.post_ms_per_tree,
            r.trees_per_s,
            r.gflop_per_tree,
            r.achieved_gflops,
            100.0 * r.matmul_fraction,
            r.points_per_tree,
            r.peak_rss_mib
                .map_or("n/a".to_string(), |m| format!("{m:.0}")),
        )?;
    }
    writeln!(
        out,
        "\nms/tree includes the post-processing (top-K, densification, trunk, colours); \
         GFLOP/tree counts the queries the network answered; GFLOP/s and the matmul \
         fraction count the network's time only. Peak RSS is the \
         process's peak during the timed runs of that row (it includes the weights and the \
         runtime)."
    )
}
