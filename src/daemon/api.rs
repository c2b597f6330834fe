//! The HTTP API, versioned under `/api/v1`: JSON in and out, errors as
//! `application/problem+json` (RFC 9457) with a detail that says what to fix, and a
//! server-sent event stream per session.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Json;
use axum::Router;
use axum::extract::{Path, Query, State as AxumState};
use axum::http::{StatusCode, header};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use futures::Stream;
use serde::Deserialize;
use serde_json::json;

use super::sessions::{ScanPlan, SessionError, Sessions};
use super::state::Input;

type Shared = AxumState<Arc<Sessions>>;

/// The largest request body taken, bytes (a scan plan is a few hundred).
const BODY_LIMIT: usize = 64 * 1024;

/// Every route of the API, behind the access rules.
pub fn router(sessions: Arc<Sessions>, access: Arc<super::access::Access>) -> Router {
    Router::new()
        .route("/api/v1/rig", get(rig))
        .route("/api/v1/rig/emergency-stop", post(emergency_stop))
        .route("/api/v1/sessions", get(list).post(create))
        .route("/api/v1/queue", get(queue).post(enqueue))
        .route("/api/v1/sessions/{id}", get(session).delete(delete))
        .route("/api/v1/sessions/{id}/state", post(change_state))
        .route("/api/v1/sessions/{id}/events", get(events))
        .route("/api/v1/sessions/{id}/report", get(report))
        .route("/api/v1/sessions/{id}/stack", get(stack))
        .route("/api/v1/sessions/{id}/frames/{index}", get(frame_preview))
        .route("/api/v1/sessions/{id}/maps/{file}", get(map_file))
        .route("/api/v1/sessions/{id}/relight", get(relight))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .with_state(sessions)
        .layer(axum::extract::DefaultBodyLimit::max(BODY_LIMIT))
        .layer(axum::middleware::from_fn_with_state(
            access,
            super::access::check,
        ))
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

impl From<SessionError> for Problem {
    fn from(e: SessionError) -> Problem {
        let (status, title) = match &e {
            SessionError::NotFound(_) => (StatusCode::NOT_FOUND, "no such session"),
            SessionError::NotAllowed { .. } => (StatusCode::CONFLICT, "not allowed in this state"),
            SessionError::RigBusy(_) => (StatusCode::CONFLICT, "the rig is busy"),
            SessionError::NotFinished(_) => (StatusCode::CONFLICT, "session not finished"),
            SessionError::Delete { .. } => (StatusCode::INTERNAL_SERVER_ERROR, "cannot delete"),
        };
        Problem::new(status, title, e.to_string())
    }
}

async fn not_found() -> Problem {
    Problem::new(
        StatusCode::NOT_FOUND,
        "no such route",
        "see /api/v1/sessions and /api/v1/rig",
    )
}

async fn rig(AxumState(sessions): Shared) -> Json<serde_json::Value> {
    let profile = sessions.profile();
    let lit = sessions.rig().lit();
    Json(json!({
        "profile": profile.name,
        "description": profile.description,
        "simulated": profile.is_simulated(),
        "lights": profile.light_count(),
        "arm": profile.arm.is_some(),
        "lit": lit.map(|(light, ma)| json!({ "light": light, "current_ma": ma })),
        "session": sessions.holding_rig(),
    }))
}

/// Abort whatever runs: its capture switches every light off and parks the arm.
async fn emergency_stop(AxumState(sessions): Shared) -> (StatusCode, Json<serde_json::Value>) {
    let stopped = sessions
        .holding_rig()
        .map(|id| (sessions.request(&id, Input::Abort).is_ok(), id));
    (
        StatusCode::ACCEPTED,
        Json(json!({ "stopping": stopped.map(|(_, id)| id) })),
    )
}

async fn metrics(AxumState(sessions): Shared) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        sessions.metrics.render(),
    )
}

async fn list(AxumState(sessions): Shared) -> impl IntoResponse {
    Json(sessions.list())
}

