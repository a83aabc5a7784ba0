//! HTTP errors: a status, a stable machine-readable code ([`ErrorCode`], also what the
//! OpenAPI document lists) and a human message, as JSON `{"error": CODE, "message": …}`.

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::json;
use treeon_cache::FlightError;
use treeon_tiles::TilesError;

/// Every error code an answer can carry: the `error` field of the JSON body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    InvalidTile,
    InvalidPath,
    InvalidQuery,
    UnknownFormat,
    MissingFormat,
    TileTooLarge,
    ZoomOutOfRange,
    UnknownDataset,
    NoDataset,
    OutsideData,
    NoDtm,
    UriTooLong,
    Timeout,
    Overloaded,
    ShuttingDown,
    TileFailed,
    TilesetFailed,
    OrthoFailed,
    HeightsFailed,
    ViewerNotInstalled,
    FileNotFound,
    RangeNotSatisfiable,
    InvalidPurge,
    Unauthorized,
    AdminDisabled,
    NoCache,
    BodyTooLarge,
    PurgeFailed,
    NotReady,
    NotFound,
    MethodNotAllowed,
    Internal,
}

impl ErrorCode {
    pub fn as_str(self) -> &'static str {
        use ErrorCode::*;
        match self {
            InvalidTile => "invalid_tile",
            InvalidPath => "invalid_path",
            InvalidQuery => "invalid_query",
            UnknownFormat => "unknown_format",
            MissingFormat => "missing_format",
            TileTooLarge => "tile_too_large",
            ZoomOutOfRange => "zoom_out_of_range",
            UnknownDataset => "unknown_dataset",
            NoDataset => "no_dataset",
            OutsideData => "outside_data",
            NoDtm => "no_dtm",
            UriTooLong => "uri_too_long",
            Timeout => "timeout",
            Overloaded => "overloaded",
            ShuttingDown => "shutting_down",
            TileFailed => "tile_failed",
            TilesetFailed => "tileset_failed",
            OrthoFailed => "ortho_failed",
            HeightsFailed => "heights_failed",
            ViewerNotInstalled => "viewer_not_installed",
            FileNotFound => "file_not_found",
            RangeNotSatisfiable => "range_not_satisfiable",
            InvalidPurge => "invalid_purge",
            Unauthorized => "unauthorized",
            AdminDisabled => "admin_disabled",
            NoCache => "no_cache",
            BodyTooLarge => "body_too_large",
            PurgeFailed => "purge_failed",
            NotReady => "not_ready",
            NotFound => "not_found",
            MethodNotAllowed => "method_not_allowed",
            Internal => "internal",
        }
    }

    /// The codes as a sentence lists them: `a, b or c`.
    pub fn list(codes: &[ErrorCode]) -> String {
        let names: Vec<&str> = codes.iter().map(|c| c.as_str()).collect();
        match names.split_last() {
            None => String::new(),
            Some((last, [])) => (*last).to_owned(),
            Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    /// [`ErrorCode::as_str`] of the code.
    pub code: &'static str,
    pub message: String,
    /// Seconds for a `Retry-After` header (overload answers).
    pub retry_after: Option<u64>,
    /// A `WWW-Authenticate` challenge (401 answers).
    pub challenge: Option<&'static str>,
}

/// An error's message followed by its sources' (`a: b: c`), for clients and the log.
pub use treeon_tiles::error_chain as chain;

/// What a client is told when a computation's task panicked (the log has the rest).
const UNEXPECTED: &str = "the tile computation failed unexpectedly";

impl ApiError {
    pub fn new(status: StatusCode, code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            status,
            code: code.as_str(),
            message: message.into(),
            retry_after: None,
            challenge: None,
        }
    }

    pub fn with_retry_after(mut self, seconds: u64) -> Self {
        self.retry_after = Some(seconds);
        self
    }

    pub fn with_challenge(mut self, challenge: &'static str) -> Self {
        self.challenge = Some(challenge);
        self
    }

    pub fn bad_request(code: ErrorCode, message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, message)
    }

    pub fn not_found(code: ErrorCode, message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, code, message)
    }

    pub fn internal(code: ErrorCode, message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, code, message)
    }

    /// Whether the server is at fault (logged and counted as an error by the caller).
    pub fn is_server_error(&self) -> bool {
        self.status.is_server_error()
    }

    /// The same error with `code` and `prefix: ` before its message, for a server-side
    /// failure that the caller names (a client error is kept as it is).
    pub fn failed(mut self, code: ErrorCode, prefix: impl std::fmt::Display) -> Self {
        if self.is_server_error() {
            self.code = code.as_str();
            self.message = format!("{prefix}: {}", self.message);
        }
        self
    }
}

/// A pipeline error: the client's when the request asks too much or what the dataset
/// lacks, else the server's (`tile_failed`).
impl From<TilesError> for ApiError {
    fn from(e: TilesError) -> Self {
        match e {
            TilesError::TileTooLarge { .. } => {
                Self::bad_request(ErrorCode::TileTooLarge, e.to_string())
            }
            TilesError::Unavailable { .. } => Self::not_found(ErrorCode::NoDtm, e.to_string()),
            e => Self::internal(ErrorCode::TileFailed, chain(&e)),
        }
    }
}

/// A blocking computation's task that panicked.
impl From<tokio::task::JoinError> for ApiError {
    fn from(_: tokio::task::JoinError) -> Self {
        Self::internal(ErrorCode::Internal, UNEXPECTED)
    }
}

/// A single-flight computation: its own error, or the flight's task that panicked.
impl From<FlightError<ApiError>> for ApiError {
    fn from(e: FlightError<ApiError>) -> Self {
        match e {
            FlightError::Compute(e) => e,
            FlightError::Aborted => Self::internal(ErrorCode::Internal, UNEXPECTED),
        }
    }
}

impl IntoResponse for ApiError {
    /// Errors are never stored by HTTP caches (`no-store`): most are transient.
    fn into_response(self) -> Response {
        let mut resp = (
            self.status,
            [(header::CACHE_CONTROL, "no-store")],
            Json(json!({ "error": self.code, "message": self.message })),
        )
            .into_response();
        if let Some(s) = self.retry_after {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if let Some(c) = self.challenge {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static(c));
        }
        resp
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_listed_as_a_sentence() {
        use ErrorCode::*;
        assert_eq!(ErrorCode::list(&[]), "");
        assert_eq!(ErrorCode::list(&[NotReady]), "not_ready");
        assert_eq!(
            ErrorCode::list(&[UnknownDataset, NoDataset]),
            "unknown_dataset or no_dataset"
        );
        assert_eq!(
            ErrorCode::list(&[ZoomOutOfRange, UnknownDataset, NoDataset]),
            "zoom_out_of_range, unknown_dataset or no_dataset"
        );
    }

    #[test]
    fn pipeline_errors_are_the_clients_only_when_it_asked_too_much() {
        let too_large = TilesError::TileTooLarge {
            tile: "15/1/2".into(),
            cells: 10,
            limit: 1,
        };
        let e = ApiError::from(too_large).failed(ErrorCode::OrthoFailed, "tile 15/1/2");
        assert_eq!(
            (e.status, e.code),
            (StatusCode::BAD_REQUEST, "tile_too_large")
        );
        let e = ApiError::from(TilesError::Encode("glb: x".into()))
            .failed(ErrorCode::HeightsFailed, "tile 15/1/2");
        assert_eq!(e.status, StatusCode::INTERNAL_SERVER_ERROR);
        assert_eq!(e.code, "heights_failed");
        assert_eq!(e.message, "tile 15/1/2: encoding glb: x");
    }
}
