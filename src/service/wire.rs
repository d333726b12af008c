//! gRPC messages checked before they are decoded: a middleware reads the one frame of a unary call
//! (refusing it past the size the limits imply with `RESOURCE_EXHAUSTED`), counts the snapshot's
//! waypoints, edges and robots in the raw protobuf, and refuses over-limit or malformed messages before
//! prost allocates anything; and the codec, so that protobuf that fails to decode is `INVALID_ARGUMENT`
//! rather than tonic's `INTERNAL`.

use std::marker::PhantomData;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use prost::Message;
use prost::bytes::Buf;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

use super::api::Planner;
use super::decode::{self, Value, packed_varints};
use super::error::ServiceError;
use super::limits::Limits;

/// A gRPC request, by its content type.
pub(super) fn is_grpc(request: &Request) -> bool {
    request
        .headers()
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/grpc"))
}

/// Protobuf bytes of one waypoint at most (tag and length, a 10-byte varint id, two doubles, two bools),
/// one edge (tag and length, two 10-byte varints, a length) or one robot (three varints): the decode limit
/// follows from the counts.
const WAYPOINT_BYTES: usize = 2 + 11 + 9 + 9 + 2 + 2 + 4;
const PAIR_BYTES: usize = 2 + 11 + 11 + 11 + 2;
/// Room for the strings and scalars beside the snapshot (model and mission names, ids, options).
const OTHER_BYTES: usize = 64 * 1024;

/// The largest gRPC message `limits` can accept: a snapshot at every size limit, or `max_request_bytes`
/// if smaller.
pub(crate) fn max_message_bytes(limits: &Limits) -> usize {
    let snapshot = limits
        .max_waypoints
        .saturating_mul(WAYPOINT_BYTES)
        .saturating_add(limits.max_edges.saturating_add(limits.max_robots).saturating_mul(PAIR_BYTES));
    snapshot.saturating_add(OTHER_BYTES).min(limits.max_request_bytes)
}

/// The snapshot's field number in each request that carries one.
fn snapshot_field(path: &str) -> Option<u32> {
    match path.rsplit('/').next()? {
        "NextActions" | "PlanRoutes" | "CreatePlanJob" => Some(1),
        "CreateMission" => Some(2),
        _ => None,
    }
}

/// The fields of one protobuf message, as `(field number, payload of a length-delimited field)`; errors
/// on malformed wire data.
fn for_each_field<'a>(
    bytes: &'a [u8],
    mut f: impl FnMut(u32, Option<&'a [u8]>) -> Result<(), String>,
) -> Result<(), String> {
    decode::for_each_field(bytes, |field| {
        f(field.number, if let Value::Bytes(payload) = field.value { Some(payload) } else { None })
    })
}

/// Bytes a request holds while it is served, from its message size and counts: the message, its prost
/// structs, the snapshot input and the validated snapshot (a few words per waypoint, edge and robot).
fn decoded_bytes(message_len: usize, [waypoints, edges, robots]: [usize; 3]) -> usize {
    message_len + waypoints * (48 + 40 + 96) + (edges + robots) * (24 + 16 + 32)
}

