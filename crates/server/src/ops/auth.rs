//! Bearer credentials, written once for the admin listener and for traffic ingestion: a configured secret
//! (from a flag, the environment or a file, kept out of `Debug` output and logs) and the check of the one a
//! request presents (`Bearer` in any case, surrounding whitespace ignored, compared in constant time).
use std::fmt;
use std::path::Path;
use std::str::FromStr;

use axum::http::{header, HeaderMap};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::Status;

/// Shortest secret the server accepts (a guessable token is no credential).
pub const MIN_SECRET_LEN: usize = 16;

/// A configured token. Trimmed as a presented one is; `Debug` never shows it.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(s: &str) -> Secret {
        Secret(s.trim().to_string())
    }

    /// The token in a file (`CAC_ADMIN_TOKEN_FILE`: a mounted Kubernetes Secret, say), trimmed.
    pub fn from_file(path: &Path) -> Result<Secret, String> {
        std::fs::read_to_string(path)
            .map(|s| Secret::new(&s))
            .map_err(|e| format!("cannot read the token file {}: {e}", path.display()))
    }

    pub fn expose(&self) -> &str {
        &self.0
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Secret, Self::Err> {
        Ok(Secret::new(s))
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(***)")
    }
}

/// Why a request's credential was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    Missing,
    Invalid,
}

impl Refusal {
    pub fn as_str(self) -> &'static str {
        match self {
            Refusal::Missing => "missing bearer token",
            Refusal::Invalid => "invalid bearer token",
        }
    }

    /// The refusal as gRPC's UNAUTHENTICATED.
    pub fn status(self) -> Status {
        Status::unauthenticated(self.as_str())
    }
}

/// The token of an `Authorization` value: the `Bearer` scheme in any case (RFC 7235), then the token, trimmed.
pub fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim_start().split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim())
        .filter(|t| !t.is_empty())
}

/// A secret as its sha256, so the comparison is constant-time and independent of the length.
#[derive(Clone)]
pub struct Credential([u8; 32]);

impl Credential {
    pub fn new(secret: &Secret) -> Credential {
        Credential(Sha256::digest(secret.expose().as_bytes()).into())
    }

    /// Accepts an `authorization` header (HTTP) or metadata value (gRPC) that carries this credential.
    pub fn check(&self, authorization: Option<&str>) -> Result<(), Refusal> {
        let token = authorization
            .and_then(bearer_token)
            .ok_or(Refusal::Missing)?;
        let presented: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        if bool::from(presented.ct_eq(&self.0)) {
            Ok(())
        } else {
            Err(Refusal::Invalid)
        }
    }

    /// [`Credential::check`] of a request's headers.
    pub fn check_headers(&self, headers: &HeaderMap) -> Result<(), Refusal> {
        self.check(
            headers
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok()),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_is_case_insensitive_and_tokens_are_trimmed_on_both_sides() {
        let c = Credential::new(&" s3cret-s3cret-s3cret\n".parse().unwrap());
        for ok in [
            "Bearer s3cret-s3cret-s3cret",
            "bearer  s3cret-s3cret-s3cret ",
            "BEARER s3cret-s3cret-s3cret",
        ] {
            assert_eq!(c.check(Some(ok)), Ok(()), "{ok}");
        }
        assert_eq!(c.check(None), Err(Refusal::Missing));
        assert_eq!(
            c.check(Some("Basic s3cret-s3cret-s3cret")),
            Err(Refusal::Missing)
        );
        assert_eq!(c.check(Some("Bearer ")), Err(Refusal::Missing));
        assert_eq!(c.check(Some("Bearer s3cret")), Err(Refusal::Invalid));
    }

    #[test]
    fn a_secret_never_shows_in_debug_output() {
        let s: Secret = "very-secret-token-1234".parse().unwrap();
        assert!(!format!("{s:?}").contains("very"));
        assert_eq!(s.expose(), "very-secret-token-1234");
    }
}
