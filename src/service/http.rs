//! The REST transport: the proto's messages as JSON bodies (the proto3 JSON mapping) to and from the
//! internal API, the one route table that both the router and the OpenAPI document are built from, and
//! [`ServiceError`] to HTTP statuses with a JSON error body (the one place that mapping lives).

use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, delete, get, post};
use axum::{Json, Router};
use serde_json::{Value, json};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;

use super::api::Planner;
use super::error::{ServiceError, bounded};
use super::json::{JsonBody, parse};
use super::limits::Limits;
use super::messages::{self as m, pb};
use super::openapi::{self, Answer, Route, Verb};

/// The HTTP status, the error code and the field at fault of `e`: the one place this mapping lives.
fn status_of(e: &ServiceError) -> (StatusCode, &'static str, Option<String>) {
    match e {
        ServiceError::InvalidArgument { field, .. } => {
            (StatusCode::BAD_REQUEST, "INVALID_ARGUMENT", Some(field.clone()))
        }
        ServiceError::NotFound(_) => (StatusCode::NOT_FOUND, "NOT_FOUND", None),
        ServiceError::AlreadyExists(_) => (StatusCode::CONFLICT, "ALREADY_EXISTS", None),
        ServiceError::ResourceExhausted(_) => (StatusCode::TOO_MANY_REQUESTS, "RESOURCE_EXHAUSTED", None),
        ServiceError::TooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "RESOURCE_EXHAUSTED", None),
        ServiceError::UnsupportedMediaType(_) => {
            (StatusCode::UNSUPPORTED_MEDIA_TYPE, "INVALID_ARGUMENT", Some("content-type".into()))
        }
        ServiceError::Unauthenticated(_) => (StatusCode::UNAUTHORIZED, "UNAUTHENTICATED", None),
        ServiceError::DeadlineExceeded(_) => (StatusCode::GATEWAY_TIMEOUT, "DEADLINE_EXCEEDED", None),
        ServiceError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "UNAVAILABLE", None),
        ServiceError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "INTERNAL", None),
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        let (status, code, field) = status_of(&self);
        let mut response = error_response(status, code, field, &self.to_string());
        if status == StatusCode::TOO_MANY_REQUESTS {
            // Every budget behind a 429 frees within seconds (a worker slot, a finished job's storage).
            response.headers_mut().insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
        }
        response
    }
}

/// The documented error body of `e`, as JSON (for a stream's final event).
fn error_json(e: &ServiceError) -> Value {
    let (_, code, field) = status_of(e);
    json!({ "error": { "code": code, "field": field, "message": e.to_string() } })
}

/// The documented error body, `{"error": {"code", "field", "message"}}`, with `status`.
pub(super) fn error_response(
    status: StatusCode,
    code: &str,
    field: Option<String>,
    message: &str,
) -> Response {
    let body = json!({ "error": { "code": code, "field": field, "message": message } });
    (status, Json(body)).into_response()
}

/// The shortest `X-Timeout-Ms`: below it a request could time out on scheduling noise alone, which a
/// client would read as the server's failure (504).
const MIN_TIMEOUT_MS: u64 = 100;

/// The longest `X-Timeout-Ms`: an hour.
const MAX_TIMEOUT_MS: u64 = 3_600_000;

/// The request's deadline from its `X-Timeout-Ms` header (the server's default without one).
fn deadline_of(planner: &Planner, headers: &HeaderMap) -> Result<Instant, ServiceError> {
    let Some(value) = headers.get("x-timeout-ms") else {
        return Ok(planner.deadline(None));
    };
    let ms: u64 = value
        .to_str()
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .filter(|ms| (MIN_TIMEOUT_MS..=MAX_TIMEOUT_MS).contains(ms))
        .ok_or_else(|| {
            ServiceError::invalid(
                "X-Timeout-Ms",
                format!("expected a whole number of milliseconds from {MIN_TIMEOUT_MS} to {MAX_TIMEOUT_MS}"),
            )
        })?;
    Ok(planner.deadline(Some(Duration::from_millis(ms))))
}

async fn next_actions(
    State(planner): State<Arc<Planner>>,
    headers: HeaderMap,
    body: JsonBody,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let spec = m::next_actions_spec(parse(body.bytes(), planner.limits().max_list_len())?)?;
    Ok(Json(m::next_actions_pb(planner.next_actions(spec, deadline).await?)).into_response())
}

async fn plan_routes(
    State(planner): State<Arc<Planner>>,
    headers: HeaderMap,
    body: JsonBody,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let spec = m::plan_spec(parse(body.bytes(), planner.limits().max_list_len())?)?;
    Ok(Json(m::plan_pb(&planner.plan_routes(spec, deadline).await?)).into_response())
}

