//! The HTTP side: the page and its script from the binary, server-sent events with the
//! updates, the last update as JSON, and the e-stop.

use std::convert::Infallible;
use std::future::IntoFuture;
use std::time::Duration;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::IntoResponse;
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::Stream;
use react_runtime::{estop, Shutdown};
use serde::Deserialize;
use serde_json::json;
use tokio::sync::broadcast::error::RecvError;
use tracing::{info, warn};

use crate::node::Shared;

const INDEX: &str = include_str!("../assets/index.html");
const SCRIPT: &str = include_str!("../assets/monitor.js");
const STYLE: &str = include_str!("../assets/monitor.css");
/// Longest operator name or reason the e-stop takes.
const MAX_TEXT: usize = 200;
/// How long open pages may hold the server after shutdown.
const CLOSE: Duration = Duration::from_secs(2);

pub fn router(shared: Shared) -> Router {
    Router::new()
        .route("/", get(|| async { asset("text/html; charset=utf-8", INDEX) }))
        .route("/monitor.js", get(|| async { asset("text/javascript; charset=utf-8", SCRIPT) }))
        .route("/monitor.css", get(|| async { asset("text/css; charset=utf-8", STYLE) }))
        .route("/events", get(events))
        .route("/api/state", get(state))
        .route("/api/estop", post(engage))
        .with_state(shared)
}

pub async fn serve(listener: tokio::net::TcpListener, shared: Shared, shutdown: Shutdown) -> std::io::Result<()> {
    let closing = shutdown.clone();
    let server =
        axum::serve(listener, router(shared)).with_graceful_shutdown(async move { closing.wait().await }).into_future();
    tokio::pin!(server);
    tokio::select! {
        r = &mut server => r,
        // Event streams end on shutdown; this bounds a client that does not hang up.
        _ = async { shutdown.wait().await; tokio::time::sleep(CLOSE).await } => Ok(()),
    }
}

fn asset(content_type: &'static str, body: &'static str) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "no-cache")], body)
}

/// Updates as server-sent events (`update`, and `lagged` with the number a slow page
/// lost); the last update first, so a page paints at once.
async fn events(State(s): State<Shared>) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let first = s.last.lock().ok().and_then(|l| l.clone());
    let rx = s.updates.subscribe();
    let stream = futures_util::stream::unfold((rx, first, s), |(mut rx, first, s)| async move {
        if let Some(f) = first {
            return Some((Ok(Event::default().event("update").data(&*f)), (rx, None, s)));
        }
        let event = tokio::select! {
            _ = s.shutdown.wait() => return None,
            r = rx.recv() => match r {
                Ok(json) => Event::default().event("update").data(&*json),
                // The page counts and shows what it lost; the bus is not slowed.
                Err(RecvError::Lagged(n)) => Event::default().event("lagged").data(n.to_string()),
                Err(RecvError::Closed) => return None,
            },
        };
        Some((Ok(event), (rx, None, s)))
    });
    Sse::new(stream).keep_alive(KeepAlive::default())
}

/// The last update (JSON), for scripts and health checks.
async fn state(State(s): State<Shared>) -> impl IntoResponse {
    match s.last.lock().ok().and_then(|l| l.clone()) {
        Some(json) => (StatusCode::OK, [(header::CONTENT_TYPE, "application/json")], json.to_string()),
        None => (
            StatusCode::SERVICE_UNAVAILABLE,
            [(header::CONTENT_TYPE, "application/json")],
            json!({"error": format!("nothing received from rig {} yet", s.rig)}).to_string(),
        ),
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EstopRequest {
    #[serde(default)]
    operator: String,
    #[serde(default)]
    reason: String,
}

/// Engages the rig's e-stop. Never refused for a missing name (a stop must always be
/// available); the name, when given, is recorded as the latch's source. Only JSON bodies
/// are taken, so another site's form cannot post here without the browser's CORS check.
async fn engage(State(s): State<Shared>, Json(req): Json<EstopRequest>) -> impl IntoResponse {
    let (operator, reason) = (req.operator.trim(), req.reason.trim());
    if operator.chars().count() > MAX_TEXT || reason.chars().count() > MAX_TEXT {
        // Still a stop: the text is cut, never the stop.
        warn!("e-stop request with over-long operator or reason: cut to {MAX_TEXT} characters");
    }
    let cut = |t: &str| t.chars().take(MAX_TEXT).collect::<String>();
    let source = match operator {
        "" => "monitor page (no operator named)".to_string(),
        name => format!("monitor page ({})", cut(name)),
    };
    let reason = if reason.is_empty() { "e-stop button on the monitoring page".to_string() } else { cut(reason) };
    info!(rig = %s.rig, %source, %reason, "e-stop requested from the page");
    match estop::engage(&s.bus, &s.rig, &source, &reason).await {
        Ok(st) => (StatusCode::OK, Json(json!({"latched": true, "latch": st.latch}))),
        Err(e) => (StatusCode::SERVICE_UNAVAILABLE, Json(json!({"latched": false, "error": format!("{e:#}")}))),
    }
}