/// Checks the snapshot inside a request message against the size limits, without decoding it; returns
/// the memory serving it will hold.
pub(super) fn check_request(
    message: &[u8],
    snapshot_field: u32,
    limits: &Limits,
) -> Result<usize, ServiceError> {
    let malformed = |why: String| ServiceError::invalid("message", format!("malformed protobuf: {why}"));
    let mut snapshot = None;
    // NextActions' `decide_for` (field 4; packed, or one varint per entry): a list that decodes to 8
    // bytes an entry, so it is bounded too. Field 4 of the other requests with a snapshot in field 1 is a
    // single varint (a seed), never over the limit.
    let mut listed = 0usize;
    for_each_field(message, |field, payload| {
        if field == snapshot_field {
            snapshot = payload;
        } else if field == 4 && snapshot_field == 1 {
            listed += payload.map_or(1, packed_varints);
        }
        Ok(())
    })
    .map_err(malformed)?;
    if listed > limits.max_robots {
        return Err(ServiceError::invalid(
            "decide_for",
            format!("{listed} entries, the limit is {} (max_robots)", limits.max_robots),
        ));
    }
    let Some(snapshot) = snapshot else { return Ok(decoded_bytes(message.len(), [0; 3])) };
    let mut counts = [0usize; 3];
    // The columnar form: entries per column of `waypoint_columns` (a message field sent twice merges, so
    // its columns add up), and the ids of `edge_pairs`.
    let mut columns = [0usize; 5];
    let (mut pair_ids, mut lengths) = (0usize, 0usize);
    for_each_field(snapshot, |field, payload| {
        match field {
            1..=3 => counts[field as usize - 1] += 1,
            4 => {
                for_each_field(payload.unwrap_or_default(), |column, packed| {
                    if (1..=5).contains(&column) {
                        columns[column as usize - 1] += match (column, packed) {
                            (_, None) => 1,
                            (2 | 3, Some(p)) => p.len() / 8,
                            (_, Some(p)) => packed_varints(p),
                        };
                    }
                    Ok(())
                })?;
            }
            5 => pair_ids += payload.map_or(1, packed_varints),
            6 => lengths += payload.map_or(1, |p| p.len() / 8),
            _ => {}
        }
        Ok(())
    })
    .map_err(malformed)?;
    let (column_rows, pairs) = (columns.into_iter().max().unwrap_or(0), pair_ids.div_ceil(2));
    let limits_of = [
        ("snapshot.waypoints", counts[0], limits.max_waypoints),
        ("snapshot.waypoint_columns", column_rows, limits.max_waypoints),
        ("snapshot.edges", counts[1], limits.max_edges),
        ("snapshot.edge_pairs", pairs, limits.max_edges),
        ("snapshot.edge_lengths", lengths, limits.max_edges),
        ("snapshot.robots", counts[2], limits.max_robots),
    ];
    for (field, n, max) in limits_of {
        if n > max {
            let what = if field.ends_with("pairs") { "pairs" } else { "entries" };
            return Err(ServiceError::invalid(field, format!("{n} {what}, the limit is {max}")));
        }
    }
    Ok(decoded_bytes(message.len(), [counts[0] + column_rows, counts[1] + pairs, counts[2]]))
}

/// Reads a unary request's body (at most one frame of [`max_message_bytes`]) and checks it before tonic
/// decodes it. Streams and other services pass through unchanged.
pub(super) async fn precheck(State(planner): State<Arc<Planner>>, request: Request, next: Next) -> Response {
    let Some(field) = snapshot_field(request.uri().path()).filter(|_| is_grpc(&request)) else {
        return next.run(request).await;
    };
    let limits = planner.limits();
    let max = max_message_bytes(limits);
    let (parts, body) = request.into_parts();
    let refuse = |e: ServiceError| Status::from(e).into_http::<Body>().into_response();
    // The frame header (5 bytes) plus one message; a larger body is refused before it is all read.
    let Ok(bytes) = axum::body::to_bytes(body, max + 5).await else {
        return refuse(ServiceError::TooLarge(format!(
            "the message is over {max} bytes, the most the server's size limits allow"
        )));
    };
    if bytes.len() >= 5 {
        let (compressed, len) =
            (bytes[0], u32::from_be_bytes([bytes[1], bytes[2], bytes[3], bytes[4]]) as usize);
        if compressed == 0 {
            if len > max {
                return refuse(ServiceError::TooLarge(format!(
                    "the message is {len} bytes, over {max}, the most the server's size limits allow"
                )));
            }
            match bytes.get(5..5 + len).map(|m| check_request(m, field, limits)) {
                Some(Err(e)) => return refuse(e),
                Some(Ok(need)) => {
                    // Held until the answer is ready: bounds what concurrent decodes hold together.
                    let _held = match planner.reserve_decode_memory(need) {
                        Ok(r) => r,
                        Err(e) => return refuse(e),
                    };
                    return next.run(Request::from_parts(parts, Body::from(bytes))).await;
                }
                None => {}
            }
        }
    }
    next.run(Request::from_parts(parts, Body::from(bytes))).await
}

/// `tonic_prost::ProstCodec` with decode failures reported as `INVALID_ARGUMENT`: the client sent bad
/// bytes, the server did not fail.
#[derive(Debug, Clone)]
pub(crate) struct CheckedCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for CheckedCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

/// The decoder half of [`CheckedCodec`].
#[derive(Debug)]
pub(crate) struct CheckedDecoder<U>(PhantomData<U>);

/// The encoder half of [`CheckedCodec`].
#[derive(Debug)]
pub(crate) struct CheckedEncoder<T>(PhantomData<T>);