/// A JSON body, with a problem that names what is wrong where it is not what we take.
struct Body<T>(T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned> axum::extract::FromRequest<S> for Body<T> {
    type Rejection = Problem;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, Problem> {
        match Json::<T>::from_request(req, state).await {
            Ok(Json(value)) => Ok(Body(value)),
            Err(e) => Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "malformed request body",
                e.body_text(),
            )),
        }
    }
}

fn check_plan(plan: &ScanPlan) -> Result<(), Problem> {
    if plan.artwork.accession_number.trim().is_empty() {
        return Err(Problem::new(
            StatusCode::BAD_REQUEST,
            "no accession number",
            "artwork.accession_number is required: the museum's number for the object",
        ));
    }
    Ok(())
}

/// A session to start by hand (`"action": "start"`).
async fn create(
    AxumState(sessions): Shared,
    Body(plan): Body<ScanPlan>,
) -> Result<impl IntoResponse, Problem> {
    check_plan(&plan)?;
    Ok((StatusCode::CREATED, Json(sessions.create(plan, false))))
}

/// A session for the queue: it runs unattended when the sessions before it are done.
async fn enqueue(
    AxumState(sessions): Shared,
    Body(plan): Body<ScanPlan>,
) -> Result<impl IntoResponse, Problem> {
    check_plan(&plan)?;
    let view = sessions.create(plan, true);
    sessions.schedule();
    Ok((StatusCode::CREATED, Json(sessions.get(&view.id)?)))
}

async fn queue(AxumState(sessions): Shared) -> impl IntoResponse {
    Json(sessions.queue())
}

async fn session(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
) -> Result<impl IntoResponse, Problem> {
    Ok(Json(sessions.get(&id)?))
}

#[derive(Deserialize)]
struct DeleteQuery {
    #[serde(default)]
    confirm: bool,
}

async fn delete(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
    Query(q): Query<DeleteQuery>,
) -> Result<StatusCode, Problem> {
    if !q.confirm {
        return Err(Problem::new(
            StatusCode::BAD_REQUEST,
            "deletion not confirmed",
            "deleting a session removes its frames and results: add ?confirm=true",
        ));
    }
    sessions.delete(&id)?;
    Ok(StatusCode::NO_CONTENT)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StateChange {
    action: String,
}

async fn change_state(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
    Body(change): Body<StateChange>,
) -> Result<impl IntoResponse, Problem> {
    let result = match change.action.as_str() {
        "start" => sessions.start(&id),
        "pause" => sessions.request(&id, Input::Pause),
        "resume" => sessions.request(&id, Input::Resume),
        "abort" => sessions.request(&id, Input::Abort),
        other => {
            return Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "unknown action",
                format!(
                    "action {other:?} is not one of \"start\", \"pause\", \"resume\", \"abort\""
                ),
            ));
        }
    };
    result?;
    Ok((StatusCode::ACCEPTED, Json(sessions.get(&id)?)))
}