async fn create_plan_job(
    State(planner): State<Arc<Planner>>,
    headers: HeaderMap,
    body: JsonBody,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let spec = m::plan_spec(parse(body.bytes(), planner.limits().max_list_len())?)?;
    Ok(Json(m::job_pb(planner.create_plan_job(spec, deadline).await?)).into_response())
}

async fn get_plan_job(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(m::job_pb(planner.get_plan_job(&id).await?)).into_response())
}

async fn cancel_plan_job(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(m::job_pb(planner.cancel_plan_job(&id).await?)).into_response())
}

/// A message as one Server-Sent Event's data.
fn event_of<T: serde::Serialize>(name: &'static str, message: &T) -> Result<Event, axum::Error> {
    Event::default().event(name).json_data(message)
}

async fn plan_job_events(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    let rx = planner.watch_plan_job(&id).await?;
    let stream = ReceiverStream::new(rx).map(|job| event_of("job", &m::job_pb(job)));
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()).into_response())
}

async fn create_mission(
    State(planner): State<Arc<Planner>>,
    headers: HeaderMap,
    body: JsonBody,
) -> Result<Response, ServiceError> {
    let deadline = deadline_of(&planner, &headers)?;
    let spec = m::mission_spec(parse(body.bytes(), planner.limits().max_list_len())?)?;
    Ok(Json(m::mission_pb(planner.create_mission(spec, deadline).await?)).into_response())
}

/// `ListMissions`' query: its request message's fields, by their JSON or proto names.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    #[serde(default, alias = "page_size")]
    #[serde(rename = "pageSize")]
    page_size: Option<String>,
    #[serde(default, alias = "page_token")]
    #[serde(rename = "pageToken")]
    page_token: Option<String>,
}

async fn list_missions(
    State(planner): State<Arc<Planner>>,
    query: Result<Query<ListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ServiceError> {
    let Query(query) = query.map_err(|e| ServiceError::invalid("query", e.body_text()))?;
    let page_size = match query.page_size.as_deref() {
        None => 0,
        Some(text) => text.parse::<u32>().map_err(|_| {
            ServiceError::invalid("page_size", "expected a whole number from 0 to 4294967295")
        })?,
    };
    let token = query.page_token.unwrap_or_default();
    Ok(Json(m::missions_pb(planner.list_missions(page_size as usize, &token).await?)).into_response())
}

async fn get_mission(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(m::mission_pb(planner.get_mission(&id).await?)).into_response())
}

async fn get_mission_site(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(pb::Snapshot::from(&*planner.get_mission_site(&id).await?)).into_response())
}

async fn delete_mission(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(m::mission_pb(planner.delete_mission(&id).await?)).into_response())
}

/// `WatchMission`'s query: its request message's field beside the path's id.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct WatchQuery {
    #[serde(default, alias = "after_event_id")]
    #[serde(rename = "afterEventId")]
    after_event_id: Option<String>,
}

/// An event id from the query or the SSE `Last-Event-ID` header (the query wins).
fn after_event_id(query: Option<&str>, headers: &HeaderMap) -> Result<Option<u64>, ServiceError> {
    let (field, text) = match (query, headers.get("last-event-id")) {
        (Some(text), _) => ("after_event_id", text),
        (None, Some(header)) => (
            "Last-Event-ID",
            header.to_str().map_err(|_| ServiceError::invalid("Last-Event-ID", "not visible ASCII"))?,
        ),
        (None, None) => return Ok(None),
    };
    text.trim().parse::<u64>().map(Some).map_err(|_| {
        ServiceError::invalid(field, "expected an event id, a whole number from 0 to 18446744073709551615")
    })
}

