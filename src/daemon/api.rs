//! The HTTP API, versioned under `/api/v1`: JSON in and out, errors as
//! `application/problem+json` (RFC 9457) with a detail that says what to fix, and a
//! server-sent event stream per session.

use std::convert::Infallible;
use std::sync::Arc;

use axum::Json;
use axum::Router;
use axum::extract::State as AxumState;
use axum::http::{StatusCode, header};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use futures::Stream;
use serde::Deserialize;
use serde_json::json;

use super::extract::{Body, Path, Query};
use super::plan::{PlanError, ScanPlan};
use super::problem::{Problem, ProblemBody};
use super::rig::RigView;
use super::sessions::{Event, RigItem, SessionError, SessionView, Sessions};
use super::state::Input;
use tokio::sync::broadcast::error::RecvError;

type Shared = AxumState<Arc<Sessions>>;

/// The largest request body taken, bytes (a scan plan is a few hundred).
const BODY_LIMIT: usize = 64 * 1024;

/// Every route of the API, behind the access rules, and the OpenAPI document of them.
pub fn router(sessions: Arc<Sessions>, access: Arc<super::access::Access>) -> Router {
    use utoipa::OpenApi;
    use utoipa_axum::router::OpenApiRouter;
    use utoipa_axum::routes;
    let (routes, doc) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(rig))
        .routes(routes!(emergency_stop))
        .routes(routes!(rig_events))
        .routes(routes!(rig_profile))
        .routes(routes!(list, create))
        .routes(routes!(queue, enqueue))
        .routes(routes!(session, delete))
        .routes(routes!(change_state))
        .routes(routes!(events))
        .routes(routes!(report))
        .routes(routes!(stack))
        .routes(routes!(frame_preview))
        .routes(routes!(map_file))
        .routes(routes!(sampling_file))
        .routes(routes!(sphere_file))
        .routes(routes!(export_file))
        .routes(routes!(relight))
        .routes(routes!(viewer_model))
        .routes(routes!(metrics))
        .routes(routes!(artwork_dose))
        .split_for_parts();
    // What the handlers check beyond the types (this rig's plans, the statuses every
    // route can answer, the links from a new session to its routes): src/daemon/contract.rs.
    let doc = serde_json::to_value(&doc).expect("the document serialises");
    let doc = Arc::new(super::contract::document(doc, sessions.profile()));
    routes
        .route(
            "/api/v1/openapi.json",
            get(move || {
                let doc = doc.clone();
                async move { Json((*doc).clone()) }
            }),
        )
        .fallback(not_found)
        .with_state(sessions)
        .layer(axum::extract::DefaultBodyLimit::max(BODY_LIMIT))
        .layer(axum::middleware::from_fn_with_state(
            access,
            super::access::check,
        ))
}

/// Bytes of a file (an image), as the document describes them.
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
struct Binary(Vec<u8>);

/// The OpenAPI document's frame; the paths come from the handlers' annotations, joined
/// to the routes they document by `utoipa_axum`, so the two cannot drift apart.
#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "reflectd",
        description = "Capture daemon for museum reflectance imaging: the rig, scan sessions and their queue, events, and results."
    ),
    components(schemas(ProblemBody, Binary)),
    tags(
        (name = "rig", description = "The light rig and its emergency stop"),
        (name = "sessions", description = "Scan sessions, their state and events, and the queue"),
        (name = "data", description = "A session's manifest, frames, maps and renders"),
    )
)]
struct ApiDoc;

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

#[utoipa::path(get, path = "/api/v1/rig", tag = "rig", responses((status = 200, description = "The rig: profile, devices (how each is reached, the arm's pose, the camera), what is lit now, the session holding it, and what a plan gets by default", body = RigView)))]
async fn rig(AxumState(sessions): Shared) -> Json<RigView> {
    Json(sessions.rig_view())
}

/// The rig profile the daemon runs, every key of it (as JSON; written as TOML it is a
/// profile file `reflectd` loads).
#[utoipa::path(get, path = "/api/v1/rig/profile", tag = "rig", responses((status = 200, description = "The rig's profile: camera, surface, lights, an arm's circles and limits, bracket, calibration", body = serde_json::Value)))]
async fn rig_profile(AxumState(sessions): Shared) -> Json<reflectd_core::profile::Profile> {
    Json(sessions.profile().clone())
}

/// Abort whatever runs: its capture switches every light off and parks the arm.
#[utoipa::path(post, path = "/api/v1/rig/emergency-stop", tag = "rig", responses((status = 202, description = "The running session (if any) is aborting: lights off, arm parked", body = serde_json::Value), (status = 401, description = "No or unknown token", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A viewer token", body = ProblemBody, content_type = "application/problem+json")))]
async fn emergency_stop(AxumState(sessions): Shared) -> (StatusCode, Json<serde_json::Value>) {
    let stopping = sessions.holding_rig();
    if let Some(id) = &stopping {
        // Refused only where it is stopping already.
        let _ = sessions.request(id, Input::Abort);
    }
    (StatusCode::ACCEPTED, Json(json!({ "stopping": stopping })))
}

