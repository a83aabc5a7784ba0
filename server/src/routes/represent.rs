//! A 200 from a response held in memory ([`Variants`]): the identity bytes or a compressed
//! variant (made once, then kept), its `ETag` and the configured `Cache-Control`.

use axum::body::Body;
use axum::http::{HeaderName, HeaderValue, header};
use axum::response::{IntoResponse, Response};

use crate::hot::{Encoding, Variants};
use crate::state::AppState;

/// A 200 with the response's bytes (or its `encoding` variant, made on first use: then
/// `made` is told its size and the encoding), its `ETag` and the configured `Cache-Control`.
pub(crate) async fn represent(
    state: &AppState,
    content_type: &'static str,
    v: &Variants,
    encoding: Option<Encoding>,
    made: impl FnOnce(usize, &'static str),
) -> Response {
    let body = encoded_body(v, encoding, made).await;
    respond(state, content_type, v, body)
}

/// The response's body in `encoding` if that is smaller (made on first use: then `made`
/// is told its size and the encoding); None: the identity bytes.
pub(crate) async fn encoded_body(
    v: &Variants,
    encoding: Option<Encoding>,
    made: impl FnOnce(usize, &'static str),
) -> Option<(bytes::Bytes, Encoding)> {
    let enc = encoding?;
    let (packed, new) = v.encoded(enc).await;
    let p = packed?;
    if new {
        made(p.len(), enc.name());
    }
    Some((p, enc))
}

/// A 200 with `body` or the identity bytes, its identity `ETag` (the
/// [`crate::http::tag_encoded`] layer appends the encoding) and the configured
/// `Cache-Control`.
pub(crate) fn respond(
    state: &AppState,
    content_type: &'static str,
    v: &Variants,
    body: Option<(bytes::Bytes, Encoding)>,
) -> Response {
    let mut resp = match &body {
        Some((p, _)) => Body::from(p.clone()).into_response(),
        None => Body::from(v.entry.bytes.clone()).into_response(),
    };
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::ETAG, v.etag.clone());
    h.insert(header::CACHE_CONTROL, state.cache_control.clone());
    if let Some((_, enc)) = body {
        h.insert(
            header::CONTENT_ENCODING,
            HeaderValue::from_static(enc.name()),
        );
    }
    resp
}

/// A 200 with a fetched entry's bytes as they are (uncompressed, not kept in the hot
/// cache): its `ETag`, the configured `Cache-Control` and `X-Treeon-Cache` (the raster
/// tiles and the subtrees).
pub(crate) fn fetched_response(
    state: &AppState,
    content_type: &'static str,
    fetched: &treeon_cache::Fetched,
) -> Response {
    let entry = &fetched.entry;
    let etag = HeaderValue::from_str(&entry.etag()).expect("hex in quotes");
    (
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
            (header::ETAG, etag),
            (header::CACHE_CONTROL, state.cache_control.clone()),
            (
                HeaderName::from_static("x-treeon-cache"),
                HeaderValue::from_static(fetched.source.name()),
            ),
        ],
        Body::from(entry.bytes.clone()),
    )
        .into_response()
}
