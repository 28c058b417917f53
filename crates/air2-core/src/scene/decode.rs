//! Decoding a WOMD `Scenario`'s bytes into the fields a [`Scene`] reads,
//! and no others.
//!
//! prost's derived decoder builds every field of the schema: a lane's links
//! and boundaries, every dynamic map state, every track's 91 states, each
//! map point through its generic field loop. A real scene is ~1 MB of that
//! and took 1.6 ms to decode, most of a request's CPU before the models
//! (issue 19). This decoder fills the same `waymo::Scenario` type, which
//! [`Scene::from_womd`] then converts as before, so there is one conversion
//! and one set of checks; only what it reads is decoded:
//!
//! - each track's id, type and states, and with [`Horizon::History`]
//!   (what the server asks for: it never reads the future) only the states
//!   up to `current_time_index`; the rest are skipped unread;
//! - the dynamic map state at `current_time_index` (the others stay empty);
//! - each map feature's id, type and points (no links, boundaries or z);
//! - ids, indices and the pair fields.
//!
//! Every field it decodes goes through prost's own primitives
//! (`prost::encoding`), so values, merging of repeated occurrences and
//! errors follow prost. A map point's canonical encoding (x, y, z as three
//! fixed64 fields in order, as every writer emits) is read directly; any
//! other layout falls back to prost's `MapPoint` decoder. What it never
//! reads it skips the way prost skips unknown fields, so it can accept bytes
//! prost would refuse in a field no scene uses, never the reverse: for bytes
//! prost decodes, the scene is the same (tests/womd_decode.rs, and the
//! TFRecord fuzz target's check).
//!
//! Why not prost alone: its derived code cannot skip fields or stop after
//! a prefix of a repeated one, and a second schema with those fields
//! removed would still decode every point through the generic loop.

use prost::DecodeError;
use prost::Message;
use prost::bytes::Buf;
use prost::encoding::{self, DecodeContext, WireType, check_wire_type, decode_key, merge_loop, skip_field};

use crate::proto::waymo::{self, map_feature::FeatureData};

/// Which of each track's states to decode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Horizon {
    /// All of them (training, evaluation).
    Full,
    /// Those up to and including `current_time_index`: what the rasters and
    /// features read. Later states are skipped unread, so they are neither
    /// checked nor counted as implausible.
    History,
}

/// Decodes `bytes` (a serialized `Scenario`) as described in the module
/// documentation.
pub fn decode_scenario(bytes: &[u8], horizon: Horizon) -> Result<waymo::Scenario, DecodeError> {
    let ctx = DecodeContext::default();
    // `current_time_index` (field 10) comes after the tracks on the wire.
    let mut current: Option<i32> = None;
    let mut buf = bytes;
    while buf.has_remaining() {
        let (tag, wire_type) = decode_key(&mut buf)?;
        if tag == 10 {
            encoding::int32::merge(wire_type, current.get_or_insert(0), &mut buf, ctx.clone())?;
        } else {
            skip_field(wire_type, tag, &mut buf, ctx.clone())?;
        }
    }
    // A negative or absent index keeps state 0 (from_womd refuses the
    // negative one, naming the field).
    let current = usize::try_from(current.unwrap_or(0)).unwrap_or(0);
    let keep_states = match horizon {
        Horizon::Full => usize::MAX,
        Horizon::History => current.saturating_add(1),
    };

    let mut s = waymo::Scenario::default();
    let mut dynamic_seen = 0usize;
    let mut buf = bytes;
    while buf.has_remaining() {
        let (tag, wire_type) = decode_key(&mut buf)?;
        let ctx = ctx.clone();
        match tag {
            1 => encoding::double::merge_repeated(wire_type, &mut s.timestamps_seconds, &mut buf, ctx)?,
            2 => {
                check_wire_type(WireType::LengthDelimited, wire_type)?;
                let mut track = waymo::Track::default();
                merge_loop(&mut track, &mut buf, ctx, |t, buf, ctx| track_field(t, buf, ctx, keep_states))?;
                s.tracks.push(track);
            }
            4 => encoding::int32::merge_repeated(wire_type, &mut s.objects_of_interest, &mut buf, ctx)?,
            5 => encoding::string::merge(wire_type, s.scenario_id.get_or_insert_with(String::new), &mut buf, ctx)?,
            6 => encoding::int32::merge(wire_type, s.sdc_track_index.get_or_insert(0), &mut buf, ctx)?,
            7 => {
                let mut state = waymo::DynamicMapState::default();
                if dynamic_seen == current {
                    encoding::message::merge(wire_type, &mut state, &mut buf, ctx)?;
                } else {
                    check_wire_type(WireType::LengthDelimited, wire_type)?;
                    skip_field(wire_type, tag, &mut buf, ctx)?;
                }
                s.dynamic_map_states.push(state);
                dynamic_seen += 1;
            }
            8 => {
                check_wire_type(WireType::LengthDelimited, wire_type)?;
                let mut feature = waymo::MapFeature::default();
                merge_loop(&mut feature, &mut buf, ctx, map_feature_field)?;
                s.map_features.push(feature);
            }
            10 => encoding::int32::merge(wire_type, s.current_time_index.get_or_insert(0), &mut buf, ctx)?,
            11 => encoding::message::merge_repeated(wire_type, &mut s.tracks_to_predict, &mut buf, ctx)?,
            _ => skip_field(wire_type, tag, &mut buf, ctx)?,
        }
    }
    Ok(s)
}

