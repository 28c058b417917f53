//! Counting a message's repeated fields in its wire form, before decoding it.
//!
//! prost allocates a struct (40–104 bytes) for every sub-message it meets,
//! even an empty one that costs 2 bytes on the wire, and a `Vec<i64>` slot
//! for every 1-byte packed varint: 16 MiB of such elements decode into
//! hundreds of MiB before the scene converters can count anything. So every
//! request (and every WOMD `Scenario` in it) is walked here first, without
//! allocating, and each repeated field is counted against the same
//! [`Limits`] the converters apply afterwards. What passes decodes into at
//! most the limits' worth of structs (docs/resource-bounds.md gives
//! the worst case), and what fails is INVALID_ARGUMENT naming the field.
//!
//! Only the fields the decoders allocate for are walked; unknown fields and
//! groups are skipped the way prost skips them. Malformed wire data ends the
//! walk without an error: prost's decode then reports it, and it stops at
//! the same byte, after at most what was counted here.

use super::validate::{Limits, SceneError};

/// Deepest nesting of groups skipped (prost refuses deeper messages too).
const MAX_GROUP_DEPTH: usize = 100;

/// One field's value as the wire carries it.
enum Value<'a> {
    Varint,
    Fixed,
    Bytes(&'a [u8]),
}

/// The wire data does not parse; prost will say why.
struct Malformed;

fn varint(buf: &mut &[u8]) -> Result<u64, Malformed> {
    let mut v = 0u64;
    for shift in (0..70).step_by(7) {
        let (&b, rest) = buf.split_first().ok_or(Malformed)?;
        *buf = rest;
        if shift == 63 && b > 1 {
            return Err(Malformed);
        }
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(Malformed)
}

fn take<'a>(buf: &mut &'a [u8], n: usize) -> Result<&'a [u8], Malformed> {
    if buf.len() < n {
        return Err(Malformed);
    }
    let (head, rest) = buf.split_at(n);
    *buf = rest;
    Ok(head)
}

/// Skips the rest of a group, nested groups included, without recursion.
fn skip_group(buf: &mut &[u8]) -> Result<(), Malformed> {
    let mut depth = 1usize;
    while depth > 0 {
        let key = varint(buf)?;
        match key & 7 {
            0 => {
                varint(buf)?;
            }
            1 => {
                take(buf, 8)?;
            }
            2 => {
                let n = usize::try_from(varint(buf)?).map_err(|_| Malformed)?;
                take(buf, n)?;
            }
            3 => {
                depth += 1;
                if depth > MAX_GROUP_DEPTH {
                    return Err(Malformed);
                }
            }
            4 => depth -= 1,
            5 => {
                take(buf, 4)?;
            }
            _ => return Err(Malformed),
        }
    }
    Ok(())
}

/// Calls `f` with each field of the message in `buf`. A `SceneError` from
/// `f` stops the walk; malformed data stops it silently.
fn fields<'a>(
    mut buf: &'a [u8],
    mut f: impl FnMut(u32, Value<'a>) -> Result<(), SceneError>,
) -> Result<(), SceneError> {
    let mut next = || -> Result<Option<(u32, Value<'a>)>, Malformed> {
        loop {
            if buf.is_empty() {
                return Ok(None);
            }
            let key = varint(&mut buf)?;
            let number = u32::try_from(key >> 3).map_err(|_| Malformed)?;
            let value = match key & 7 {
                0 => {
                    varint(&mut buf)?;
                    Value::Varint
                }
                1 => {
                    take(&mut buf, 8)?;
                    Value::Fixed
                }
                2 => {
                    let n = usize::try_from(varint(&mut buf)?).map_err(|_| Malformed)?;
                    Value::Bytes(take(&mut buf, n)?)
                }
                3 => {
                    skip_group(&mut buf)?;
                    continue;
                }
                5 => {
                    take(&mut buf, 4)?;
                    Value::Fixed
                }
                _ => return Err(Malformed),
            };
            return Ok(Some((number, value)));
        }
    };
    while let Ok(Some((number, value))) = next() {
        f(number, value)?;
    }
    Ok(())
}

/// Elements of a repeated varint field: packed (one length-delimited run)
/// or not (one element per occurrence).
fn varints(v: &Value<'_>) -> usize {
    match v {
        Value::Bytes(b) => b.iter().filter(|&&x| x & 0x80 == 0).count(),
        _ => 1,
    }
}

