//! Request ids (`x-request-id`): a client's is echoed when it is one worth echoing, else a
//! fresh one is made, for the router ([`FastRequestId`]) and the fast path alike.

use axum::extract::Request;
use axum::http::{HeaderMap, HeaderName, HeaderValue};
use tower_http::request_id::{MakeRequestId, RequestId};

pub static X_REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// The longest client-sent `x-request-id` echoed back; a longer or odd one is replaced by
/// a fresh id (a client must not make the server repeat kilobytes of its choosing).
pub const MAX_REQUEST_ID_BYTES: usize = 128;

/// The client's `x-request-id`, if it is one worth echoing: visible ASCII (no spaces), at
/// most [`MAX_REQUEST_ID_BYTES`].
pub fn client_request_id(headers: &HeaderMap) -> Option<&HeaderValue> {
    headers.get(&X_REQUEST_ID).filter(|v| {
        let b = v.as_bytes();
        !b.is_empty() && b.len() <= MAX_REQUEST_ID_BYTES && b.iter().all(|c| c.is_ascii_graphic())
    })
}

/// Drops a client's `x-request-id` that [`client_request_id`] refuses, so that a fresh one
/// is made for the request and its response.
pub async fn drop_odd_request_id(mut req: Request) -> Request {
    let headers = req.headers_mut();
    if headers.contains_key(&X_REQUEST_ID) && client_request_id(headers).is_none() {
        headers.remove(&X_REQUEST_ID);
    }
    req
}

/// Request ids in the UUID v4 format, from a per-process random seed and a counter
/// (SplitMix64): unique within a process, unpredictable enough across processes, and
/// without the `getrandom` system call per request that a v4 UUID costs.
#[derive(Clone, Copy)]
pub struct FastRequestId;

impl MakeRequestId for FastRequestId {
    fn make_request_id<B>(&mut self, _: &Request<B>) -> Option<RequestId> {
        new_request_id().map(RequestId::new)
    }
}

/// A fresh request id (see [`FastRequestId`]).
pub fn new_request_id() -> Option<HeaderValue> {
    use std::hash::{BuildHasher, Hasher};
    use std::sync::OnceLock;
    use std::sync::atomic::{AtomicU64, Ordering};
    static SEED: OnceLock<u64> = OnceLock::new();
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let seed = *SEED.get_or_init(|| {
        // RandomState is seeded from the OS once per process.
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u32(std::process::id());
        h.finish()
    });
    let mix = |mut z: u64| {
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let a = mix(seed.wrapping_add(n.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
    let b = mix(a ^ seed.rotate_left(17));
    let id = format!(
        "{:08x}-{:04x}-4{:03x}-{:04x}-{:012x}",
        a >> 32,
        (a >> 16) & 0xffff,
        a & 0x0fff,
        0x8000 | ((b >> 48) & 0x3fff),
        b & 0xffff_ffff_ffff
    );
    HeaderValue::from_str(&id).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::body::Body;

    #[test]
    fn request_ids_look_like_v4_uuids_and_differ() {
        let req = Request::new(Body::empty());
        let ids: std::collections::HashSet<String> = (0..1000)
            .map(|_| {
                let id = FastRequestId.make_request_id(&req).unwrap();
                id.header_value().to_str().unwrap().to_owned()
            })
            .collect();
        assert_eq!(ids.len(), 1000);
        for id in &ids {
            let parts: Vec<&str> = id.split('-').collect();
            assert_eq!(id.len(), 36, "{id}");
            assert_eq!(
                parts.iter().map(|p| p.len()).collect::<Vec<_>>(),
                [8, 4, 4, 4, 12]
            );
            assert!(parts[2].starts_with('4'), "{id}");
            assert!("89ab".contains(&parts[3][..1]), "{id}");
        }
    }
}
