//! Protobuf wire reading shared by the pre-decode checks and the request decoder: a field walker over
//! raw bytes, and the decoder of the requests that carry a snapshot, which reads the columnar
//! snapshot's packed columns (ids, positions, flags, edge pairs, lengths) straight into vectors sized
//! from the bytes and leaves every other field to prost.
//!
//! Why not prost for those columns: prost pushes a packed field's entries one by one into a vector
//! that grows by doubling. On a 208 672-waypoint, 50-robot `NextActions` call (release build, the
//! large-snapshot benchmark in the README) that was 27 % of the server's CPU time: varint decoding
//! element by element and the copies of every regrowth. Reading them here takes a fraction of that;
//! the result is the same message prost would decode (`tests` below check both on random messages).

use std::any::{Any, TypeId};

use prost::Message;

use super::messages::pb;

/// One field's value, by wire type.
#[derive(Debug, Clone, Copy)]
pub(super) enum Value<'a> {
    /// Wire type 0.
    Varint(u64),
    /// Wire type 1 (little-endian bytes).
    Fixed64([u8; 8]),
    /// Wire type 5.
    Fixed32,
    /// Wire type 2: the payload.
    Bytes(&'a [u8]),
}

/// One field of a message: its number, value and its whole encoding (key included), for copying it on.
#[derive(Debug, Clone, Copy)]
pub(super) struct Field<'a> {
    pub(super) number: u32,
    pub(super) value: Value<'a>,
    pub(super) raw: &'a [u8],
}

/// Reads a varint at `*at`; `None` when the bytes end, it runs past 10 bytes or overflows 64 bits (as
/// prost refuses it).
pub(super) fn varint(bytes: &[u8], at: &mut usize) -> Option<u64> {
    let mut value = 0u64;
    for shift in (0..70).step_by(7) {
        let b = *bytes.get(*at)?;
        *at += 1;
        if shift == 63 && b > 1 {
            return None;
        }
        value |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Some(value);
        }
    }
    None
}

/// Calls `f` with each field of one message in order; errors on malformed wire data.
pub(super) fn for_each_field<'a>(
    bytes: &'a [u8],
    mut f: impl FnMut(Field<'a>) -> Result<(), String>,
) -> Result<(), String> {
    let mut at = 0;
    while at < bytes.len() {
        let start = at;
        let key = varint(bytes, &mut at).ok_or("a truncated field key")?;
        // Keys past 32 bits are refused, as prost refuses them.
        let key = u32::try_from(key).map_err(|_| "a field key past 32 bits")?;
        let (number, wire) = (key >> 3, key & 7);
        if number == 0 {
            return Err("field number 0".into());
        }
        let value = match wire {
            0 => Value::Varint(varint(bytes, &mut at).ok_or("a truncated varint")?),
            1 | 5 => {
                let width = if wire == 1 { 8 } else { 4 };
                let value = bytes.get(at..at + width).ok_or("a truncated fixed-width value")?;
                at += width;
                match <[u8; 8]>::try_from(value) {
                    Ok(v) => Value::Fixed64(v),
                    Err(_) => Value::Fixed32,
                }
            }
            2 => {
                let len = varint(bytes, &mut at).ok_or("a truncated length")?;
                let end =
                    usize::try_from(len).ok().and_then(|l| at.checked_add(l)).filter(|&e| e <= bytes.len());
                let end = end.ok_or("a length past the end of the message")?;
                let payload = &bytes[at..end];
                at = end;
                Value::Bytes(payload)
            }
            _ => return Err(format!("unsupported wire type {wire}")),
        };
        f(Field { number, value, raw: &bytes[start..at] })?;
    }
    Ok(())
}

/// Entries of a packed varint field: bytes without the continuation bit.
pub(super) fn packed_varints(packed: &[u8]) -> usize {
    packed.iter().filter(|&&b| b & 0x80 == 0).count()
}

/// Decodes a request message: those carrying a snapshot with the snapshot read here, others by prost.
pub(super) fn decode_message<U: Message + Default + 'static>(bytes: &[u8]) -> Result<U, String> {
    let t = TypeId::of::<U>();
    let decoded: Box<dyn Any> = if t == TypeId::of::<pb::NextActionsRequest>() {
        Box::new(with_snapshot(bytes, 1, |m: &mut pb::NextActionsRequest| &mut m.snapshot)?)
    } else if t == TypeId::of::<pb::PlanRoutesRequest>() {
        Box::new(with_snapshot(bytes, 1, |m: &mut pb::PlanRoutesRequest| &mut m.snapshot)?)
    } else if t == TypeId::of::<pb::CreateMissionRequest>() {
        Box::new(with_snapshot(bytes, 2, |m: &mut pb::CreateMissionRequest| &mut m.snapshot)?)
    } else {
        return U::decode(bytes).map_err(|e| e.to_string());
    };
    decoded.downcast::<U>().map(|m| *m).map_err(|_| "a message decoded as the wrong type".to_string())
}