/// Elements of a repeated fixed-width field.
fn fixed(v: &Value<'_>, width: usize) -> usize {
    match v {
        Value::Bytes(b) => b.len().div_ceil(width),
        _ => 1,
    }
}

struct Counter<'l> {
    limits: &'l Limits,
    /// Points over every polyline and polygon of the map.
    map_points: usize,
    /// Links between map features (entry and exit lanes, neighbours,
    /// boundaries, stop-sign lanes): counted against `max_map_points` too,
    /// since each is a struct or a slot the decoder allocates.
    map_links: usize,
}

impl Counter<'_> {
    fn count(field: impl FnOnce() -> String, count: &mut usize, add: usize, limit: usize) -> Result<(), SceneError> {
        *count += add;
        super::validate::check_count(field, *count, limit)
    }

    fn map_points(&mut self, field: &str, add: usize) -> Result<(), SceneError> {
        let limit = self.limits.max_map_points;
        Self::count(|| format!("{field}.map_features (points in all)"), &mut self.map_points, add, limit)
    }

    fn map_links(&mut self, field: &str, add: usize) -> Result<(), SceneError> {
        let limit = self.limits.max_map_points;
        Self::count(|| format!("{field}.map_features (lane links in all)"), &mut self.map_links, add, limit)
    }

    // --- the air2.v1 snapshot (proto/air2/v1/scene.proto) ---

    fn snapshot(&mut self, buf: &[u8], field: &str) -> Result<(), SceneError> {
        let l = self.limits;
        let (mut agents, mut features, mut signals) = (0, 0, 0);
        fields(buf, |n, v| match (n, v) {
            (1, Value::Bytes(agent)) => {
                let i = agents;
                Self::count(|| format!("{field}.agents"), &mut agents, 1, l.max_agents)?;
                let mut states = 0;
                fields(agent, |n, v| match (n, v) {
                    (4, Value::Bytes(_)) => {
                        Self::count(|| format!("{field}.agents[{i}].history"), &mut states, 1, l.max_steps)
                    }
                    _ => Ok(()),
                })
            }
            (2, Value::Bytes(feature)) => {
                Self::count(|| format!("{field}.map_features"), &mut features, 1, l.max_map_features)?;
                fields(feature, |n, v| match (n, v) {
                    (6, Value::Bytes(_)) => self.map_points(field, 1),
                    _ => Ok(()),
                })
            }
            (3, Value::Bytes(_)) => Self::count(|| format!("{field}.traffic_signals"), &mut signals, 1, l.max_signals),
            _ => Ok(()),
        })
    }

    // --- the WOMD Scenario (proto/waymo_open_dataset/protos) ---

    fn scenario(&mut self, buf: &[u8], field: &str) -> Result<(), SceneError> {
        let l = self.limits;
        let (mut timestamps, mut tracks, mut interest, mut dynamic, mut features, mut to_predict) = (0, 0, 0, 0, 0, 0);
        fields(buf, |n, v| match (n, v) {
            (1, v) => Self::count(|| format!("{field}.timestamps_seconds"), &mut timestamps, fixed(&v, 8), l.max_steps),
            (2, Value::Bytes(track)) => {
                let i = tracks;
                Self::count(|| format!("{field}.tracks"), &mut tracks, 1, l.max_agents)?;
                let mut states = 0;
                fields(track, |n, v| match (n, v) {
                    (3, Value::Bytes(_)) => {
                        Self::count(|| format!("{field}.tracks[{i}].states"), &mut states, 1, l.max_steps)
                    }
                    _ => Ok(()),
                })
            }
            (4, v) => Self::count(|| format!("{field}.objects_of_interest"), &mut interest, varints(&v), l.max_agents),
            (7, Value::Bytes(state)) => {
                let i = dynamic;
                Self::count(|| format!("{field}.dynamic_map_states"), &mut dynamic, 1, l.max_steps)?;
                let mut lanes = 0;
                fields(state, |n, v| match (n, v) {
                    (1, Value::Bytes(_)) => Self::count(
                        || format!("{field}.dynamic_map_states[{i}].lane_states"),
                        &mut lanes,
                        1,
                        l.max_signals,
                    ),
                    _ => Ok(()),
                })
            }
            (8, Value::Bytes(feature)) => {
                Self::count(|| format!("{field}.map_features"), &mut features, 1, l.max_map_features)?;
                self.womd_map_feature(feature, field)
            }
            (11, Value::Bytes(_)) => {
                Self::count(|| format!("{field}.tracks_to_predict"), &mut to_predict, 1, l.max_agents)
            }
            _ => Ok(()),
        })
    }

    fn womd_map_feature(&mut self, buf: &[u8], field: &str) -> Result<(), SceneError> {
        fields(buf, |n, v| match (n, v) {
            (3, Value::Bytes(lane)) => fields(lane, |n, v| match (n, v) {
                (8, Value::Bytes(_)) => self.map_points(field, 1),
                (9 | 10, v) => self.map_links(field, varints(&v)),
                (13 | 14, Value::Bytes(_)) => self.map_links(field, 1),
                (11 | 12, Value::Bytes(neighbor)) => {
                    self.map_links(field, 1)?;
                    fields(neighbor, |n, v| match (n, v) {
                        (6, Value::Bytes(_)) => self.map_links(field, 1),
                        _ => Ok(()),
                    })
                }
                _ => Ok(()),
            }),
            // Road lines and edges: polyline = 2.
            (4 | 5, Value::Bytes(line)) => fields(line, |n, v| match (n, v) {
                (2, Value::Bytes(_)) => self.map_points(field, 1),
                _ => Ok(()),
            }),
            (7, Value::Bytes(stop)) => fields(stop, |n, v| match (n, v) {
                (1, v) => self.map_links(field, varints(&v)),
                _ => Ok(()),
            }),
            // Crosswalks, speed bumps, driveways: polygon = 1.
            (8..=10, Value::Bytes(area)) => fields(area, |n, v| match (n, v) {
                (1, Value::Bytes(_)) => self.map_points(field, 1),
                _ => Ok(()),
            }),
            _ => Ok(()),
        })
    }
}