#[utoipa::path(get, path = "/metrics", tag = "rig", responses((status = 200, description = "Prometheus text exposition", body = String, content_type = "text/plain")))]
async fn metrics(AxumState(sessions): Shared) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        sessions.metrics.render(),
    )
}

#[utoipa::path(get, path = "/api/v1/sessions", tag = "sessions", responses((status = 200, description = "Every session, in creation order", body = [SessionView])))]
async fn list(AxumState(sessions): Shared) -> impl IntoResponse {
    Json(sessions.list())
}

impl From<PlanError> for Problem {
    fn from(e: PlanError) -> Problem {
        // A well-formed plan that the artwork's light account cannot take now (the
        // ledger's state, as a file not yet made is): a 409, before anything is made.
        if matches!(e, PlanError::OverBudget { .. }) {
            return Problem::new(
                StatusCode::CONFLICT,
                "the artwork's light budget would be exceeded",
                e.to_string(),
            );
        }
        Problem::new(
            StatusCode::BAD_REQUEST,
            "the plan cannot run on this rig",
            e.to_string(),
        )
    }
}

/// A session to start by hand (`"action": "start"`).
#[utoipa::path(post, path = "/api/v1/sessions", tag = "sessions", request_body = ScanPlan, responses((status = 201, description = "Created, idle: start it with the state action", body = SessionView), (status = 400, description = "A malformed plan", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A viewer token", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Its predicted light dose is more than the artwork's budget has left (the detail says how much it needs, how much is left, and a plan that fits)", body = ProblemBody, content_type = "application/problem+json")))]
async fn create(
    AxumState(sessions): Shared,
    Body(plan): Body<ScanPlan>,
) -> Result<impl IntoResponse, Problem> {
    Ok((StatusCode::CREATED, Json(sessions.create(plan, false)?)))
}

/// An artwork's light dose as the ledger holds it: the last twelve months' (what its
/// budget is checked against) and every session's.
#[utoipa::path(get, path = "/api/v1/artworks/{accession_number}/dose", tag = "sessions", params(("accession_number" = String, Path, description = "The artwork's accession number")), responses((status = 200, description = "The artwork's dose in lx·h: the last twelve months and all", body = crate::dose::ledger::ArtworkDose), (status = 500, description = "The ledger cannot be read", body = ProblemBody, content_type = "application/problem+json")))]
async fn artwork_dose(
    AxumState(sessions): Shared,
    Path(accession_number): Path<String>,
) -> Result<Json<crate::dose::ledger::ArtworkDose>, Problem> {
    sessions
        .artwork_dose(&accession_number)
        .map(Json)
        .map_err(|e| {
            Problem::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "the light-dose ledger cannot be read",
                e.to_string(),
            )
        })
}

/// A session for the queue: it runs unattended when the sessions before it are done.
#[utoipa::path(post, path = "/api/v1/queue", tag = "sessions", request_body = ScanPlan, responses((status = 201, description = "Queued (running at once if the rig is free)", body = SessionView), (status = 400, description = "A malformed plan", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A viewer token", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Its predicted light dose is more than the artwork's budget has left (the detail says how much it needs, how much is left, and a plan that fits)", body = ProblemBody, content_type = "application/problem+json")))]
async fn enqueue(
    AxumState(sessions): Shared,
    Body(plan): Body<ScanPlan>,
) -> Result<impl IntoResponse, Problem> {
    let view = sessions.create(plan, true)?;
    sessions.schedule();
    Ok((StatusCode::CREATED, Json(sessions.get(&view.id)?)))
}

#[utoipa::path(get, path = "/api/v1/queue", tag = "sessions", responses((status = 200, description = "Queued sessions, next first", body = [SessionView])))]
async fn queue(AxumState(sessions): Shared) -> impl IntoResponse {
    Json(sessions.queue())
}

#[utoipa::path(get, path = "/api/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path, description = "The session id")), responses((status = 200, description = "The session", body = SessionView), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json")))]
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

#[utoipa::path(delete, path = "/api/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path, description = "The session id"), ("confirm" = bool, Query, description = "Must be true: deleting removes the frames and results")), responses((status = 204, description = "Deleted"), (status = 400, description = "Not confirmed", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not finished", body = ProblemBody, content_type = "application/problem+json"), (status = 500, description = "Its folder could not be removed (the detail says why)", body = ProblemBody, content_type = "application/problem+json")))]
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

/// An operator's request.
#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
struct StateChange {
    /// `start`, `pause`, `resume`, `abort`, or `confirm` (what a waiting session's
    /// message asked of the operator is done).
    #[schema(schema_with = action_schema)]
    action: String,
}

/// The actions an operator may ask for, as `change_state` takes them.
const ACTIONS: [&str; 5] = ["start", "pause", "resume", "abort", "confirm"];

fn action_schema() -> utoipa::openapi::Object {
    utoipa::openapi::ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some(ACTIONS))
        .description(Some("`start`, `pause`, `resume`, `abort`, or `confirm` (what a waiting session's message asked of the operator is done)."))
        .build()
}