/// Decodes message `M` whose field `field` is a snapshot: that field here, the rest by prost.
pub(super) fn with_snapshot<M: Message + Default>(
    bytes: &[u8],
    field: u32,
    slot: fn(&mut M) -> &mut Option<pb::Snapshot>,
) -> Result<M, String> {
    let mut rest = Vec::new();
    let mut parts = Vec::new();
    for_each_field(bytes, |f| {
        if f.number != field {
            rest.extend_from_slice(f.raw);
            return Ok(());
        }
        match f.value {
            Value::Bytes(payload) => {
                parts.push(payload);
                Ok(())
            }
            _ => Err(format!("field {field} (snapshot) is not length-delimited")),
        }
    })?;
    let mut message = M::decode(rest.as_slice()).map_err(|e| e.to_string())?;
    if !parts.is_empty() {
        *slot(&mut message) = Some(snapshot(&parts)?);
    }
    Ok(message)
}

/// A snapshot sent as `parts` (a message field given more than once merges: its parts in order).
fn snapshot(parts: &[&[u8]]) -> Result<pb::Snapshot, String> {
    let mut rest = Vec::new();
    let mut columns: Option<pb::WaypointColumns> = None;
    let mut pairs = Vec::new();
    let mut lengths = Vec::new();
    for part in parts {
        for_each_field(part, |f| match f.number {
            4 => match f.value {
                Value::Bytes(payload) => merge_columns(columns.get_or_insert_with(Default::default), payload),
                _ => Err("Snapshot.waypoint_columns is not length-delimited".into()),
            },
            5 => push_u64(&mut pairs, f.value, "Snapshot.edge_pairs"),
            6 => push_f64(&mut lengths, f.value, "Snapshot.edge_lengths"),
            _ => {
                rest.extend_from_slice(f.raw);
                Ok(())
            }
        })?;
    }
    let mut snapshot = pb::Snapshot::decode(rest.as_slice()).map_err(|e| e.to_string())?;
    snapshot.waypoint_columns = columns;
    snapshot.edge_pairs = pairs;
    snapshot.edge_lengths = lengths;
    Ok(snapshot)
}

fn merge_columns(columns: &mut pb::WaypointColumns, bytes: &[u8]) -> Result<(), String> {
    for_each_field(bytes, |f| match f.number {
        1 => push_u64(&mut columns.ids, f.value, "WaypointColumns.ids"),
        2 => push_f64(&mut columns.x, f.value, "WaypointColumns.x"),
        3 => push_f64(&mut columns.y, f.value, "WaypointColumns.y"),
        4 => push_bool(&mut columns.interest, f.value, "WaypointColumns.interest"),
        5 => push_bool(&mut columns.frontier, f.value, "WaypointColumns.frontier"),
        _ => Ok(()),
    })
}

/// Appends a repeated varint field's entries (packed, or one per field as protobuf allows) through
/// `convert`.
fn push_varints<T>(
    out: &mut Vec<T>,
    value: Value<'_>,
    name: &str,
    convert: impl Fn(u64) -> T,
) -> Result<(), String> {
    let malformed = || format!("{name}: a malformed packed varint");
    match value {
        Value::Varint(v) => out.push(convert(v)),
        Value::Bytes(packed) => {
            out.reserve(packed_varints(packed));
            let mut at = 0;
            while at < packed.len() {
                // `varint` written out, with the capacity reserved once: through a call and a capacity
                // check per entry, the packed ids and pairs were 16 % of the server's CPU on the
                // large-snapshot benchmark (README), 10 % like this. The overflow rules are `varint`'s.
                let b = packed[at];
                at += 1;
                let mut v = u64::from(b & 0x7f);
                if b & 0x80 != 0 {
                    let mut shift = 7;
                    loop {
                        let b = *packed.get(at).ok_or_else(malformed)?;
                        at += 1;
                        if shift == 63 && b > 1 {
                            return Err(malformed());
                        }
                        v |= u64::from(b & 0x7f) << shift;
                        if b & 0x80 == 0 {
                            break;
                        }
                        shift += 7;
                        if shift > 63 {
                            return Err(malformed());
                        }
                    }
                }
                out.push(convert(v));
            }
        }
        _ => return Err(format!("{name}: wire type is neither varint nor packed")),
    }
    Ok(())
}

fn push_u64(out: &mut Vec<u64>, value: Value<'_>, name: &str) -> Result<(), String> {
    push_varints(out, value, name, |v| v)
}

fn push_bool(out: &mut Vec<bool>, value: Value<'_>, name: &str) -> Result<(), String> {
    push_varints(out, value, name, |v| v != 0)
}

