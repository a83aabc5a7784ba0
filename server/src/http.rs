//! Response behaviours shared by the routes: CORS, compression, entity tags with
//! `If-None-Match` → 304, `Cache-Control` and request-size limits.

use std::time::Duration;

use axum::extract::Request;
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use tower_http::compression::predicate::{DefaultPredicate, NotForContentType, Predicate};
use tower_http::compression::{CompressionLayer, CompressionLevel};
use tower_http::cors::{AllowOrigin, Any, CorsLayer};

use crate::error::{ApiError, ErrorCode};
use crate::options::HttpConfig;

/// The longest request target (path and query) accepted; tile URLs are under 100 bytes.
pub const MAX_URI_BYTES: usize = 2048;
/// The longest query string accepted (the tile options are a few bytes).
pub const MAX_QUERY_BYTES: usize = 256;

/// Headers a browser script may read on a cross-origin response.
const EXPOSED: [&str; 5] = [
    "etag",
    "x-treeon-model",
    "x-treeon-trees",
    "x-treeon-cache",
    "x-request-id",
];

/// CORS as configured: any origin by default (as Martin does), a list, or none.
pub fn cors(config: &HttpConfig) -> Option<CorsLayer> {
    let origins = config.cors_origins.as_ref()?;
    let allow = if origins.is_empty() {
        AllowOrigin::from(Any)
    } else {
        // Checked to be valid header values when the options were resolved.
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::HEAD, Method::POST])
            .allow_headers(Any)
            .expose_headers(EXPOSED.map(header::HeaderName::from_static))
            .max_age(Duration::from_secs(86_400)),
    )
}

/// gzip or brotli per response, as the client accepts, for the JSON documents and error
/// bodies. Not for tiles (their compressed variants are made once and kept, see
/// [`crate::hot`]; a tile response carries `x-treeon-cache`), nor LAZ, which is compressed
/// already (gzip saves 1.2–1.6 % of it), nor bodies under 32 bytes, nor anything that
/// already has a `Content-Encoding` (the tileset's kept variants).
pub fn compression() -> CompressionLayer<impl Predicate> {
    fn not_a_tile(
        _: axum::http::StatusCode,
        _: axum::http::Version,
        headers: &HeaderMap,
        _: &axum::http::Extensions,
    ) -> bool {
        !headers.contains_key("x-treeon-cache")
    }
    CompressionLayer::new()
        .quality(CompressionLevel::Default)
        .compress_when(
            DefaultPredicate::new()
                .and(NotForContentType::const_new("application/vnd.laszip"))
                .and(not_a_tile as fn(_, _, &HeaderMap, &_) -> bool),
        )
}

/// `Cache-Control` for tile and tileset responses. Not `immutable`: a URL's content
/// changes when the operator replaces a raster or the model (the cache key changes, the
/// URL does not), so after `max-age` a client revalidates with `If-None-Match` and
/// usually gets a 304.
pub fn cache_control(max_age: u64) -> HeaderValue {
    HeaderValue::from_str(&format!("public, max-age={max_age}"))
        .unwrap_or(HeaderValue::from_static("no-cache"))
}

/// The entity tags of an `If-None-Match` header, without `W/` and without the encoding
/// suffix that [`tag_encoded`] appends (If-None-Match compares weakly, RFC 9110 §13.1.2).
pub(crate) fn if_none_match(headers: &HeaderMap) -> Vec<String> {
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|t| t.trim().trim_start_matches("W/").to_owned())
        .collect()
}

/// A tag's opening quote and opaque part, without the closing quote or an encoding
/// suffix: `"abc-gzip"` → `"abc`, `"abc"` → `"abc`.
fn identity(tag: &str) -> &str {
    let t = tag.strip_suffix('"').unwrap_or(tag);
    t.strip_suffix("-gzip")
        .or_else(|| t.strip_suffix("-br"))
        .unwrap_or(t)
}

/// The tag of `wanted` (an `If-None-Match` list, see [`if_none_match`]) that names the
/// entity tagged `etag` in any content encoding, or `*`.
pub(crate) fn matching<'a>(wanted: &'a [String], etag: &str) -> Option<&'a str> {
    let ours = identity(etag);
    wanted
        .iter()
        .find(|t| *t == "*" || identity(t) == ours)
        .map(String::as_str)
}