async fn mission_events(
    State(planner): State<Arc<Planner>>,
    Path(id): Path<String>,
    query: Result<Query<WatchQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Response, ServiceError> {
    let Query(query) = query.map_err(|e| ServiceError::invalid("query", e.body_text()))?;
    let after = after_event_id(query.after_event_id.as_deref(), &headers)?;
    let rx = planner.watch_mission(&id, after).await?;
    // A final `error` event (the documented error body) tells a watcher why the stream ends early. Each
    // step carries its event id as the SSE id, so a reconnecting EventSource resumes after it.
    let stream = ReceiverStream::new(rx).map(|item| match item {
        Ok(e) => {
            let id = e.event_id.to_string();
            event_of("step", &m::event_pb(e)).map(|event| event.id(id))
        }
        Err(e) => Event::default().event("error").json_data(error_json(&e)),
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()).into_response())
}

/// OpenMetrics for scrapers that ask for it (Prometheus does), the Prometheus text format otherwise;
/// each labelled with its own content type.
async fn metrics(State(planner): State<Arc<Planner>>, headers: HeaderMap) -> Response {
    use super::metrics::{OPENMETRICS_CONTENT_TYPE, PROMETHEUS_CONTENT_TYPE, prometheus_text};
    let wants_openmetrics = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.contains("application/openmetrics-text"));
    let text = planner.metrics_text();
    if wants_openmetrics {
        ([(header::CONTENT_TYPE, OPENMETRICS_CONTENT_TYPE)], text).into_response()
    } else {
        ([(header::CONTENT_TYPE, PROMETHEUS_CONTENT_TYPE)], prometheus_text(&text)).into_response()
    }
}

async fn list_sites(State(planner): State<Arc<Planner>>) -> Response {
    Json(m::sites_pb(planner.list_sites())).into_response()
}

async fn get_site(
    State(planner): State<Arc<Planner>>,
    Path(name): Path<String>,
) -> Result<Response, ServiceError> {
    Ok(Json(pb::Snapshot::from(&*planner.get_site(&name)?)).into_response())
}

async fn list_models(State(planner): State<Arc<Planner>>) -> Response {
    Json(m::models_pb(&planner.models())).into_response()
}

async fn reload_models(
    State(planner): State<Arc<Planner>>,
    body: JsonBody,
) -> Result<Response, ServiceError> {
    let _: pb::ReloadModelsRequest = parse(body.bytes(), planner.limits().max_list_len())?;
    let set = planner.reload_models().await?;
    Ok(Json(m::models_pb(&set)).into_response())
}

/// Ready once the models are loaded (the planner exists only then) and while the state store answers;
/// 503 once shutting down or while the store is unreachable.
async fn readyz(State(planner): State<Arc<Planner>>) -> Response {
    if planner.is_shutting_down() {
        return (StatusCode::SERVICE_UNAVAILABLE, Json(json!({ "status": "shutting_down" }))).into_response();
    }
    if !planner.store_ready() {
        let body = json!({ "status": "store_unavailable", "store": planner.store_description() });
        return (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response();
    }
    let models = planner.models();
    let default = &models.models[models.default].name;
    let body = json!({ "status": "ready", "default_model": default, "store": planner.store_description() });
    Json(body).into_response()
}

/// The OpenAPI document, generated once from the route table and the proto's descriptors.
fn openapi_text() -> &'static str {
    static TEXT: OnceLock<String> = OnceLock::new();
    TEXT.get_or_init(|| match openapi_document() {
        Ok(doc) => doc.to_string(),
        // Built from the compiled-in descriptors and table: a failure is a bug the tests catch.
        Err(e) => json!({ "error": { "code": "INTERNAL", "field": null, "message": e } }).to_string(),
    })
}

/// The OpenAPI document of [`routes`].
pub fn openapi_document() -> Result<Value, String> {
    openapi::document(&openapi::Descriptors::decode(pb::FILE_DESCRIPTOR_SET)?, &routes())
}

async fn openapi_json() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], openapi_text()).into_response()
}

/// The paths of [`routes`], built once: the metrics label every request by them, and building the table
/// (its handlers) per request would allocate on the hot path.
pub fn route_paths() -> &'static [&'static str] {
    static PATHS: OnceLock<Vec<&'static str>> = OnceLock::new();
    PATHS.get_or_init(|| routes().iter().map(|r| r.path).collect())
}

/// A REST route with its handler.
pub type RestRoute = Route<MethodRouter<Arc<Planner>>>;

