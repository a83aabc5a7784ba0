//! `treeon purge`: removes tile cache entries, on the configured cache or through a
//! running server.

use anyhow::Context;
use treeon_server::ServeOptions;
use treeon_server::routes::admin::PurgeRequest;
use treeon_server::seed::parse_zooms;

use super::setup::{init_logging, open_cache};
use treeon_server::LogFormat;

#[derive(clap::Args)]
pub struct PurgeArgs {
    /// Every entry.
    #[arg(long, conflicts_with_all = ["dataset", "bbox", "zoom"])]
    all: bool,
    /// Only this dataset's entries (every data and model version).
    #[arg(long)]
    dataset: Option<String>,
    /// Only tiles overlapping this WGS84 box.
    #[arg(
        long,
        value_name = "W,S,E,N",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    bbox: Option<Vec<f64>>,
    /// Zoom range of --bbox, `MIN..MAX` or `Z` [default: 0..30].
    #[arg(long, value_name = "MIN..MAX", requires = "bbox")]
    zoom: Option<String>,
    /// A running server's URL: purge through its POST /admin/purge with the admin token,
    /// instead of opening the cache here.
    #[arg(long, value_name = "URL")]
    server: Option<String>,
    /// The same options as `treeon serve` (the cache location, the admin token, …).
    #[command(flatten)]
    serve: ServeOptions,
}

pub fn run(args: PurgeArgs) -> anyhow::Result<()> {
    init_logging(LogFormat::Text);
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(purge(args))
}

/// `treeon purge`: directly on the configured cache, or through a running server's
/// `POST /admin/purge` with the admin token.
async fn purge(args: PurgeArgs) -> anyhow::Result<()> {
    let mut request = PurgeRequest {
        all: args.all,
        dataset: args.dataset.clone(),
        bbox: None,
        min_zoom: None,
        max_zoom: None,
    };
    if let Some(b) = &args.bbox {
        anyhow::ensure!(b.len() == 4, "--bbox takes W,S,E,N");
        request.bbox = Some([b[0], b[1], b[2], b[3]]);
    }
    if let Some(z) = &args.zoom {
        let zooms = parse_zooms(z).map_err(anyhow::Error::msg)?;
        request.min_zoom = Some(*zooms.start());
        request.max_zoom = Some(*zooms.end());
    }
    let config = args.serve.resolve()?;
    let purge = request
        .to_purge(&request.leaf_zooms(&config.datasets))
        .map_err(anyhow::Error::msg)?;
    let n = match &args.server {
        Some(url) => {
            let token = config.admin_token.context(
                "--server needs the admin token (--admin-token, TREEON_ADMIN_TOKEN or admin_token)",
            )?;
            let url = format!("{}/admin/purge", url.trim_end_matches('/'));
            let resp = reqwest::Client::new()
                .post(&url)
                .bearer_auth(token)
                .json(&serde_json::to_value(&request)?)
                .send()
                .await
                .with_context(|| format!("POST {url}"))?;
            let status = resp.status();
            let body: serde_json::Value = resp
                .json()
                .await
                .with_context(|| format!("POST {url}: reading the answer"))?;
            anyhow::ensure!(status.is_success(), "POST {url}: {status}: {body}");
            body["purged"].as_u64().context("answer without purged")?
        }
        None => {
            let loc = config
                .cache
                .context("cache_index = off: there is no cache to purge")?;
            open_cache(&loc).await?.purge(&purge).await?
        }
    };
    println!("purged {n} cache entries");
    Ok(())
}