fn push_f64(out: &mut Vec<f64>, value: Value<'_>, name: &str) -> Result<(), String> {
    match value {
        Value::Fixed64(v) => out.push(f64::from_le_bytes(v)),
        Value::Bytes(packed) if packed.len() % 8 == 0 => {
            out.reserve(packed.len() / 8);
            out.extend(packed.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or_default())));
        }
        Value::Bytes(packed) => {
            return Err(format!("{name}: {} packed bytes are not whole doubles", packed.len()));
        }
        _ => return Err(format!("{name}: wire type is neither 64-bit nor packed")),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn columns() -> impl Strategy<Value = Option<pb::WaypointColumns>> {
        proptest::option::of(
            (
                proptest::collection::vec(any::<u64>(), 0..20),
                proptest::collection::vec(any::<f64>(), 0..20),
                proptest::collection::vec(any::<bool>(), 0..20),
            )
                .prop_map(|(ids, x, flags)| pb::WaypointColumns {
                    y: x.iter().rev().copied().collect(),
                    frontier: flags.iter().map(|f| !f).collect(),
                    ids,
                    x,
                    interest: flags,
                }),
        )
    }

    fn snapshot() -> impl Strategy<Value = pb::Snapshot> {
        (
            columns(),
            proptest::collection::vec(any::<u64>(), 0..30),
            proptest::collection::vec(any::<f64>(), 0..10),
            proptest::collection::vec((any::<u64>(), any::<u64>(), proptest::option::of(any::<f64>())), 0..5),
            proptest::collection::vec((any::<u64>(), any::<u64>()), 0..5),
        )
            .prop_map(|(waypoint_columns, edge_pairs, edge_lengths, edges, robots)| pb::Snapshot {
                waypoint_columns,
                edge_pairs,
                edge_lengths,
                edges: edges.into_iter().map(|(a, b, length)| pb::Edge { a, b, length }).collect(),
                robots: robots
                    .into_iter()
                    .map(|(id, waypoint)| pb::Robot { id, waypoint, committed_to: None })
                    .collect(),
                waypoints: vec![pb::Waypoint { id: 3, x: 1.5, y: -2.0, interest: true, frontier: false }],
            })
    }

    /// Equal as encoded: NaN positions compare unequal as numbers, not as bytes.
    fn same<M: Message>(a: &M, b: &M) -> bool {
        a.encode_to_vec() == b.encode_to_vec()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn decodes_what_prost_decodes(snap in snapshot(), decide in proptest::collection::vec(any::<u64>(), 0..4), split in any::<bool>()) {
            let request = pb::NextActionsRequest {
                snapshot: Some(snap.clone()),
                model: Some("m".into()),
                mission_id: None,
                decide_for: decide,
                moves_left: Some(49),
            };
            let mut bytes = request.encode_to_vec();
            if split {
                // The snapshot again as a second field occurrence: protobuf merges the two.
                bytes.extend(pb::NextActionsRequest { snapshot: Some(snap), ..Default::default() }.encode_to_vec());
            }
            let ours: pb::NextActionsRequest = decode_message(&bytes).unwrap();
            let theirs = pb::NextActionsRequest::decode(bytes.as_slice()).unwrap();
            prop_assert!(same(&ours, &theirs));
        }

        #[test]
        fn agrees_with_prost_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..64)) {
            // Whatever both accept is the same message; what this decoder refuses prost refuses too, but
            // for a group (wire types 3 and 4), which no field here has.
            let theirs = pb::NextActionsRequest::decode(bytes.as_slice());
            match decode_message::<pb::NextActionsRequest>(&bytes) {
                Ok(ours) => prop_assert!(same(&ours, &theirs.unwrap())),
                Err(_) => prop_assert!(theirs.is_err() || bytes.iter().any(|b| matches!(b & 7, 3 | 4))),
            }
        }
    }

    #[test]
    fn unpacked_columns_and_errors() {
        // The columns one entry per field (protobuf's unpacked form), built by hand.
        let mut columns = Vec::new();
        for (key, value) in [(1u8 << 3, 300u64), (4 << 3, 1)] {
            columns.push(key);
            prost::encoding::encode_varint(value, &mut columns);
        }
        columns.push((2 << 3) | 1);
        columns.extend(2.5f64.to_le_bytes());
        let mut snap = vec![(4 << 3) | 2, columns.len() as u8];
        snap.extend(&columns);
        let mut request = vec![(1 << 3) | 2, snap.len() as u8];
        request.extend(&snap);
        let ours: pb::NextActionsRequest = decode_message(&request).unwrap();
        let c = ours.snapshot.unwrap().waypoint_columns.unwrap();
        assert_eq!((c.ids, c.x, c.interest), (vec![300], vec![2.5], vec![true]));
        // Packed doubles that do not make whole doubles.
        let bad = [(1 << 3) | 2, 4, (6 << 3) | 2, 2, 0, 0];
        let err = decode_message::<pb::NextActionsRequest>(&bad).unwrap_err();
        assert!(err.contains("Snapshot.edge_lengths"), "{err}");
        assert!(pb::NextActionsRequest::decode(&bad[..]).is_err());
    }
}