/// Checks a serialized WOMD `Scenario` against `limits` before it is decoded.
pub fn check_scenario(bytes: &[u8], limits: &Limits, field: &str) -> Result<(), SceneError> {
    Counter { limits, map_points: 0, map_links: 0 }.scenario(bytes, field)
}

/// Checks a serialized `PredictInteractionRequest` or `PredictMotionRequest`
/// (they share field numbers 1 = scene and 2 = agent_ids) against `limits`
/// before it is decoded: the snapshot's counts, and the agent ids. A WOMD
/// scenario inside stays bytes until [`check_scenario`] walks it.
pub fn check_request(bytes: &[u8], limits: &Limits) -> Result<(), SceneError> {
    let mut counter = Counter { limits, map_points: 0, map_links: 0 };
    let mut ids = 0;
    fields(bytes, |n, v| match (n, v) {
        (1, Value::Bytes(scene)) => fields(scene, |n, v| match (n, v) {
            (1, Value::Bytes(snapshot)) => counter.snapshot(snapshot, "scene.snapshot"),
            _ => Ok(()),
        }),
        (2, v) => Counter::count(|| "agent_ids".into(), &mut ids, varints(&v), limits.max_agents),
        _ => Ok(()),
    })
}

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;
    use crate::proto::air2::v1 as api;
    use crate::proto::waymo;

    fn small() -> Limits {
        Limits {
            max_agents: 3,
            max_steps: 12,
            max_map_features: 4,
            max_map_points: 10,
            max_signals: 2,
            ..Limits::default()
        }
    }

    fn request(scene: api::Scene, ids: Vec<i64>) -> Vec<u8> {
        api::PredictInteractionRequest {
            scene: Some(api::SceneInput { scene: Some(api::scene_input::Scene::Snapshot(scene)) }),
            agent_ids: ids,
            options: None,
        }
        .encode_to_vec()
    }

    fn refused(r: Result<(), SceneError>) -> String {
        match r {
            Err(SceneError::TooMany { field, .. }) => field,
            other => panic!("expected TooMany, got {other:?}"),
        }
    }

    #[test]
    fn empty_sub_messages_are_counted_before_decoding() {
        let agent = |n| api::Agent { history: vec![api::AgentState::default(); n], ..Default::default() };
        let ok = api::Scene { agents: vec![agent(12); 3], ..Default::default() };
        check_request(&request(ok, vec![1, 2]), &small()).unwrap();

        let too_many_agents = api::Scene { agents: vec![agent(0); 4], ..Default::default() };
        assert_eq!(refused(check_request(&request(too_many_agents, vec![]), &small())), "scene.snapshot.agents");
        let long_history = api::Scene { agents: vec![agent(1), agent(13)], ..Default::default() };
        assert_eq!(
            refused(check_request(&request(long_history, vec![]), &small())),
            "scene.snapshot.agents[1].history"
        );
        let feature = |n| api::MapFeature { points: vec![api::Point2::default(); n], ..Default::default() };
        let points = api::Scene { map_features: vec![feature(6), feature(5)], ..Default::default() };
        assert!(refused(check_request(&request(points, vec![]), &small())).contains("points in all"));
        let signals = api::Scene { traffic_signals: vec![api::TrafficSignal::default(); 3], ..Default::default() };
        assert_eq!(refused(check_request(&request(signals, vec![]), &small())), "scene.snapshot.traffic_signals");
        assert_eq!(refused(check_request(&request(api::Scene::default(), vec![7; 4]), &small())), "agent_ids");
    }

    #[test]
    fn every_allocating_field_of_a_scenario_is_counted() {
        let l = small();
        let check = |s: waymo::Scenario| check_scenario(&s.encode_to_vec(), &l, "w");
        let track = |n| waymo::Track { states: vec![waymo::ObjectState::default(); n], ..Default::default() };
        check(waymo::Scenario { tracks: vec![track(12); 3], ..Default::default() }).unwrap();
        assert_eq!(refused(check(waymo::Scenario { tracks: vec![track(0); 4], ..Default::default() })), "w.tracks");
        assert_eq!(
            refused(check(waymo::Scenario { tracks: vec![track(1), track(13)], ..Default::default() })),
            "w.tracks[1].states"
        );
        let lanes = |n| waymo::DynamicMapState { lane_states: vec![Default::default(); n] };
        assert_eq!(
            refused(check(waymo::Scenario { dynamic_map_states: vec![lanes(1), lanes(3)], ..Default::default() })),
            "w.dynamic_map_states[1].lane_states"
        );
        assert_eq!(
            refused(check(waymo::Scenario { timestamps_seconds: vec![0.0; 13], ..Default::default() })),
            "w.timestamps_seconds"
        );
        assert_eq!(
            refused(check(waymo::Scenario { objects_of_interest: vec![1; 4], ..Default::default() })),
            "w.objects_of_interest"
        );
        let lane = |lane: waymo::LaneCenter| waymo::MapFeature {
            feature_data: Some(waymo::map_feature::FeatureData::Lane(lane)),
            ..Default::default()
        };
        let points = lane(waymo::LaneCenter { polyline: vec![Default::default(); 11], ..Default::default() });
        assert!(
            refused(check(waymo::Scenario { map_features: vec![points], ..Default::default() })).contains("points")
        );
        // Lane boundaries were never counted before this walk.
        let bounds = lane(waymo::LaneCenter { left_boundaries: vec![Default::default(); 11], ..Default::default() });
        assert!(refused(check(waymo::Scenario { map_features: vec![bounds], ..Default::default() })).contains("links"));
        let exits = lane(waymo::LaneCenter { exit_lanes: vec![1; 11], ..Default::default() });
        assert!(refused(check(waymo::Scenario { map_features: vec![exits], ..Default::default() })).contains("links"));
        let area = waymo::MapFeature {
            feature_data: Some(waymo::map_feature::FeatureData::Crosswalk(waymo::Crosswalk {
                polygon: vec![Default::default(); 11],
            })),
            ..Default::default()
        };
        assert!(refused(check(waymo::Scenario { map_features: vec![area], ..Default::default() })).contains("points"));
    }

    #[test]
    fn malformed_and_unknown_data_is_left_to_prost() {
        // Truncated, garbage, and an unknown field holding nested groups.
        check_request(&[0x0a, 0xff, 0xff], &small()).unwrap();
        check_request(&[0xff; 16], &small()).unwrap();
        let mut groups = vec![0xfb, 0x07]; // field 127, start group
        groups.extend(std::iter::repeat_n([0xfb, 0x07], 50).flatten());
        groups.extend(std::iter::repeat_n([0xfc, 0x07], 51).flatten());
        check_request(&groups, &small()).unwrap();
        // A real request after an unknown field is still counted.
        let mut bytes = vec![0x78, 0x01]; // field 15, varint 1
        bytes.extend(request(api::Scene::default(), vec![1; 4]));
        assert_eq!(refused(check_request(&bytes, &small())), "agent_ids");
    }

    #[test]
    fn the_real_limits_pass_the_fixture_scenes() {
        for spec in [crate::fixture::FixtureSpec::small(1), crate::fixture::FixtureSpec::womd_sized(2)] {
            let s = crate::fixture::scenario(&spec);
            check_scenario(&s.encode_to_vec(), &Limits::default(), "w").unwrap();
        }
    }
}