/// Every REST route, the one table the router, the OpenAPI document and the metrics labels come from.
pub fn routes() -> Vec<RestRoute> {
    let rpc = |verb, path, rpc, answer, timeout, handler| Route {
        verb,
        path,
        rpc: Some(rpc),
        answer,
        summary: "",
        timeout,
        handler,
    };
    let probe = |path, summary, answer, handler| Route {
        verb: Verb::Get,
        path,
        rpc: None,
        answer,
        summary,
        timeout: false,
        handler,
    };
    use Answer::{Events, Message, Probe, Text};
    use Verb::{Delete, Get, Post};
    vec![
        rpc(Post, "/v1/next-actions", "NextActions", Message, true, post(next_actions)),
        rpc(Post, "/v1/plans", "PlanRoutes", Message, true, post(plan_routes)),
        rpc(Post, "/v1/plan-jobs", "CreatePlanJob", Message, true, post(create_plan_job)),
        rpc(Get, "/v1/plan-jobs/{id}", "GetPlanJob", Message, false, get(get_plan_job)),
        rpc(Get, "/v1/plan-jobs/{id}/events", "WatchPlanJob", Events("job"), false, get(plan_job_events)),
        rpc(Delete, "/v1/plan-jobs/{id}", "CancelPlanJob", Message, false, delete(cancel_plan_job)),
        rpc(Post, "/v1/missions", "CreateMission", Message, true, post(create_mission)),
        rpc(Get, "/v1/missions", "ListMissions", Message, false, get(list_missions)),
        rpc(Get, "/v1/missions/{id}", "GetMission", Message, false, get(get_mission)),
        rpc(Delete, "/v1/missions/{id}", "DeleteMission", Message, false, delete(delete_mission)),
        rpc(Get, "/v1/missions/{id}/events", "WatchMission", Events("step"), false, get(mission_events)),
        rpc(Get, "/v1/missions/{id}/site", "GetMissionSite", Message, false, get(get_mission_site)),
        rpc(Get, "/v1/sites", "ListSites", Message, false, get(list_sites)),
        rpc(Get, "/v1/sites/{name}", "GetSite", Message, false, get(get_site)),
        rpc(Get, "/v1/models", "ListModels", Message, false, get(list_models)),
        rpc(Post, "/v1/models/reload", "ReloadModels", Message, false, post(reload_models)),
        probe(
            "/healthz",
            "Liveness: the process answers.",
            Probe(r#"{"type": "object", "properties": {"status": {"const": "alive"}}}"#),
            get(|| async { Json(json!({ "status": "alive" })) }),
        ),
        probe(
            "/readyz",
            "Readiness: the models are loaded and the server is not shutting down.",
            Probe(
                r#"{"type": "object", "properties": {"status": {"enum": ["ready"]}, "default_model": {"type": "string"}, "store": {"type": "string"}}}"#,
            ),
            get(readyz),
        ),
        probe(
            "/metrics",
            "Prometheus metrics (OpenMetrics when asked for).",
            Text("text/plain"),
            get(metrics),
        ),
        probe("/openapi.json", "This document.", Text("application/json"), get(openapi_json)),
        probe("/ui/", "The dashboard, a page calling this API.", Text("text/html"), get(super::ui::index)),
        probe("/ui/app.js", "The dashboard's script.", Text("text/javascript"), get(super::ui::script)),
        probe("/ui/app.css", "The dashboard's style.", Text("text/css"), get(super::ui::style)),
    ]
}

/// A wrong method on a known route gets the JSON error body too (axum's 405 has an empty body); the
/// `Allow` header stays.
async fn json_method_not_allowed(request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let method = request.method().clone();
    let response = next.run(request).await;
    if response.status() != StatusCode::METHOD_NOT_ALLOWED
        || response.headers().contains_key(header::CONTENT_TYPE)
    {
        return response;
    }
    let (mut parts, _) = response.into_parts();
    let message = format!("method {} is not allowed here", bounded(method.as_str(), 32));
    let json = error_response(StatusCode::METHOD_NOT_ALLOWED, "METHOD_NOT_ALLOWED", None, &message);
    let (json_parts, body) = json.into_parts();
    parts.headers.extend(json_parts.headers);
    Response::from_parts(parts, body)
}

/// The REST router over `planner`, from [`routes`].
pub fn router(planner: Arc<Planner>) -> Router {
    let limit = planner.limits().max_request_bytes;
    let mut router = Router::new();
    for route in routes() {
        router = router.route(route.path, route.handler);
    }
    router
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::from_fn(json_method_not_allowed))
        .with_state(planner)
}

/// A domain snapshot in the REST wire form (the `snapshot` field of a request), for clients: the
/// `covplan request` command and the tests.
pub fn snapshot_json(snap: &crate::core::Snapshot) -> Value {
    serde_json::to_value(pb::Snapshot::from(snap)).unwrap_or(Value::Null)
}

/// A `POST /v1/next-actions` body parsed and its snapshot validated, as the route does before any work:
/// for the fuzz target of the REST decoder.
pub fn decode_next_actions_json(body: &[u8], limits: &Limits) -> Result<crate::core::Snapshot, ServiceError> {
    let req: pb::NextActionsRequest =
        parse(&axum::body::Bytes::copy_from_slice(body), limits.max_list_len())?;
    m::snapshot_input(req.snapshot)?.validate(limits)
}