impl<T: Message + Send + 'static, U: Message + Default + Send + 'static> Codec for CheckedCodec<T, U> {
    type Encode = T;
    type Decode = U;
    type Encoder = CheckedEncoder<T>;
    type Decoder = CheckedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        CheckedEncoder(PhantomData)
    }

    fn decoder(&mut self) -> Self::Decoder {
        CheckedDecoder(PhantomData)
    }
}

impl<T: Message> Encoder for CheckedEncoder<T> {
    type Item = T;
    type Error = Status;

    fn encode(&mut self, item: T, buf: &mut EncodeBuf<'_>) -> Result<(), Status> {
        item.encode(buf).map_err(|e| Status::internal(format!("encoding the answer: {e}")))
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

impl<U: Message + Default + 'static> Decoder for CheckedDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        // One contiguous slice (taking the frame's bytes, without a copy): the decoders read it directly,
        // where through `DecodeBuf` every field went through `chunk` and `advance`. That was a third of
        // a 175 000-waypoint NextActions call.
        let bytes = buf.copy_to_bytes(buf.remaining());
        decode::decode_message(bytes.as_ref())
            .map(Some)
            .map_err(|e| Status::invalid_argument(format!("invalid message: malformed protobuf: {e}")))
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::messages::pb;

    #[test]
    fn counts_come_from_the_raw_bytes_and_malformed_bytes_are_refused() {
        let limits = Limits { max_waypoints: 3, ..Limits::default() };
        let snapshot = |n: u64| pb::Snapshot {
            waypoints: (0..n).map(|id| pb::Waypoint { id, ..Default::default() }).collect(),
            edges: vec![pb::Edge { a: 0, b: 1, length: None }],
            robots: vec![pb::Robot { id: 7, waypoint: 0, committed_to: None }],
            ..Default::default()
        };
        let ok = pb::NextActionsRequest {
            snapshot: Some(snapshot(3)),
            model: Some("m".into()),
            ..Default::default()
        };
        check_request(&ok.encode_to_vec(), 1, &limits).unwrap();
        let over = pb::NextActionsRequest { snapshot: Some(snapshot(4)), ..Default::default() };
        let e = check_request(&over.encode_to_vec(), 1, &limits).unwrap_err();
        assert!(
            matches!(&e, ServiceError::InvalidArgument { field, .. } if field == "snapshot.waypoints"),
            "{e}"
        );
        let mission = pb::CreateMissionRequest {
            id: Some("x".into()),
            snapshot: Some(snapshot(4)),
            ..Default::default()
        };
        assert!(check_request(&mission.encode_to_vec(), 2, &limits).is_err());
        let mut cut = ok.encode_to_vec();
        cut.truncate(cut.len() - 1);
        assert!(check_request(&cut, 1, &limits).is_err());
        assert!(check_request(&[0x0f], 1, &limits).is_err());
    }

    #[test]
    fn decide_for_is_bounded_by_max_robots_packed_or_not() {
        let limits = Limits { max_robots: 3, ..Limits::default() };
        let request = |n: u64| pb::NextActionsRequest { decide_for: (0..n).collect(), ..Default::default() };
        check_request(&request(3).encode_to_vec(), 1, &limits).unwrap();
        let e = check_request(&request(4).encode_to_vec(), 1, &limits).unwrap_err();
        assert!(matches!(&e, ServiceError::InvalidArgument { field, .. } if field == "decide_for"), "{e}");
        // Unpacked (one varint field per entry), as a proto3 parser must also accept: counted the same.
        let mut unpacked = Vec::new();
        for id in 0..4u8 {
            unpacked.extend_from_slice(&[4 << 3, id]);
        }
        assert!(check_request(&unpacked, 1, &limits).is_err());
        assert!(check_request(&unpacked[..6], 1, &limits).is_ok());
        // A PlanRoutes seed is field 4 too: one varint, never over.
        let plan = pb::PlanRoutesRequest { seed: 300, ..Default::default() };
        check_request(&plan.encode_to_vec(), 1, &limits).unwrap();
    }

    #[test]
    fn the_decode_limit_follows_the_size_limits() {
        let small = Limits { max_waypoints: 10, max_edges: 10, max_robots: 1, ..Limits::default() };
        assert!(max_message_bytes(&small) < 128 * 1024);
        let default = Limits::default();
        assert!(max_message_bytes(&default) <= default.max_request_bytes);
    }
}
