//! The dashboard: a single page and its script and style, embedded in the binary (so they are versioned
//! with it and need no network), served at `/ui/` without a token. The page itself asks for the token
//! and calls the public REST API with it, so it is also the API's reference client.

use axum::http::header;
use axum::response::{IntoResponse, Response};

const INDEX: &str = include_str!("ui/index.html");
const SCRIPT: &str = include_str!("ui/app.js");
const STYLE: &str = include_str!("ui/app.css");

fn asset(media: &'static str, body: &'static str) -> Response {
    // Revalidated on every load: a new binary serves new assets at the same paths.
    ([(header::CONTENT_TYPE, media), (header::CACHE_CONTROL, "no-cache")], body).into_response()
}

/// `GET /ui/`: the page.
pub(crate) async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX)
}

/// `GET /ui/app.js`: its script.
pub(crate) async fn script() -> Response {
    asset("text/javascript; charset=utf-8", SCRIPT)
}

/// `GET /ui/app.css`: its style.
pub(crate) async fn style() -> Response {
    asset("text/css; charset=utf-8", STYLE)
}
