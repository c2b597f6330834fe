//! The API's extractors: axum's `Json`, `Path` and `Query`, whose rejections are
//! problems (`application/problem+json`, status 400) that say which part of the request
//! is wrong and where its shape is written, instead of axum's plain text.

use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::StatusCode;
use axum::http::request::Parts;
use serde::de::DeserializeOwned;

use super::problem::Problem;

/// Where every route's parameters and bodies are described.
const DOCUMENT: &str = "the OpenAPI document at /api/v1/openapi.json";

/// A JSON body, with a problem that names what is wrong where it is not what we take.
pub(crate) struct Body<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for Body<T> {
    type Rejection = Problem;

    async fn from_request(req: Request, state: &S) -> Result<Self, Problem> {
        match axum::Json::<T>::from_request(req, state).await {
            Ok(axum::Json(value)) => Ok(Body(value)),
            Err(e) => Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "malformed request body",
                format!(
                    "{}: send a JSON object (Content-Type: application/json) as {DOCUMENT} describes it",
                    e.body_text()
                ),
            )),
        }
    }
}

/// The path's parameters (a session id, a frame number, a file name).
pub(crate) struct Path<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for Path<T> {
    type Rejection = Problem;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Problem> {
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(value)) => Ok(Path(value)),
            Err(e) => Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "malformed path",
                format!(
                    "{}: frame numbers are whole numbers from 0, and {DOCUMENT} gives each route's parameters",
                    e.body_text()
                ),
            )),
        }
    }
}

/// The query string's parameters.
pub(crate) struct Query<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for Query<T> {
    type Rejection = Problem;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Problem> {
        match axum::extract::Query::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Query(value)) => Ok(Query(value)),
            Err(e) => Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "malformed query",
                format!(
                    "{}: each parameter once, as {DOCUMENT} gives them",
                    e.body_text()
                ),
            )),
        }
    }
}