#[utoipa::path(post, path = "/api/v1/sessions/{id}/state", tag = "sessions", params(("id" = String, Path, description = "The session id")), request_body = StateChange, responses((status = 202, description = "Accepted: the session as it is now (a pause takes effect at the next light boundary)", body = SessionView), (status = 400, description = "Unknown action", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not allowed in this state, or the rig is busy", body = ProblemBody, content_type = "application/problem+json")))]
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
        "confirm" => sessions.request(&id, Input::Confirm),
        other => {
            return Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "unknown action",
                format!("action {other:?} is not one of {ACTIONS:?}"),
            ));
        }
    };
    result?;
    Ok((StatusCode::ACCEPTED, Json(sessions.get(&id)?)))
}

#[utoipa::path(get, path = "/api/v1/sessions/{id}/events", tag = "sessions", params(("id" = String, Path, description = "The session id")), responses((status = 200, description = "Server-sent events: `state` (first, and at every transition), `light` (on, with its current, or off), `frame`, `progress`, `warning`, `reconstruction` (its stage; the fit's pixels done)", body = String, content_type = "text/event-stream"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json")))]
async fn events(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, Problem> {
    let (now, rx) = sessions.subscribe(&id)?;
    let first = Event::State {
        session: Box::new(now),
    };
    let stream = futures::stream::unfold((Some(first), rx), |(first, mut rx)| async move {
        let event = match first {
            Some(first) => first,
            None => match rx.recv().await {
                Ok(event) => event,
                Err(RecvError::Lagged(n)) => lagged(n),
                Err(RecvError::Closed) => return None,
            },
        };
        Some((Ok(sse(event.name(), &event)), (None, rx)))
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// The rig's own stream: `rig` (first, and whenever the rig changes: a light on or off,
/// the arm moved, a session took it or let it go), then every session's events with
/// its `session_id`. The changes come from the daemon's one rig watcher
/// ([`Sessions::watch_rig`]), not from a poll per stream.
#[utoipa::path(get, path = "/api/v1/rig/events", tag = "rig", responses((status = 200, description = "Server-sent events: `rig` (the rig now: first, and at every change), then every session's `state`, `light`, `frame`, `progress`, `warning` and `reconstruction`, each with `session_id`", body = String, content_type = "text/event-stream")))]
async fn rig_events(
    AxumState(sessions): Shared,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>>> {
    // Subscribed before the first view is taken: a change in between is not missed.
    let rx = sessions.subscribe_rig();
    let first = sessions.rig_view();
    let stream = futures::stream::unfold(
        (rx, Some(first), None::<RigView>),
        |(mut rx, first, mut shown)| async move {
            if let Some(first) = first {
                let item = sse("rig", &first);
                return Some((Ok(item), (rx, None, Some(first))));
            }
            let item = loop {
                match rx.recv().await {
                    Ok(RigItem::Session(e)) => {
                        break SseEvent::default().event(e.name).data(&e.json);
                    }
                    Ok(RigItem::Rig(now)) => {
                        if shown.as_ref() != Some(&*now) {
                            let item = sse("rig", &*now);
                            shown = Some(*now);
                            break item;
                        }
                    }
                    Err(RecvError::Lagged(n)) => break sse("warning", &lagged(n)),
                    Err(RecvError::Closed) => return None,
                }
            };
            Some((Ok(item), (rx, None, shown)))
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::default())
}

fn lagged(n: u64) -> Event {
    Event::Warning {
        message: format!("{n} events were missed: this client is slow"),
    }
}

fn sse(name: &str, data: &impl serde::Serialize) -> SseEvent {
    SseEvent::default()
        .event(name)
        .json_data(data)
        .unwrap_or_else(|_| {
            SseEvent::default()
                .event("warning")
                .data("unencodable event")
        })
}

/// A file of the session's folder (`named`: one the client named, a map or a figure),
/// or a problem that says when it will be there.
async fn session_file(
    sessions: &Sessions,
    id: &str,
    relative: &str,
    content_type: &'static str,
    named: bool,
) -> Result<Response, Problem> {
    use super::state::State;
    let view = sessions.get(id)?;
    match tokio::fs::read(view.dir.join(relative)).await {
        Ok(bytes) => Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response()),
        // The session is there and its file is not: a 409, as for any request the
        // session's state does not allow, so a client told of a new session is not told
        // it is gone. A 404 only for a file named by the client that a finished session
        // did not make (a map its method has not).
        Err(_) => {
            let finished = matches!(
                view.state,
                State::Completed | State::Aborted | State::Failed
            );
            let state = view.state;
            Err(match (finished, named) {
                (false, _) => Problem::new(
                    StatusCode::CONFLICT,
                    "not there yet",
                    format!(
                        "session {id} is {state:?} and has no {relative} yet: stack.json comes with its first frame, results when it completes"
                    ),
                ),
                (true, false) => Problem::new(
                    StatusCode::CONFLICT,
                    "not made",
                    format!(
                        "session {id} is {state:?}: it ended without {relative} (a session stopped before its end has no results)"
                    ),
                ),
                (true, true) => Problem::new(
                    StatusCode::NOT_FOUND,
                    "no such file",
                    format!(
                        "session {id} is {state:?} and has no {relative}: its method did not make it, or its capture ended before"
                    ),
                ),
            })
        }
    }
}

#[utoipa::path(get, path = "/api/v1/sessions/{id}/report", tag = "data", params(("id" = String, Path, description = "The session id")), responses((status = 200, description = "report.json", body = serde_json::Value), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not there yet: report.json comes when the session completes", body = ProblemBody, content_type = "application/problem+json")))]
async fn report(AxumState(sessions): Shared, Path(id): Path<String>) -> Result<Response, Problem> {
    session_file(
        &sessions,
        &id,
        "results/report.json",
        "application/json",
        false,
    )
    .await
}

#[utoipa::path(get, path = "/api/v1/sessions/{id}/stack", tag = "data", params(("id" = String, Path, description = "The session id")), responses((status = 200, description = "stack.json, the stack manifest", body = serde_json::Value), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not there yet: stack.json comes with the first frame", body = ProblemBody, content_type = "application/problem+json")))]
async fn stack(AxumState(sessions): Shared, Path(id): Path<String>) -> Result<Response, Problem> {
    session_file(&sessions, &id, "stack.json", "application/json", false).await
}

/// A map's file types, by extension (the document's pattern and types come from here).
pub(super) const MAP_TYPES: [(&str, &str); 2] = [("exr", "image/x-exr"), ("png", "image/png")];

/// A results folder's file types, by extension.
pub(super) const RESULTS_TYPES: [(&str, &str); 6] = [
    ("png", "image/png"),
    ("svg", "image/svg+xml"),
    ("exr", "image/x-exr"),
    ("json", "application/json"),
    ("csv", "text/csv"),
    ("bin", "application/octet-stream"),
];

/// The type of a file of extension `kind` in `types`; empty where it has none.
fn content_type(types: &[(&str, &'static str)], kind: &str) -> &'static str {
    types
        .iter()
        .find(|(extension, _)| *extension == kind)
        .map_or("", |(_, content_type)| content_type)
}

/// A result map or its preview: `normal.exr`, `albedo.png`, ...
#[utoipa::path(get, path = "/api/v1/sessions/{id}/maps/{file}", tag = "data", params(("id" = String, Path, description = "The session id"), ("file" = String, Path, description = "A result file: normal.exr, albedo.png, f0.exr, roughness.exr, height.exr, residual.exr, ...")), responses((status = 200, description = "The map (image/x-exr) or its preview (image/png)", body = Binary, content_type = "application/octet-stream"), (status = 400, description = "Not a map name", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session, or a finished session without this map (its method did not make it)", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not there yet: the session has not finished", body = ProblemBody, content_type = "application/problem+json")))]
async fn map_file(
    AxumState(sessions): Shared,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, Problem> {
    let (stem, kind) = file.rsplit_once('.').unwrap_or((&file, ""));
    let content_type = content_type(&MAP_TYPES, kind);
    let plain = !stem.is_empty() && stem.chars().all(|c| c.is_ascii_lowercase() || c == '_');
    if content_type.is_empty() || !plain {
        return Err(Problem::new(
            StatusCode::BAD_REQUEST,
            "not a map name",
            format!("{file:?}: give a map file such as normal.exr, albedo.png or height.exr"),
        ));
    }
    session_file(
        &sessions,
        &id,
        &format!("results/{file}"),
        content_type,
        true,
    )
    .await
}

/// A file of the photometric-sampling method's results (`results/sampling/`): Figs. 3 and
/// 4 as PNG, `triplets.bin`, `sampling.json`, the eigenspace's CSVs and plots.
#[utoipa::path(get, path = "/api/v1/sessions/{id}/sampling/{file}", tag = "data", params(("id" = String, Path, description = "The session id"), ("file" = String, Path, description = "A file the report's `files` lists under sampling/: sigma1.png, u1-azimuth-0.png, triplets.bin, sampling.json, eigenspace.csv, retained_variability.svg, ...")), responses((status = 200, description = "The file (image/png, image/svg+xml, text/csv, application/json or application/octet-stream)", body = Binary, content_type = "application/octet-stream"), (status = 400, description = "Not a sampling file name", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session, or a finished one without this file (it did not use the sampling method)", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not there yet: the session has not finished", body = ProblemBody, content_type = "application/problem+json")))]
async fn sampling_file(
    AxumState(sessions): Shared,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, Problem> {
    results_file(&sessions, &id, "results/sampling", &file).await
}

/// A file of the session's reflectance transferred onto the paper's sphere (Fig. 7,
/// `results/sampling/sphere/`, a stack of its own).
#[utoipa::path(get, path = "/api/v1/sessions/{id}/sampling/sphere/{file}", tag = "data", params(("id" = String, Path, description = "The session id"), ("file" = String, Path, description = "sheet.png (a contact sheet of its frames), stack.json, normals.exr")), responses((status = 200, description = "The file", body = Binary, content_type = "application/octet-stream"), (status = 400, description = "Not a file name of the sphere's database", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session, or a finished one without this file (it did not use the sampling method)", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not there yet: the session has not finished", body = ProblemBody, content_type = "application/problem+json")))]
async fn sphere_file(
    AxumState(sessions): Shared,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, Problem> {
    results_file(&sessions, &id, "results/sampling/sphere", &file).await
}

/// The files a finished session exports for the tools labs already use, by name: what
/// each is and its type.
pub(super) const EXPORTS: [(&str, &str); 7] = [
    ("surface.ply", "application/octet-stream"),
    ("surface.obj", "model/obj"),
    ("surface.ptm", "application/octet-stream"),
    ("surface-hsh2.rti", "application/octet-stream"),
    ("surface-hsh3.rti", "application/octet-stream"),
    ("lights.lp", "text/plain"),
    ("lights.dome", "application/json"),
];

/// Meshes are kept to about this many vertices (every n-th pixel), so a 24-megapixel
/// session's is still a file a viewer opens.
const MESH_VERTICES: usize = 1_000_000;

/// A completed session exported for the tools labs already use: the surface as a mesh
/// (binary PLY, OBJ; metres, world frame), a PTM (RTIViewer), an HSH `.rti` (RTIBuilder's,
/// order 2 or 3), and the lights as `.lp` and relight `.dome`. Made on first asking and
/// kept under `results/exports/`; sent as a download.
#[utoipa::path(get, path = "/api/v1/sessions/{id}/exports/{file}", tag = "data", params(("id" = String, Path, description = "The session id"), ("file" = String, Path, description = "One of surface.ply, surface.obj, surface.ptm, surface-hsh2.rti, surface-hsh3.rti, lights.lp, lights.dome")), responses((status = 200, description = "The file, as an attachment", body = Binary, content_type = "application/octet-stream"), (status = 400, description = "Not an export's name", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "The session has not completed, or cannot make this export (too few lights for the format; maps its method did not make)", body = ProblemBody, content_type = "application/problem+json"), (status = 500, description = "The export could not be made", body = ProblemBody, content_type = "application/problem+json")))]
async fn export_file(
    AxumState(sessions): Shared,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, Problem> {
    let Some(&(name, content_type)) = EXPORTS.iter().find(|(name, _)| *name == file) else {
        let names: Vec<&str> = EXPORTS.iter().map(|(name, _)| *name).collect();
        return Err(Problem::new(
            StatusCode::BAD_REQUEST,
            "not an export",
            format!("{file:?}: give one of {}", names.join(", ")),
        ));
    };
    let view = completed(&sessions, &id, "it exports")?;
    let made = blocking(
        StatusCode::INTERNAL_SERVER_ERROR,
        "cannot export",
        move || Ok::<_, String>(make_export(&view.dir, name)),
    )
    .await?;
    let bytes = made.map_err(|e| match e {
        ExportFailure::Cannot(detail) => Problem::new(
            StatusCode::CONFLICT,
            "this session cannot make this export",
            detail,
        ),
        ExportFailure::Failed(detail) => {
            Problem::new(StatusCode::INTERNAL_SERVER_ERROR, "cannot export", detail)
        }
    })?;
    let disposition = format!("attachment; filename=\"{id}-{name}\"");
    Ok((
        [
            (header::CONTENT_TYPE, content_type.to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        bytes,
    )
        .into_response())
}

/// Why an export was not made: the session cannot make it (409: too few lights for
/// the format, maps its method did not make), or making it failed (500).
enum ExportFailure {
    Cannot(String),
    Failed(String),
}

impl ExportFailure {
    fn failed(e: impl std::fmt::Display) -> ExportFailure {
        ExportFailure::Failed(e.to_string())
    }
}

/// The bytes of export `name` of the stack in `dir`, made once into `results/exports/`.
fn make_export(dir: &std::path::Path, name: &str) -> Result<Vec<u8>, ExportFailure> {
    use reflectd_reconstruct::export::{ExportError, HshOrder, Request, export_dir};
    let path = dir.join("results/exports").join(name);
    if let Ok(bytes) = std::fs::read(&path) {
        return Ok(bytes);
    }
    std::fs::create_dir_all(path.parent().expect("under results"))
        .map_err(ExportFailure::failed)?;
    let asked = Some(path.clone());
    let request = match name {
        "surface.ply" | "surface.obj" => None,
        "surface.ptm" => Some(Request {
            ptm: asked,
            ..Default::default()
        }),
        "surface-hsh2.rti" | "surface-hsh3.rti" => Some(Request {
            rti: asked,
            hsh_order: if name == "surface-hsh2.rti" {
                HshOrder::Two
            } else {
                HshOrder::Three
            },
            ..Default::default()
        }),
        "lights.lp" => Some(Request {
            lp: asked,
            ..Default::default()
        }),
        _ => Some(Request {
            dome: asked,
            ..Default::default()
        }),
    };
    match request {
        Some(request) => export_dir(dir, &request).map_err(|e| match e {
            ExportError::TooFewLights { .. } | ExportError::NoLights | ExportError::BadCamera => {
                ExportFailure::Cannot(e.to_string())
            }
            e => ExportFailure::failed(e),
        })?,
        None => {
            // The mesh is of the height, normal and albedo maps: a method that did
            // not make them has no mesh.
            let missing: Vec<&str> = ["height.exr", "normal.exr", "albedo.exr"]
                .into_iter()
                .filter(|map| !dir.join("results").join(map).is_file())
                .collect();
            if !missing.is_empty() {
                return Err(ExportFailure::Cannot(format!(
                    "the mesh is made from the height, normal and albedo maps, and this session has no {}",
                    missing.join(", ")
                )));
            }
            let manifest =
                crate::store::manifest::Stack::read_manifest(dir).map_err(ExportFailure::failed)?;
            let pixels = manifest.camera.width as usize * manifest.camera.height as usize;
            let step = (pixels as f64 / MESH_VERTICES as f64)
                .sqrt()
                .ceil()
                .max(1.0) as usize;
            reflectd_reconstruct::mesh::of_stack(dir, step)
                .map_err(ExportFailure::failed)?
                .write(&path)
                .map_err(ExportFailure::failed)?;
            return std::fs::read(&path).map_err(ExportFailure::failed);
        }
    };
    std::fs::read(&path).map_err(ExportFailure::failed)
}

/// A plain file name (lowercase letters, digits, `-` and `_`, one known extension) of a
/// results folder, served with its type.
async fn results_file(
    sessions: &Sessions,
    id: &str,
    folder: &str,
    file: &str,
) -> Result<Response, Problem> {
    let (stem, kind) = file.rsplit_once('.').unwrap_or((file, ""));
    let content_type = content_type(&RESULTS_TYPES, kind);
    let plain = !stem.is_empty()
        && stem
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
    if content_type.is_empty() || !plain {
        return Err(Problem::new(
            StatusCode::BAD_REQUEST,
            "not a results file name",
            format!(
                "{file:?}: give a file the report's files list, such as sigma1.png, sampling.json or sheet.png"
            ),
        ));
    }
    session_file(
        sessions,
        id,
        &format!("{folder}/{file}"),
        content_type,
        true,
    )
    .await
}

/// Frame `index` of the stack (its HDR frame exposed for viewing) as PNG.
#[utoipa::path(get, path = "/api/v1/sessions/{id}/frames/{index}", tag = "data", params(("id" = String, Path, description = "The session id"), ("index" = u32, Path, description = "Frame number in stack.json, from 0")), responses((status = 200, description = "The HDR frame exposed for viewing", body = Binary, content_type = "image/png"), (status = 404, description = "No such frame", body = ProblemBody, content_type = "application/problem+json")))]
async fn frame_preview(
    AxumState(sessions): Shared,
    Path((id, index)): Path<(String, u32)>,
) -> Result<Response, Problem> {
    let view = sessions.get(&id)?;
    let png = blocking(StatusCode::NOT_FOUND, "no such frame", move || {
        // The capture may be going on: the manifest so far, not a whole stack.
        let manifest =
            crate::store::manifest::Stack::read_manifest(&view.dir).map_err(|e| e.to_string())?;
        let count = manifest.frames.len();
        let Some(frame) = manifest.frames.get(index as usize) else {
            return Err(format!(
                "the session has {count} frames so far; frames are numbered from 0"
            ));
        };
        let relative = std::path::Path::new(&frame.image);
        if !relative
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_)))
        {
            return Err(format!(
                "frame {index}'s file {:?} is outside the session",
                frame.image
            ));
        }
        let image =
            crate::store::exr_io::read_rgb(&view.dir.join(relative)).map_err(|e| e.to_string())?;
        Ok(reflectd_reconstruct::pipeline::preview_png(&image))
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

/// A light to render under, in the world frame (metres), and the mode to render in
/// (RTIViewer's enhancements on the fitted model; `reflectd_reconstruct::enhance` has
/// the formulas). Each mode takes only its own parameters; one left out takes its
/// default.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct LightQuery {
    /// The light's position (or with `directional` the direction toward it), metres in
    /// the world frame: x, y and z together, for every mode but `raking`, which places
    /// its own light and takes none.
    x: Option<f64>,
    y: Option<f64>,
    z: Option<f64>,
    /// A direction toward the light instead of a position.
    #[serde(default)]
    directional: bool,
    /// Radiant intensity (W/sr); default: the stack's lights' mean.
    intensity: Option<f64>,
    /// The radiance shown as white; default: the render's 99.5th percentile. Give the
    /// viewer's `white` to expose renders under different lights alike. Read as f64 and
    /// checked to be a positive normal f32 ([`WHITE_RANGE`]), what the preview takes.
    white: Option<f64>,
    /// The rendering mode (default `plain`, the fitted model): `specular` (specular
    /// enhancement: a grey surface with a narrow Blinn-Phong lobe on the fitted normals;
    /// takes `kd`, `ks`, `exponent`), `diffuse-gain` (RTIViewer's diffuse gain on the
    /// Lambertian response; takes `gain`), `unsharp` (normal unsharp masking, then the
    /// fitted model; takes `gain`, `radius`), `raking` (a light `elevation` degrees
    /// above the surface at `azimuth`, exposure 1/cos of its incidence at the centre).
    #[param(inline)]
    mode: Option<RelightMode>,
    /// `specular`: the albedo's colour mixed in, 0..=1 (default 0: grey).
    #[param(minimum = 0.0, maximum = 1.0)]
    kd: Option<f64>,
    /// `specular`: the lobe's strength, 0..=1 (default 0.7).
    #[param(minimum = 0.0, maximum = 1.0)]
    ks: Option<f64>,
    /// `specular`: the lobe's Blinn-Phong exponent, 1..=500 (default 75; higher is
    /// narrower).
    #[param(minimum = 1.0, maximum = 500.0)]
    exponent: Option<f64>,
    /// `diffuse-gain`: the curvature gain, 1..=10 (default 2; 1 is Lambertian);
    /// `unsharp`: the gain on the normals less their blur, 0..=10 (default 1; 0 is the
    /// plain render).
    #[param(minimum = 0.0, maximum = 10.0)]
    gain: Option<f64>,
    /// `unsharp`: the blur's Gaussian sigma, pixels, 0.5..=16 (default 3).
    #[param(minimum = 0.5, maximum = 16.0)]
    radius: Option<f64>,
    /// `raking`: the light's elevation above the surface plane, degrees, 1..=45
    /// (default 12).
    #[param(minimum = 1.0, maximum = 45.0)]
    elevation: Option<f64>,
    /// `raking`: the light's azimuth round the surface normal, degrees, -360..=360
    /// (default 0: from the image's right; 90: from its top).
    #[param(minimum = -360.0, maximum = 360.0)]
    azimuth: Option<f64>,
}

/// The radiance `white` may be: a positive normal f32, the preview's own type.
pub(super) const WHITE_RANGE: (f64, f64) = (f32::MIN_POSITIVE as f64, f32::MAX as f64);

/// The rendering modes of `/relight` (and the page's viewer).
#[derive(Clone, Copy, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "kebab-case")]
enum RelightMode {
    Plain,
    Specular,
    DiffuseGain,
    Unsharp,
    Raking,
}

impl LightQuery {
    /// The mode with its parameters, checked (a 400 that says what to fix), and the
    /// light where the mode takes one.
    #[allow(clippy::type_complexity)]
    fn mode(
        &self,
    ) -> Result<
        (
            reflectd_reconstruct::enhance::Mode,
            Option<(glam::DVec3, bool)>,
        ),
        Problem,
    > {
        use reflectd_reconstruct::enhance::Mode;
        let bad = |detail: String| Problem::new(StatusCode::BAD_REQUEST, "bad mode", detail);
        let name = match self.mode.unwrap_or(RelightMode::Plain) {
            RelightMode::Plain => "plain",
            RelightMode::Specular => "specular",
            RelightMode::DiffuseGain => "diffuse-gain",
            RelightMode::Unsharp => "unsharp",
            RelightMode::Raking => "raking",
        };
        let given: Vec<(&str, f64)> = [
            ("kd", self.kd),
            ("ks", self.ks),
            ("exponent", self.exponent),
            ("gain", self.gain),
            ("radius", self.radius),
            ("elevation", self.elevation),
            ("azimuth", self.azimuth),
        ]
        .into_iter()
        .filter_map(|(n, v)| v.map(|v| (n, v)))
        .collect();
        let mode = Mode::from_params(name, &given).map_err(|e| bad(e.to_string()))?;
        // Numbers in a query are text: "NaN" and "inf" parse, and are not numbers.
        for (what, value) in [("x", self.x), ("y", self.y), ("z", self.z)] {
            if value.is_some_and(|v| !v.is_finite()) {
                return Err(Problem::new(
                    StatusCode::BAD_REQUEST,
                    "bad light",
                    format!("{what} must be a finite number of metres"),
                ));
            }
        }
        if self.intensity.is_some_and(|i| !(i.is_finite() && i > 0.0)) {
            return Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "bad light",
                "intensity must be a radiant intensity above zero, W/sr",
            ));
        }
        let (lo, hi) = WHITE_RANGE;
        if self.white.is_some_and(|w| !(lo..=hi).contains(&w)) {
            return Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "bad light",
                format!("white must be a radiance from {lo:e} to {hi:e} (an f32 above zero)"),
            ));
        }
        let light = match (self.x, self.y, self.z) {
            (Some(x), Some(y), Some(z)) => Some(glam::DVec3::new(x, y, z)),
            (None, None, None) => None,
            _ => {
                return Err(Problem::new(
                    StatusCode::BAD_REQUEST,
                    "bad light",
                    "give the light's x, y and z together, in metres (world frame)",
                ));
            }
        };
        match (&mode, light) {
            (Mode::Raking { .. }, Some(_)) => Err(bad(
                "mode=raking places its own light: give elevation and azimuth (degrees), not x, y, z"
                    .into(),
            )),
            (Mode::Raking { .. }, None) if self.directional => Err(bad(
                "mode=raking's light is a point at the stack's lights' distance: leave out directional"
                    .into(),
            )),
            (Mode::Raking { .. }, None) => Ok((mode, None)),
            (_, Some(light)) => Ok((mode, Some((light, self.directional)))),
            (_, None) => Err(Problem::new(
                StatusCode::BAD_REQUEST,
                "bad light",
                format!(
                    "mode={name} renders under a light: give ?x=..&y=..&z=.. in metres (world frame)"
                ),
            )),
        }
    }
}

/// The finished session's maps rendered under the light in the query, in its mode, as
/// PNG.
#[utoipa::path(get, path = "/api/v1/sessions/{id}/relight", tag = "data", params(("id" = String, Path, description = "The session id"), LightQuery), responses((status = 200, description = "The fitted maps rendered under the light, in the mode asked", body = Binary, content_type = "image/png"), (status = 400, description = "A bad light, mode or mode parameter (the detail says which and its range)", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not completed, or its method made no maps to relight (fit makes them)", body = ProblemBody, content_type = "application/problem+json")))]
async fn relight(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
    query: Result<axum::extract::Query<LightQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, Problem> {
    let axum::extract::Query(q) = query.map_err(|e| {
        Problem::new(
            StatusCode::BAD_REQUEST,
            "bad light",
            format!(
                "{}: give ?x=..&y=..&z=.. in metres (world frame), and optionally directional=true, intensity=W/sr, white=, mode=plain|specular|diffuse-gain|unsharp|raking with its parameters (the OpenAPI document lists them)",
                e.body_text()
            ),
        )
    })?;
    let (mode, light) = q.mode()?;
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
    let rendered = blocking(
        StatusCode::INTERNAL_SERVER_ERROR,
        "cannot relight",
        move || {
            Ok::<_, String>(
                reflectd_reconstruct::pipeline::relight_mode(&view.dir, light, q.intensity, &mode)
                    .map(|image| {
                        let white = q.white.map_or_else(
                            || reflectd_reconstruct::pipeline::white_point(&image),
                            |w| w as f32,
                        );
                        reflectd_reconstruct::pipeline::preview_png_at(&image, white)
                    }),
            )
        },
    )
    .await?;
    use reflectd_reconstruct::pipeline::PipelineError;
    let png = rendered.map_err(|e| match e {
        PipelineError::BadLight(_) => {
            Problem::new(StatusCode::BAD_REQUEST, "bad light", e.to_string())
        }
        // The session's maps: one its method did not make, or cannot be read.
        e => Problem::new(
            StatusCode::CONFLICT,
            "cannot relight this session",
            format!("{e}: a session is relit from the fit's maps (method fit)"),
        ),
    })?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

/// Run file and pixel work off the async threads; its error is a problem of `status`
/// and `title`.
async fn blocking<T: Send + 'static, E: std::fmt::Display>(
    status: StatusCode,
    title: &'static str,
    work: impl FnOnce() -> Result<T, E> + Send + 'static,
) -> Result<T, Problem> {
    tokio::task::spawn_blocking(move || work().map_err(|e| e.to_string()))
        .await
        .map_err(|e| Problem::new(StatusCode::INTERNAL_SERVER_ERROR, title, e.to_string()))?
        .map_err(|e| Problem::new(status, title, e))
}

/// A completed session, or a 409 that says it has no maps yet.
fn completed(sessions: &Sessions, id: &str, what: &str) -> Result<SessionView, Problem> {
    let view = sessions.get(id)?;
    if view.state != super::state::State::Completed {
        return Err(Problem::new(
            StatusCode::CONFLICT,
            "no maps yet",
            format!("session {id} is {:?}: {what} once it completes", view.state),
        ));
    }
    Ok(view)
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct ModelQuery {
    /// The largest texture side, pixels, 16..=8192 (default 1024): the maps are sampled
    /// every `step` pixels to fit it.
    #[param(minimum = 16, maximum = 8192)]
    max_side: Option<u32>,
}

/// The fitted model for the page's relighting viewer: a little-endian u32 header
/// length, the header (JSON: size, model, camera, lights, the white point), then three
/// RGBA f32 textures: (surface point, valid), (normal, F0), (albedo, roughness).
#[utoipa::path(get, path = "/api/v1/sessions/{id}/model", tag = "data", params(("id" = String, Path, description = "The session id"), ModelQuery), responses((status = 200, description = "Header and textures of the fitted model", body = Binary, content_type = "application/octet-stream"), (status = 400, description = "A bad size", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Not completed", body = ProblemBody, content_type = "application/problem+json"), (status = 500, description = "The model could not be read", body = ProblemBody, content_type = "application/problem+json")))]
async fn viewer_model(
    AxumState(sessions): Shared,
    Path(id): Path<String>,
    query: Result<axum::extract::Query<ModelQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, Problem> {
    let axum::extract::Query(q) = query.map_err(|e| {
        Problem::new(
            StatusCode::BAD_REQUEST,
            "bad size",
            format!("{}: give ?max_side=N pixels", e.body_text()),
        )
    })?;
    let max_side = q.max_side.unwrap_or(1024);
    if !(16..=8192).contains(&max_side) {
        return Err(Problem::new(
            StatusCode::BAD_REQUEST,
            "bad size",
            format!("max_side {max_side} is outside 16..=8192 pixels"),
        ));
    }
    let view = completed(&sessions, &id, "its model can be viewed")?;
    let bytes = blocking(
        StatusCode::INTERNAL_SERVER_ERROR,
        "cannot read the model",
        move || {
            reflectd_reconstruct::pipeline::viewer_model(&view.dir, max_side).map(|m| m.to_bytes())
        },
    )
    .await?;
    Ok(([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response())
}
