//! REST request bodies: the JSON body extractor (content type, size, its share of the decode memory
//! budget) and the parse into a proto message (one object, no trailing bytes, lists capped before they
//! are read, errors naming the field's path). The proto3 JSON mapping itself is pbjson's, generated
//! from the proto, so grpcurl's, `MessageToJson`'s and grpc-gateway's JSON is accepted unchanged.

use std::fmt;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::header;
use serde::Deserialize;
use serde::de::{self, DeserializeOwned, Deserializer, Visitor};

use super::api::Planner;
use super::budget::Reservation;
use super::error::ServiceError;

/// A request body that declared `application/json` (or a `+json` type) and fits `max_request_bytes`,
/// with its share of the decode memory budget, held while the request is served.
#[derive(Debug)]
pub(super) struct JsonBody {
    bytes: Bytes,
    _held: Reservation,
}

impl JsonBody {
    /// The body's bytes.
    pub(super) fn bytes(&self) -> &Bytes {
        &self.bytes
    }
}

/// Memory a JSON body of `n` bytes may hold once parsed and validated: the body, and per list entry
/// (at least 3 bytes, `{},`) at most 48 bytes parsed and 96 in the snapshot; no list is longer than
/// `list_cap` and a body has three.
fn parsed_bytes(n: usize, list_cap: usize) -> usize {
    let entries = (n / 3).min(list_cap.saturating_mul(3));
    n.saturating_add(entries.saturating_mul(48 + 96))
}

impl FromRequest<Arc<Planner>> for JsonBody {
    type Rejection = ServiceError;

    async fn from_request(request: Request, planner: &Arc<Planner>) -> Result<Self, ServiceError> {
        let declared = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok());
        let essence = declared.unwrap_or("").split(';').next().unwrap_or("").trim().to_ascii_lowercase();
        if essence != "application/json"
            && !(essence.starts_with("application/") && essence.ends_with("+json"))
        {
            return Err(ServiceError::UnsupportedMediaType(match declared {
                Some(_) => "the body must be JSON, sent with `content-type: application/json`".into(),
                None => "no content-type; send the body with `content-type: application/json`".into(),
            }));
        }
        match Bytes::from_request(request, planner).await {
            Ok(bytes) => {
                let cap = planner.limits().max_list_len();
                let held = planner.reserve_decode_memory(parsed_bytes(bytes.len(), cap))?;
                Ok(Self { bytes, _held: held })
            }
            Err(rejection) if rejection.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE => {
                Err(ServiceError::TooLarge(format!(
                    "the request body is over {} bytes, the limit (max_request_bytes)",
                    planner.limits().max_request_bytes
                )))
            }
            Err(rejection) => Err(ServiceError::invalid("body", rejection.body_text())),
        }
    }
}

/// Parses a whole JSON body into a proto message (pbjson's proto3 JSON mapping): the body must be one
/// object with nothing but whitespace after it, no list in it may be longer than `list_cap` (checked in a
/// first pass that allocates nothing, so a body of empty objects cannot inflate past the size limits
/// before validation), and errors name the path of the offending field.
pub(super) fn parse<T: DeserializeOwned>(body: &Bytes, list_cap: usize) -> Result<T, ServiceError> {
    let located = |e: serde_path_to_error::Error<serde_json::Error>| {
        let path = e.path().to_string();
        ServiceError::invalid(if path == "." { "body".into() } else { path }, e.into_inner().to_string())
    };
    struct Reset(usize);
    impl Drop for Reset {
        fn drop(&mut self) {
            LIST_CAP.with(|c| c.set(self.0));
        }
    }
    let reset = Reset(LIST_CAP.with(|c| c.replace(list_cap)));
    let mut de = serde_json::Deserializer::from_slice(body);
    serde_path_to_error::deserialize::<_, Body>(&mut de).map_err(located)?;
    drop(reset);
    let mut de = serde_json::Deserializer::from_slice(body);
    let value: T = serde_path_to_error::deserialize(&mut de).map_err(located)?;
    de.end().map_err(|e| {
        ServiceError::invalid("body", format!("trailing characters after the JSON value: {e}"))
    })?;
    Ok(value)
}

thread_local! {
    /// The longest list [`parse`] on this thread accepts; set for the duration of its first pass.
    static LIST_CAP: std::cell::Cell<usize> = const { std::cell::Cell::new(usize::MAX) };
}

/// A body walked without keeping it: one object, no list longer than the cap.
struct Body;

impl<'de> Deserialize<'de> for Body {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let cap = LIST_CAP.with(std::cell::Cell::get);
        d.deserialize_any(ShapeVisitor { cap, top: true }).map(|Shape| Body)
    }
}

/// A JSON value walked without keeping it.
struct Shape;

/// A nested value, with the list cap.
#[derive(Clone, Copy)]
struct ShapeSeed(usize);

impl<'de> de::DeserializeSeed<'de> for ShapeSeed {
    type Value = Shape;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Shape, D::Error> {
        d.deserialize_any(ShapeVisitor { cap: self.0, top: false })
    }
}

struct ShapeVisitor {
    cap: usize,
    /// The body itself, which must be an object.
    top: bool,
}

impl ShapeVisitor {
    fn scalar<E: de::Error>(&self, what: de::Unexpected<'_>) -> Result<Shape, E> {
        if self.top { Err(E::invalid_type(what, &"a JSON object")) } else { Ok(Shape) }
    }
}

impl<'de> Visitor<'de> for ShapeVisitor {
    type Value = Shape;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.top { "a JSON object" } else { "a JSON value" })
    }

    fn visit_bool<E: de::Error>(self, v: bool) -> Result<Shape, E> {
        self.scalar(de::Unexpected::Bool(v))
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<Shape, E> {
        self.scalar(de::Unexpected::Signed(v))
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Shape, E> {
        self.scalar(de::Unexpected::Unsigned(v))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Shape, E> {
        self.scalar(de::Unexpected::Float(v))
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<Shape, E> {
        self.scalar(de::Unexpected::Str(v))
    }

    fn visit_unit<E: de::Error>(self) -> Result<Shape, E> {
        self.scalar(de::Unexpected::Unit)
    }

    fn visit_seq<A: de::SeqAccess<'de>>(self, mut seq: A) -> Result<Shape, A::Error> {
        if self.top {
            return Err(de::Error::invalid_type(de::Unexpected::Seq, &"a JSON object"));
        }
        let mut n = 0usize;
        while seq.next_element_seed(ShapeSeed(self.cap))?.is_some() {
            n += 1;
            if n > self.cap {
                return Err(de::Error::custom(format!(
                    "more than {} entries, the most any list may have",
                    self.cap
                )));
            }
        }
        Ok(Shape)
    }

    fn visit_map<A: de::MapAccess<'de>>(self, mut map: A) -> Result<Shape, A::Error> {
        while map.next_key::<de::IgnoredAny>()?.is_some() {
            map.next_value_seed(ShapeSeed(self.cap))?;
        }
        Ok(Shape)
    }
}