/// A 304 echoing `etag` with the caching headers given (`Vary` when the resource has
/// several encodings).
pub(crate) fn not_modified(
    etag: Option<HeaderValue>,
    cache_control: Option<HeaderValue>,
    vary: Option<HeaderValue>,
) -> Response {
    let mut resp = StatusCode::NOT_MODIFIED.into_response();
    let h = resp.headers_mut();
    for (name, v) in [
        (header::ETAG, etag),
        (header::CACHE_CONTROL, cache_control),
        (header::VARY, vary),
    ] {
        if let Some(v) = v {
            h.insert(name, v);
        }
    }
    resp
}

/// Answers 304 Not Modified when the request's `If-None-Match` names this response's
/// `ETag` (any content encoding of it), keeping the validator and caching headers.
/// (Cached tiles are answered before this, by the handler, from the index alone.)
pub async fn conditional(req: Request, next: Next) -> Response {
    let wanted = if_none_match(req.headers());
    let resp = next.run(req).await;
    if wanted.is_empty() || resp.status() != StatusCode::OK {
        return resp;
    }
    let Some(etag) = resp
        .headers()
        .get(header::ETAG)
        .and_then(|v| v.to_str().ok())
    else {
        return resp;
    };
    let Some(matched) = matching(&wanted, etag) else {
        return resp;
    };
    // Echo the tag the client holds (it names the encoding it received).
    let echoed = if matched == "*" { etag } else { matched };
    let h = resp.headers();
    not_modified(
        HeaderValue::from_str(echoed).ok(),
        h.get(header::CACHE_CONTROL).cloned(),
        h.get(header::VARY).cloned(),
    )
}

/// A strong ETag names one representation: a compressed body gets its own tag, the
/// identity tag with `-gzip` or `-br` appended (as Apache does).
pub async fn tag_encoded(req: Request, next: Next) -> Response {
    let mut resp = next.run(req).await;
    tag_encoding(resp.headers_mut());
    resp
}

/// [`tag_encoded`] on one response's headers.
pub(crate) fn tag_encoding(h: &mut HeaderMap) {
    let enc = h
        .get(header::CONTENT_ENCODING)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    if let (Some(enc), Some(tag)) = (enc, h.get(header::ETAG))
        && let Ok(tag) = tag.to_str()
        && let Some(base) = tag.strip_suffix('"')
        && let Ok(v) = HeaderValue::from_str(&format!("{base}-{enc}\""))
    {
        h.insert(header::ETAG, v);
    }
}

/// The 414 `uri_too_long` for request targets past [`MAX_URI_BYTES`] or queries past
/// [`MAX_QUERY_BYTES`], checked before any parsing; `None` for the others.
pub fn uri_too_long(uri: &axum::http::Uri) -> Option<Response> {
    let total = uri.path_and_query().map_or(0, |p| p.as_str().len());
    let query = uri.query().map_or(0, str::len);
    (total > MAX_URI_BYTES || query > MAX_QUERY_BYTES).then(|| {
        ApiError::new(
            StatusCode::URI_TOO_LONG,
            ErrorCode::UriTooLong,
            format!(
                "request target of {total} bytes (query {query}); at most {MAX_URI_BYTES} (query {MAX_QUERY_BYTES})"
            ),
        )
        .into_response()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn if_none_match_lists_and_encodings() {
        let mut h = HeaderMap::new();
        h.insert(
            header::IF_NONE_MATCH,
            HeaderValue::from_static(r#"W/"a", "b-gzip" ,"c-br""#),
        );
        let tags = if_none_match(&h);
        assert_eq!(tags, [r#""a""#, r#""b-gzip""#, r#""c-br""#]);
        let stripped: Vec<_> = tags.iter().map(|t| identity(t)).collect();
        assert_eq!(stripped, [r#""a"#, r#""b"#, r#""c"#]);
        assert_eq!(identity(r#""x-zstd""#), r#""x-zstd"#);
    }

    #[test]
    fn cache_control_is_public_with_max_age_never_immutable() {
        let v = cache_control(600);
        assert_eq!(v, "public, max-age=600");
        assert!(!v.to_str().unwrap().contains("immutable"));
    }
}
