//! The client's error type: one variant per way a request fails that a caller may handle
//! differently, each carrying the server's `{"error": ...}` message where there is one.

/// Why a request failed.
// Non-exhaustive: a new failure class (as `Tls` was) must not break callers' matches.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The base URL is not usable.
    #[error("invalid server URL {0}")]
    InvalidUrl(String),
    /// No answer: connection refused, DNS, timeout, or the connection broke.
    #[error("server unreachable: {0}")]
    Unreachable(String),
    /// 401: no token, or one the server does not know.
    #[error("unauthorized: {0}")]
    Unauthorized(String),
    /// 403: the token may not do this (a read token changing anchors).
    #[error("forbidden: {0}")]
    Forbidden(String),
    /// 404: an unknown tag, anchor or path.
    #[error("not found: {0}")]
    NotFound(String),
    /// 400: the server refused the input.
    #[error("bad request: {0}")]
    BadRequest(String),
    /// Another 4xx: the server understood the request and refused it (409 a conflict with
    /// its state, 413 too large, 415 an unsupported type, 422 well-formed but invalid, e.g.
    /// a geometry asked for on an anchor). The request, not the server, is at fault.
    #[error("refused ({status}): {message}")]
    Refused {
        /// The HTTP status code.
        status: u16,
        /// The server's error message.
        message: String,
    },
    /// A 5xx (the server failed), or a status outside 4xx and 5xx.
    #[error("server error {status}: {message}")]
    Server {
        /// The HTTP status code.
        status: u16,
        /// The server's error message.
        message: String,
    },
    /// The TLS connection could not be set up: the server's certificate is not trusted (or
    /// invalid), the server does not speak TLS, or an extra CA certificate is unusable.
    #[error("TLS failure: {0}")]
    Tls(String),
    /// The answer was not the JSON this client expects.
    #[error("unexpected answer: {0}")]
    Decode(String),
}

impl Error {
    /// The error of a non-success HTTP status with the server's message.
    #[must_use]
    pub fn from_status(status: u16, message: String) -> Error {
        match status {
            400 => Error::BadRequest(message),
            401 => Error::Unauthorized(message),
            403 => Error::Forbidden(message),
            404 => Error::NotFound(message),
            402 | 405..=499 => Error::Refused { status, message },
            _ => Error::Server { status, message },
        }
    }

    /// Whether retrying the same request later may succeed (the server was unreachable or
    /// answered 5xx).
    #[must_use]
    pub fn is_transient(&self) -> bool {
        match self {
            Error::Unreachable(_) => true,
            Error::Server { status, .. } => *status >= 500,
            _ => false,
        }
    }
}

/// An error and its sources, joined by `: ` (reqwest's top-level message alone says little).
pub(crate) fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let m = c.to_string();
        if !s.contains(&m) {
            s.push_str(": ");
            s.push_str(&m);
        }
        cur = c.source();
    }
    s
}
