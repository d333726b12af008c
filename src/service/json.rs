//! REST request bodies as standard tools write them: the JSON body extractor (content type, size, no
//! trailing bytes) and the proto3 JSON mapping's scalars (64-bit integers as strings, `null` for the
//! default, `"NaN"` and `"Infinity"` for doubles), so that grpcurl's, `MessageToJson`'s and grpc-gateway's
//! JSON is accepted as well as plain JSON numbers.

use std::fmt;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::header;
use serde::Deserialize;
use serde::de::{self, DeserializeOwned, Deserializer, Visitor};

use super::api::{Planner, ServiceError};
use super::budget::Reservation;

/// A request body that declared `application/json` (or a `+json` type) and fits `max_request_bytes`,
/// with its share of the decode memory budget, held while the request is served.
#[derive(Debug)]
pub(super) struct JsonBody(pub(super) Bytes, pub(super) Reservation);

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
                Ok(Self(bytes, held))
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

thread_local! {
    /// The longest list [`parse`] on this thread accepts; set for the duration of one parse.
    static LIST_CAP: std::cell::Cell<usize> = const { std::cell::Cell::new(usize::MAX) };
}

/// Parses a whole JSON body, which must be an object: trailing bytes other than whitespace are an error, no list is longer than
/// `list_cap` (so a body of empty objects cannot inflate past the size limits before validation), and
/// errors name the path of the offending field.
pub(super) fn parse<T: DeserializeOwned>(body: &Bytes, list_cap: usize) -> Result<T, ServiceError> {
    struct Reset(usize);
    impl Drop for Reset {
        fn drop(&mut self) {
            LIST_CAP.with(|c| c.set(self.0));
        }
    }
    let _reset = Reset(LIST_CAP.with(|c| c.replace(list_cap)));
    let mut de = serde_json::Deserializer::from_slice(body);
    let value: Obj<T> = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        ServiceError::invalid(if path == "." { "body".into() } else { path }, e.into_inner().to_string())
    })?;
    de.end().map_err(|e| {
        ServiceError::invalid("body", format!("trailing characters after the JSON value: {e}"))
    })?;
    Ok(value.0)
}

/// An unsigned integer of at most `max`: a JSON number, a decimal string (proto3 JSON writes 64-bit
/// integers so), or `null` for 0.
struct Unsigned {
    max: u64,
}

impl Visitor<'_> for Unsigned {
    type Value = u64;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "an integer from 0 to {} (a number or a decimal string)", self.max)
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<u64, E> {
        if v <= self.max { Ok(v) } else { Err(E::invalid_value(de::Unexpected::Unsigned(v), &self)) }
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<u64, E> {
        u64::try_from(v)
            .map_err(|_| E::invalid_value(de::Unexpected::Signed(v), &self))
            .and_then(|v| self.visit_u64(v))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<u64, E> {
        // Proto3 JSON allows exponent notation (`1e3`) for integers, as long as the value is whole.
        if v.fract() == 0.0 && v >= 0.0 && v <= self.max as f64 {
            Ok(v as u64)
        } else {
            Err(E::invalid_value(de::Unexpected::Float(v), &self))
        }
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<u64, E> {
        let n: u64 = v.parse().map_err(|_| E::invalid_value(de::Unexpected::Str(v), &self))?;
        self.visit_u64(n)
    }

    fn visit_unit<E: de::Error>(self) -> Result<u64, E> {
        Ok(0)
    }
}

/// A `uint64` field in the proto3 JSON mapping.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct U64(pub(super) u64);

impl<'de> Deserialize<'de> for U64 {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(Unsigned { max: u64::MAX }).map(Self)
    }
}

/// A `uint32` field in the proto3 JSON mapping.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct U32(pub(super) u32);

impl<'de> Deserialize<'de> for U32 {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // The visitor bounds the value by u32::MAX, so the cast keeps it.
        d.deserialize_any(Unsigned { max: u64::from(u32::MAX) }).map(|v| Self(v as u32))
    }
}

struct Double;

impl Visitor<'_> for Double {
    type Value = f64;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a number (or a numeric string, \"NaN\", \"Infinity\", \"-Infinity\")")
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<f64, E> {
        Ok(v)
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<f64, E> {
        Ok(v as f64)
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<f64, E> {
        Ok(v as f64)
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<f64, E> {
        match v {
            "NaN" => Ok(f64::NAN),
            "Infinity" => Ok(f64::INFINITY),
            "-Infinity" => Ok(f64::NEG_INFINITY),
            _ => v.parse().map_err(|_| E::invalid_value(de::Unexpected::Str(v), &self)),
        }
    }

    fn visit_unit<E: de::Error>(self) -> Result<f64, E> {
        Ok(0.0)
    }
}

/// A `double` field in the proto3 JSON mapping.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct F64(pub(super) f64);

impl<'de> Deserialize<'de> for F64 {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(Double).map(Self)
    }
}

/// Any other field, where proto3 JSON's `null` means the default (false, "", an empty list).
#[derive(Debug, Clone, Default, PartialEq)]
pub(super) struct Or<T>(pub(super) T);

impl<'de, T: Deserialize<'de> + Default> Deserialize<'de> for Or<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Option::<T>::deserialize(d).map(|v| Self(v.unwrap_or_default()))
    }
}

/// A repeated field: `null` is empty, and a list longer than the parse's cap is refused while it is
/// read, before the rest of it is allocated.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct List<T>(pub(super) Vec<T>);

impl<T> Default for List<T> {
    fn default() -> Self {
        Self(Vec::new())
    }
}

struct ListVisitor<T>(std::marker::PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for ListVisitor<T> {
    type Value = List<T>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a list")
    }

    fn visit_seq<A: de::SeqAccess<'de>>(self, mut seq: A) -> Result<List<T>, A::Error> {
        let cap = LIST_CAP.with(std::cell::Cell::get);
        let mut out = Vec::new();
        while let Some(item) = seq.next_element()? {
            if out.len() == cap {
                return Err(de::Error::custom(format!(
                    "more than {cap} entries, the most any list may have"
                )));
            }
            out.push(item);
        }
        Ok(List(out))
    }

    fn visit_unit<E: de::Error>(self) -> Result<List<T>, E> {
        Ok(List(Vec::new()))
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for List<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(ListVisitor(std::marker::PhantomData))
    }
}

/// A message field: only a JSON object (or `null`, read as absent by the `Option` around it). serde's
/// derived structs also take a list of field values, which proto3 JSON does not allow.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Obj<T>(pub(super) T);

struct ObjVisitor<T>(std::marker::PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for ObjVisitor<T> {
    type Value = Obj<T>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a JSON object")
    }

    fn visit_map<A: de::MapAccess<'de>>(self, map: A) -> Result<Obj<T>, A::Error> {
        T::deserialize(de::value::MapAccessDeserializer::new(map)).map(Obj)
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Obj<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_map(ObjVisitor(std::marker::PhantomData))
    }
}
