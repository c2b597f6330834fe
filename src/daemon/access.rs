//! Who may do what: bearer tokens with a role (operators start and stop scans, viewers
//! only read), kept as SHA-256 hashes in the daemon's configuration, never in clear; and
//! a per-client request rate limit. On 127.0.0.1 without tokens configured, everyone
//! local is an operator; a non-local bind needs tokens (the daemon refuses to start
//! without them).

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::{ConnectInfo, Request, State};
use axum::http::{Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::problem::Problem;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Reads everything; changes nothing.
    Viewer,
    /// Creates, starts, pauses, resumes and aborts sessions; the emergency stop.
    Operator,
}

/// One token as the configuration keeps it.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TokenEntry {
    /// Whose token it is, for the log.
    pub name: String,
    pub role: Role,
    /// SHA-256 of the token, lowercase hex (`reflectd token` prints it).
    pub sha256: String,
}

/// The hash a token is kept as.
pub fn hash(token: &str) -> String {
    Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A new random token (256 bits, hex).
pub fn new_token() -> String {
    let bytes: [u8; 32] = rand::random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The daemon's access rules.
pub struct Access {
    /// None: no tokens needed (a local bind with none configured).
    tokens: Option<Vec<TokenEntry>>,
    limiter: Mutex<HashMap<IpAddr, (Instant, u32)>>,
    pub requests_per_window: u32,
    pub window: Duration,
}

impl Access {
    pub fn new(tokens: Option<Vec<TokenEntry>>, requests_per_window: u32) -> Arc<Access> {
        Arc::new(Access {
            tokens,
            limiter: Mutex::new(HashMap::new()),
            requests_per_window,
            window: Duration::from_secs(10),
        })
    }

    /// The role `authorization` (a header value) grants, or why none.
    fn role(&self, authorization: Option<&str>) -> Result<Role, Problem> {
        let Some(tokens) = &self.tokens else {
            return Ok(Role::Operator);
        };
        let token = authorization
            .and_then(|v| v.strip_prefix("Bearer "))
            .ok_or_else(|| {
                Problem::new(
                    StatusCode::UNAUTHORIZED,
                    "token required",
                    "send `Authorization: Bearer <token>`; tokens are set in the daemon's configuration",
                )
            })?;
        let digest = hash(token.trim());
        tokens
            .iter()
            .find(|t| t.sha256.eq_ignore_ascii_case(&digest))
            .map(|t| t.role)
            .ok_or_else(|| {
                Problem::new(
                    StatusCode::UNAUTHORIZED,
                    "unknown token",
                    "this token is not in the daemon's configuration",
                )
            })
    }

    /// Whether `client` may make another request now; where not, how long until its
    /// next window.
    fn admit(&self, client: IpAddr) -> Result<(), Duration> {
        let mut clients = self.limiter.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        let (since, count) = clients.entry(client).or_insert((now, 0));
        if now.duration_since(*since) >= self.window {
            (*since, *count) = (now, 0);
        }
        *count += 1;
        match *count <= self.requests_per_window {
            true => Ok(()),
            false => Err(self.window.saturating_sub(now.duration_since(*since))),
        }
    }
}

/// The middleware: rate limit, then token and role.
pub async fn check(State(access): State<Arc<Access>>, request: Request, next: Next) -> Response {
    let client = request
        .extensions()
        .get::<ConnectInfo<std::net::SocketAddr>>()
        .map(|c| c.0.ip());
    if let Some(client) = client {
        if let Err(wait) = access.admit(client) {
            // Whole seconds, rounded up (`Retry-After` takes no fractions).
            let retry = wait.as_secs() + u64::from(wait.subsec_nanos() > 0);
            let mut response = Problem::new(
                StatusCode::TOO_MANY_REQUESTS,
                "too many requests",
                format!(
                    "at most {} requests per {} s from one client: try again in {retry} s",
                    access.requests_per_window,
                    access.window.as_secs()
                ),
            )
            .into_response();
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, retry.max(1).into());
            return response;
        }
    }
    let authorization = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    let role = match access.role(authorization) {
        Ok(role) => role,
        Err(problem) => return problem.into_response(),
    };
    let writes = !matches!(
        *request.method(),
        Method::GET | Method::HEAD | Method::OPTIONS
    );
    if writes && role == Role::Viewer {
        return Problem::new(
            StatusCode::FORBIDDEN,
            "viewers cannot change anything",
            "this token is a viewer's: starting, stopping and deleting need an operator's token",
        )
        .into_response();
    }
    next.run(request).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_is_kept_as_its_sha256() {
        // echo -n "abc" | sha256sum
        assert_eq!(
            hash("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        let token = new_token();
        assert_eq!(token.len(), 64);
        assert_ne!(token, new_token());
    }

    #[test]
    fn roles_come_from_the_hash_and_nothing_else() {
        let access = Access::new(
            Some(vec![TokenEntry {
                name: "op".into(),
                role: Role::Operator,
                sha256: hash("secret"),
            }]),
            10,
        );
        assert_eq!(access.role(Some("Bearer secret")).unwrap(), Role::Operator);
        assert!(access.role(Some("Bearer guess")).is_err());
        assert!(access.role(Some("secret")).is_err());
        assert!(access.role(None).is_err());
        let open = Access::new(None, 10);
        assert_eq!(open.role(None).unwrap(), Role::Operator);
    }

    #[test]
    fn a_client_past_its_rate_waits_for_the_next_window() {
        let access = Access::new(None, 3);
        let client: IpAddr = "10.0.0.7".parse().unwrap();
        assert!((0..3).all(|_| access.admit(client).is_ok()));
        let wait = access.admit(client).unwrap_err();
        assert!(
            wait <= access.window && wait > Duration::from_secs(9),
            "{wait:?}"
        );
        assert!(
            access.admit("10.0.0.8".parse().unwrap()).is_ok(),
            "per client"
        );
    }
}
