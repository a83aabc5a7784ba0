//! `GET /` and `GET /viewer/{*path}`: the CesiumJS map viewer built from `viewer/` (`npm
//! ci` and `node build.mjs` at build time: Cesium's `Build/Cesium` plus the page, with
//! `.br` / `.gz` siblings of the text files), served from disk (`viewer_dir`). Entity tags
//! come from each file's path, size and modification time; the page revalidates on every
//! load (`no-cache`), the assets follow `cache_max_age`.

use std::path::{Path as FsPath, PathBuf};

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, get};
use sha2::{Digest, Sha256};
use tower::ServiceExt;
use tower_http::services::ServeDir;

use crate::error::{ApiError, ErrorCode};
use crate::http;
use crate::state::SharedState;

pub(crate) fn routes() -> Vec<(&'static str, MethodRouter<SharedState>)> {
    vec![("/", get(index)), ("/viewer/{*path}", get(asset))]
}

async fn index(State(state): State<SharedState>, req: Request) -> Result<Response, ApiError> {
    serve_file(&state, "/index.html", req).await
}

async fn asset(State(state): State<SharedState>, req: Request) -> Result<Response, ApiError> {
    let path = req
        .uri()
        .path()
        .strip_prefix("/viewer")
        .unwrap_or("/")
        .to_owned();
    serve_file(&state, &path, req).await
}

/// A file of the built viewer, through `ServeDir` (precompressed `.br` / `.gz` siblings,
/// ranges, `If-Modified-Since`), with an entity tag and `Cache-Control`.
async fn serve_file(
    state: &SharedState,
    path: &str,
    mut req: Request,
) -> Result<Response, ApiError> {
    let dir = state.viewer_dir.as_ref().ok_or_else(|| {
        ApiError::not_found(
            ErrorCode::ViewerNotInstalled,
            "the map viewer is not built: run `make viewer` (npm ci and node build.mjs in viewer/) or set viewer_dir",
        )
    })?;
    let uri = path.parse().map_err(|_| {
        ApiError::bad_request(
            ErrorCode::InvalidPath,
            format!("{path:?} is not a valid path"),
        )
    })?;
    let absent = || ApiError::not_found(ErrorCode::FileNotFound, format!("no viewer file {path}"));
    let (root, wanted) = (dir.clone(), path.to_owned());
    let inside = tokio::task::spawn_blocking(move || confined(&root, &wanted))
        .await
        .unwrap_or(false);
    if !inside {
        // A link that leads out of the folder (or to something other than a file) is
        // answered as if absent: nothing says what it points at.
        return Err(absent());
    }
    *req.uri_mut() = uri;
    let served = ServeDir::new(dir)
        .precompressed_br()
        .precompressed_gzip()
        .append_index_html_on_directories(false)
        .oneshot(req)
        .await;
    let resp = match served {
        Ok(r) => r.map(Body::new),
        Err(never) => match never {},
    };
    match resp.status() {
        StatusCode::NOT_FOUND => Err(absent()),
        StatusCode::RANGE_NOT_SATISFIABLE => {
            let mut err = ApiError::new(
                StatusCode::RANGE_NOT_SATISFIABLE,
                ErrorCode::RangeNotSatisfiable,
                format!("the requested range is outside viewer file {path}"),
            )
            .into_response();
            if let Some(range) = resp.headers().get(header::CONTENT_RANGE) {
                err.headers_mut()
                    .insert(header::CONTENT_RANGE, range.clone());
            }
            Ok(err)
        }
        StatusCode::OK | StatusCode::PARTIAL_CONTENT => Ok(with_validators(state, path, resp)),
        _ => Ok(resp),
    }
}

/// The file's entity tag (from its path, size and modification time) and
/// `Cache-Control`: the page revalidates on every load, the assets follow `cache_max_age`.
fn with_validators(state: &SharedState, path: &str, mut resp: Response) -> Response {
    let h = resp.headers();
    let stamp = [header::LAST_MODIFIED, header::CONTENT_LENGTH].map(|n| {
        h.get(n)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_owned()
    });
    let mut hash = Sha256::new();
    for part in [path, &stamp[0], &stamp[1]] {
        hash.update((part.len() as u64).to_le_bytes());
        hash.update(part.as_bytes());
    }
    let tag = format!("\"{}\"", &format!("{:x}", hash.finalize())[..32]);
    let h = resp.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&tag) {
        h.insert(header::ETAG, v);
    }
    let cache = if path == "/index.html" {
        // The page names the assets: always revalidated, so a new build shows at once.
        HeaderValue::from_static("no-cache")
    } else {
        http::cache_control(state.http.max_age)
    };
    h.insert(header::CACHE_CONTROL, cache);
    // The body depends on Accept-Encoding whenever a precompressed sibling exists.
    h.append(header::VARY, HeaderValue::from_static("accept-encoding"));
    resp
}

/// Whether the file `path` (a URL path, percent-encoded) names under the canonical folder
/// `dir`, and the precompressed siblings `ServeDir` may send instead, are regular files
/// inside `dir` once every link is resolved. Absent siblings are fine; an absent file is
/// left to `ServeDir` (404).
fn confined(dir: &FsPath, path: &str) -> bool {
    let Ok(decoded) = percent_encoding::percent_decode_str(path).decode_utf8() else {
        return false;
    };
    let rel = FsPath::new(decoded.trim_start_matches('/'));
    if !rel
        .components()
        .all(|c| matches!(c, std::path::Component::Normal(_)))
    {
        return false;
    }
    let file = dir.join(rel);
    let sibling = |ext: &str| {
        let mut name = file.clone().into_os_string();
        name.push(ext);
        PathBuf::from(name)
    };
    [file.clone(), sibling(".br"), sibling(".gz")]
        .iter()
        .all(|p| match p.symlink_metadata() {
            Err(_) => true,
            Ok(_) => p
                .canonicalize()
                .is_ok_and(|real| real.starts_with(dir) && real.is_file()),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Links are followed only where they stay inside the folder and end at a file; the
    /// precompressed siblings are held to the same rule.
    #[test]
    fn viewer_files_are_confined_to_their_folder() {
        use std::os::unix::fs::symlink;
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("secret.txt"), "secret").unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().canonicalize().unwrap();
        std::fs::create_dir(dir.join("cesium")).unwrap();
        std::fs::write(dir.join("app.js"), "js").unwrap();
        std::fs::write(dir.join("a b.js"), "js").unwrap();
        std::fs::write(dir.join("style.css"), "css").unwrap();
        symlink(dir.join("app.js"), dir.join("alias.js")).unwrap();
        symlink(outside.path().join("secret.txt"), dir.join("secret.txt")).unwrap();
        symlink(outside.path(), dir.join("elsewhere")).unwrap();
        symlink(outside.path().join("secret.txt"), dir.join("style.css.gz")).unwrap();
        assert!(confined(&dir, "/app.js"));
        assert!(confined(&dir, "/a%20b.js"));
        assert!(confined(&dir, "/alias.js"), "a link inside the folder");
        assert!(confined(&dir, "/missing.js"), "absent: ServeDir's 404");
        assert!(!confined(&dir, "/secret.txt"));
        assert!(!confined(&dir, "/elsewhere/secret.txt"));
        assert!(!confined(&dir, "/style.css"), "its .gz sibling leads out");
        assert!(!confined(&dir, "/cesium"), "a folder is not a file");
        assert!(!confined(&dir, "/../secret.txt"));
        assert!(!confined(&dir, "/%2e%2e/secret.txt"));
        assert!(!confined(&dir, "/%ff.js"), "not UTF-8");
    }
}
