//! Errors as the API answers them: `application/problem+json` (RFC 9457) with a detail
//! that says what to fix. A leaf: the routes and the access check both answer with it.

use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::json;

/// What an error answer carries (RFC 9457).
#[derive(serde::Serialize, utoipa::ToSchema)]
pub(crate) struct ProblemBody {
    /// Always `about:blank`: the title says what kind of problem.
    r#type: String,
    title: String,
    status: u16,
    /// What went wrong and what to do about it.
    detail: String,
}

/// An error as `application/problem+json`.
#[derive(Debug)]
pub struct Problem {
    status: StatusCode,
    title: &'static str,
    detail: String,
}

impl Problem {
    pub(crate) fn new(
        status: StatusCode,
        title: &'static str,
        detail: impl Into<String>,
    ) -> Problem {
        Problem {
            status,
            title,
            detail: detail.into(),
        }
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let body = json!({
            "type": "about:blank",
            "title": self.title,
            "status": self.status.as_u16(),
            "detail": self.detail,
        });
        (
            self.status,
            [(header::CONTENT_TYPE, "application/problem+json")],
            body.to_string(),
        )
            .into_response()
    }
}

/// The largest body of an error answer read back to be put into a problem, bytes.
const PLAIN_ERROR_LIMIT: usize = 16 * 1024;

/// A layer over every route: an error answer that is not `application/problem+json`
/// already (axum's own: a 405 for a method a route does not take, a body or path its
/// extractor refused outside our extractors, the page's 404) becomes one, with its
/// status and headers (`Allow`, `Retry-After`) kept and its text as the detail.
pub async fn errors_as_problems(
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let method = request.method().clone();
    let response = next.run(request).await;
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let is_problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/problem+json"));
    if is_problem {
        return response;
    }
    let (mut parts, body) = response.into_parts();
    let text = axum::body::to_bytes(body, PLAIN_ERROR_LIMIT)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let title = status.canonical_reason().unwrap_or("error");
    let detail = match status {
        // axum adds `Allow` (the methods the route takes) after this layer.
        StatusCode::METHOD_NOT_ALLOWED => format!(
            "this route does not take {method}: the Allow header lists those it takes, and the OpenAPI document at /api/v1/openapi.json gives each route's methods"
        ),
        _ if text.is_empty() => {
            format!("{title}: the OpenAPI document at /api/v1/openapi.json gives each route")
        }
        _ => text,
    };
    let (problem, body) = Problem::new(status, title, detail)
        .into_response()
        .into_parts();
    parts.headers.remove(header::CONTENT_LENGTH);
    parts.headers.insert(
        header::CONTENT_TYPE,
        problem.headers[header::CONTENT_TYPE].clone(),
    );
    Response::from_parts(parts, body)
}