fn track_field(t: &mut waymo::Track, buf: &mut &[u8], ctx: DecodeContext, keep: usize) -> Result<(), DecodeError> {
    let (tag, wire_type) = decode_key(buf)?;
    match tag {
        1 => encoding::int32::merge(wire_type, t.id.get_or_insert(0), buf, ctx),
        2 => encoding::int32::merge(wire_type, t.object_type.get_or_insert(0), buf, ctx),
        3 if t.states.len() < keep => encoding::message::merge_repeated(wire_type, &mut t.states, buf, ctx),
        3 => {
            check_wire_type(WireType::LengthDelimited, wire_type)?;
            skip_field(wire_type, tag, buf, ctx)
        }
        _ => skip_field(wire_type, tag, buf, ctx),
    }
}

/// One field of a `MapFeature`: its id, or its oneof `feature_data`, which
/// (as prost does) merges into the variant already there and replaces any
/// other.
fn map_feature_field(f: &mut waymo::MapFeature, buf: &mut &[u8], ctx: DecodeContext) -> Result<(), DecodeError> {
    let (tag, wire_type) = decode_key(buf)?;
    if tag == 1 {
        return encoding::int64::merge(wire_type, f.id.get_or_insert(0), buf, ctx);
    }
    // What `buf` will hold once the variant's body is read: its polyline
    // reads runs of points up to there (`map_points`). A length past the
    // end is left for merge_loop to refuse, as prost does.
    let mut peek = *buf;
    let limit = encoding::decode_varint(&mut peek)
        .ok()
        .and_then(|len| usize::try_from(len).ok())
        .and_then(|len| peek.len().checked_sub(len))
        .unwrap_or(usize::MAX);
    macro_rules! variant {
        ($variant:ident, $field:expr) => {{
            check_wire_type(WireType::LengthDelimited, wire_type)?;
            if !matches!(f.feature_data, Some(FeatureData::$variant(_))) {
                f.feature_data = Some(FeatureData::$variant(Default::default()));
            }
            let Some(FeatureData::$variant(v)) = f.feature_data.as_mut() else { unreachable!("set above") };
            merge_loop(v, buf, ctx, $field)
        }};
    }
    match tag {
        // A lane's type is field 2 and its polyline 8; a road line's and a
        // road edge's, 1 and 2.
        3 => variant!(Lane, |l: &mut waymo::LaneCenter, buf: &mut &[u8], ctx| {
            typed_polyline((2, &mut l.r#type), (8, &mut l.polyline), buf, ctx, limit)
        }),
        4 => variant!(RoadLine, |l: &mut waymo::RoadLine, buf: &mut &[u8], ctx| {
            typed_polyline((1, &mut l.r#type), (2, &mut l.polyline), buf, ctx, limit)
        }),
        5 => variant!(RoadEdge, |l: &mut waymo::RoadEdge, buf: &mut &[u8], ctx| {
            typed_polyline((1, &mut l.r#type), (2, &mut l.polyline), buf, ctx, limit)
        }),
        7 => variant!(StopSign, |p: &mut waymo::StopSign, buf: &mut &[u8], ctx| {
            let (tag, wire_type) = decode_key(buf)?;
            match tag {
                2 => encoding::message::merge(wire_type, p.position.get_or_insert_with(Default::default), buf, ctx),
                _ => skip_field(wire_type, tag, buf, ctx),
            }
        }),
        8 => variant!(Crosswalk, |p: &mut waymo::Crosswalk, buf: &mut &[u8], ctx| polygon(
            &mut p.polygon,
            buf,
            ctx,
            limit
        )),
        9 => variant!(SpeedBump, |p: &mut waymo::SpeedBump, buf: &mut &[u8], ctx| polygon(
            &mut p.polygon,
            buf,
            ctx,
            limit
        )),
        10 => {
            variant!(Driveway, |p: &mut waymo::Driveway, buf: &mut &[u8], ctx| polygon(&mut p.polygon, buf, ctx, limit))
        }
        _ => skip_field(wire_type, tag, buf, ctx),
    }
}

/// One field of a message with a type and a polyline (a lane, road line or
/// road edge), given their field numbers; the others are skipped.
fn typed_polyline(
    (type_tag, ty): (u32, &mut Option<i32>),
    (points_tag, points): (u32, &mut Vec<waymo::MapPoint>),
    buf: &mut &[u8],
    ctx: DecodeContext,
    limit: usize,
) -> Result<(), DecodeError> {
    let (tag, wire_type) = decode_key(buf)?;
    if tag == type_tag {
        encoding::int32::merge(wire_type, ty.get_or_insert(0), buf, ctx)
    } else if tag == points_tag {
        map_points(wire_type, points_tag, points, buf, ctx, limit)
    } else {
        skip_field(wire_type, tag, buf, ctx)
    }
}

/// A crosswalk's, speed bump's or driveway's field: its polygon is field 1.
fn polygon(
    points: &mut Vec<waymo::MapPoint>,
    buf: &mut &[u8],
    ctx: DecodeContext,
    limit: usize,
) -> Result<(), DecodeError> {
    let (tag, wire_type) = decode_key(buf)?;
    match tag {
        1 => map_points(wire_type, 1, points, buf, ctx, limit),
        _ => skip_field(wire_type, tag, buf, ctx),
    }
}

/// A point in its canonical encoding at the start of `b` (its length byte,
/// then x and y as tags 1 and 2, fixed64, then z as tag 3 or nothing):
/// x, y and the bytes it takes.
#[inline]
fn canonical_point(b: &[u8]) -> Option<(f64, f64, usize)> {
    let len = usize::from(*b.first()?);
    let p = b.get(1..1 + len)?;
    let canonical = matches!(len, 18 | 27) && p[0] == 0x09 && p[9] == 0x11 && (len == 18 || p[18] == 0x19);
    let f64_at = |i: usize| f64::from_le_bytes(p[i..i + 8].try_into().expect("8 bytes"));
    canonical.then(|| (f64_at(1), f64_at(10), 1 + len))
}

/// One element of a repeated `MapPoint` field (field `tag`), and the run of
/// canonical ones right after it, up to `limit` (what `buf` holds after the
/// enclosing message): one call per run instead of per point. The canonical
/// encoding is read in place; anything else is decoded by prost. z is not
/// kept: no scene reads it.
fn map_points(
    wire_type: WireType,
    tag: u32,
    points: &mut Vec<waymo::MapPoint>,
    buf: &mut &[u8],
    ctx: DecodeContext,
    limit: usize,
) -> Result<(), DecodeError> {
    check_wire_type(WireType::LengthDelimited, wire_type)?;
    if points.is_empty() {
        // One point per 20 bytes of the enclosing message (the shortest
        // canonical point), so a polyline grows once, not log2(n) times;
        // bounded by the message's bytes, which `scene::wire` has counted.
        points.reserve(buf.len().saturating_sub(limit) / 20);
    }
    if let Some((x, y, n)) = canonical_point(buf) {
        points.push(waymo::MapPoint { x: Some(x), y: Some(y), z: None });
        *buf = &buf[n..];
    } else {
        let mut p = waymo::MapPoint::default();
        encoding::message::merge(wire_type, &mut p, buf, ctx)?;
        p.z = None;
        points.push(p);
    }
    // The key of this field, when it is one byte (field numbers up to 15).
    let key = u8::try_from(tag << 3 | 2).ok();
    while let Some(key) = key
        && buf.first() == Some(&key)
        && let Some((x, y, n)) = canonical_point(&buf[1..])
        && buf.len() >= limit.saturating_add(1 + n)
    {
        points.push(waymo::MapPoint { x: Some(x), y: Some(y), z: None });
        *buf = &buf[1 + n..];
    }
    Ok(())
}

/// prost's whole decode, with the fields this decoder leaves out cleared:
/// what [`decode_scenario`] must equal (tests and the fuzz target).
pub fn reference_decode(bytes: &[u8], horizon: Horizon) -> Result<waymo::Scenario, DecodeError> {
    let mut s = waymo::Scenario::decode(bytes)?;
    let current = usize::try_from(s.current_time_index.unwrap_or(0)).unwrap_or(0);
    if horizon == Horizon::History {
        for t in &mut s.tracks {
            t.states.truncate(current.saturating_add(1));
        }
    }
    for (i, d) in s.dynamic_map_states.iter_mut().enumerate() {
        if i != current {
            *d = Default::default();
        }
    }
    let clear = |pts: &mut Vec<waymo::MapPoint>| pts.iter_mut().for_each(|p| p.z = None);
    for f in &mut s.map_features {
        match f.feature_data.as_mut() {
            Some(FeatureData::Lane(l)) => {
                *l = waymo::LaneCenter {
                    r#type: l.r#type,
                    polyline: std::mem::take(&mut l.polyline),
                    ..Default::default()
                };
                clear(&mut l.polyline);
            }
            Some(FeatureData::RoadLine(l)) => clear(&mut l.polyline),
            Some(FeatureData::RoadEdge(l)) => clear(&mut l.polyline),
            // The position goes through prost's own decoder, z and all.
            Some(FeatureData::StopSign(p)) => p.lane.clear(),
            Some(FeatureData::Crosswalk(p)) => clear(&mut p.polygon),
            Some(FeatureData::SpeedBump(p)) => clear(&mut p.polygon),
            Some(FeatureData::Driveway(p)) => clear(&mut p.polygon),
            None => {}
        }
    }
    Ok(s)
}