async fn events(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, Problem> {
    let (now, rx) = sessions.subscribe(&id)?;
    let first = super::sessions::Event::State {
        session: Box::new(now),
    };
    let stream = futures::stream::unfold((Some(first), rx), |(first, mut rx)| async move {
        let event = match first {
            Some(first) => first,
            None => match rx.recv().await {
                Ok(event) => event,
                Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                    super::sessions::Event::Warning {
                        message: format!("{n} events were missed: this client is slow"),
                    }
                }
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
            },
        };
        let name = match &event {
            super::sessions::Event::State { .. } => "state",
            super::sessions::Event::Frame { .. } => "frame",
            super::sessions::Event::Warning { .. } => "warning",
            super::sessions::Event::Progress { .. } => "progress",
        };
        let sse = SseEvent::default()
            .event(name)
            .json_data(&event)
            .unwrap_or_else(|_| {
                SseEvent::default()
                    .event("warning")
                    .data("unencodable event")
            });
        Some((Ok(sse), (None, rx)))
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// A file of the session's folder, or a 404 that says when it will be there.
async fn session_file(
    sessions: &Sessions,
    id: &str,
    relative: &str,
    content_type: &'static str,
) -> Result<Response, Problem> {
    let view = sessions.get(id)?;
    match tokio::fs::read(view.dir.join(relative)).await {
        Ok(bytes) => Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response()),
        Err(_) => Err(Problem::new(
            StatusCode::NOT_FOUND,
            "not there yet",
            format!(
                "session {id} is {:?} and has no {relative} yet: stack.json comes with its first frame, results when it completes",
                view.state
            ),
        )),
    }
}

async fn report(AxumState(sessions): Shared, Path(id): Path<String>) -> Result<Response, Problem> {
    session_file(&sessions, &id, "results/report.json", "application/json").await
}

async fn stack(AxumState(sessions): Shared, Path(id): Path<String>) -> Result<Response, Problem> {
    session_file(&sessions, &id, "stack.json", "application/json").await
}

/// A result map or its preview: `normal.exr`, `albedo.png`, ...
async fn map_file(
    AxumState(sessions): Shared,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, Problem> {
    let (stem, kind) = file.rsplit_once('.').unwrap_or((&file, ""));
    let content_type = match kind {
        "exr" => "image/x-exr",
        "png" => "image/png",
        _ => "",
    };
    let plain = !stem.is_empty() && stem.chars().all(|c| c.is_ascii_lowercase() || c == '_');
    if content_type.is_empty() || !plain {
        return Err(Problem::new(
            StatusCode::BAD_REQUEST,
            "not a map name",
            format!("{file:?}: give a map file such as normal.exr, albedo.png or height.exr"),
        ));
    }
    session_file(&sessions, &id, &format!("results/{file}"), content_type).await
}

/// Frame `index` of the stack (its HDR frame exposed for viewing) as PNG.
async fn frame_preview(
    AxumState(sessions): Shared,
    Path((id, index)): Path<(String, usize)>,
) -> Result<Response, Problem> {
    let view = sessions.get(&id)?;
    let png = tokio::task::spawn_blocking(move || {
        let stack = crate::store::manifest::Stack::open(&view.dir).map_err(|e| e.to_string())?;
        let count = stack.manifest.frames.len();
        if index >= count {
            return Err(format!(
                "the session has {count} frames so far; frames are numbered from 0"
            ));
        }
        let image =
            crate::store::exr_io::read_rgb(&stack.frame_path(index)).map_err(|e| e.to_string())?;
        Ok(crate::worker::preview_png(&image))
    })
    .await
    .map_err(|e| {
        Problem::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "preview failed",
            e.to_string(),
        )
    })?
    .map_err(|e| Problem::new(StatusCode::NOT_FOUND, "no such frame", e))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LightQuery {
    x: f64,
    y: f64,
    z: f64,
    /// A direction toward the light instead of a position.
    #[serde(default)]
    directional: bool,
    /// Radiant intensity (W/sr); default: the stack's lights' mean.
    intensity: Option<f64>,
}

/// The finished session's maps rendered under the light in the query, as PNG.
async fn relight(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
    query: Result<Query<LightQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, Problem> {
    let Query(q) = query.map_err(|e| {
        Problem::new(
            StatusCode::BAD_REQUEST,
            "bad light",
            format!(
                "{}: give ?x=..&y=..&z=.. in metres (world frame), and optionally directional=true, intensity=W/sr",
                e.body_text()
            ),
        )
    })?;
    let view = sessions.get(&id)?;
    if view.state != super::state::State::Completed {
        return Err(Problem::new(
            StatusCode::CONFLICT,
            "no maps yet",
            format!(
                "session {id} is {:?}: it can be relit once it completes",
                view.state
            ),
        ));
    }
    let light = glam::DVec3::new(q.x, q.y, q.z);
    let png = tokio::task::spawn_blocking(move || {
        crate::worker::relight_image(&view.dir, light, q.intensity, q.directional)
            .map(|image| crate::worker::preview_png(&image))
    })
    .await
    .map_err(|e| {
        Problem::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "relight failed",
            e.to_string(),
        )
    })?
    .map_err(|e| Problem::new(StatusCode::BAD_REQUEST, "cannot relight", e.to_string()))?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}
