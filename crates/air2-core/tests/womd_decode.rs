//! The scene decoder (`scene::decode`) against prost's whole decode: for
//! bytes prost decodes, the same `Scenario` in every field a scene reads,
//! at both horizons, and the same `Scene`; on the project's fixtures, on
//! hand-made unusual encodings, at every cut of a record, and on the real
//! scenes of ../shared/womd where present.

use air2_core::fixture::{FixtureSpec, scenario, shared_data, under_ci};
use air2_core::proto::waymo;
use air2_core::scene::decode::{Horizon, decode_scenario, reference_decode};
use air2_core::scene::{Limits, Scene};
use prost::Message;

/// Checks one byte string at both horizons; returns whether prost decodes it.
fn agrees(bytes: &[u8]) -> bool {
    let mut decodes = false;
    for horizon in [Horizon::Full, Horizon::History] {
        let Ok(want) = reference_decode(bytes, horizon) else { continue };
        decodes = true;
        let got = decode_scenario(bytes, horizon).unwrap_or_else(|e| panic!("prost decodes, we refuse: {e}"));
        same(&got, &want, horizon);
        // The scenes agree too (as Debug text: a NaN prints as itself).
        let scene = |s: &waymo::Scenario| {
            format!("{:?}", Scene::from_womd(s, &Limits::default(), "s").map_err(|e| e.to_string()))
        };
        assert!(scene(&got) == scene(&want), "{horizon:?}: the scenes differ");
    }
    decodes
}

/// `got` is `want` bit for bit (compared encoded, so a NaN the fuzzer put in
/// equals itself), failing with the first state or feature that differs (a
/// scene's Debug dump is megabytes).
fn same(got: &waymo::Scenario, want: &waymo::Scenario, horizon: Horizon) {
    assert_eq!(got.tracks.len(), want.tracks.len(), "{horizon:?}: tracks");
    for (i, (g, w)) in got.tracks.iter().zip(&want.tracks).enumerate() {
        assert_eq!(g.states.len(), w.states.len(), "{horizon:?}: tracks[{i}].states");
        for (j, (gs, ws)) in g.states.iter().zip(&w.states).enumerate() {
            assert!(gs.encode_to_vec() == ws.encode_to_vec(), "{horizon:?}: tracks[{i}].states[{j}]: {gs:?} != {ws:?}");
        }
        assert_eq!((g.id, g.object_type), (w.id, w.object_type), "{horizon:?}: tracks[{i}]");
    }
    assert_eq!(got.map_features.len(), want.map_features.len(), "{horizon:?}: map_features");
    for (i, (g, w)) in got.map_features.iter().zip(&want.map_features).enumerate() {
        assert!(g.encode_to_vec() == w.encode_to_vec(), "{horizon:?}: map_features[{i}]: {g:?} != {w:?}");
    }
    assert!(got.encode_to_vec() == want.encode_to_vec(), "{horizon:?}: the other fields");
}

#[test]
fn fixtures_decode_as_prost_decodes_them() {
    for spec in [FixtureSpec::small(1), FixtureSpec::womd_sized(2), FixtureSpec::womd_sized(7)] {
        assert!(agrees(&scenario(&spec).encode_to_vec()));
    }
}

#[test]
fn history_keeps_the_states_up_to_now_and_the_current_signals_only() {
    let s = scenario(&FixtureSpec::small(3));
    let current = s.current_time_index.unwrap() as usize;
    let got = decode_scenario(&s.encode_to_vec(), Horizon::History).unwrap();
    assert!(s.tracks.iter().all(|t| t.states.len() > current + 1), "the fixture has futures");
    for (g, t) in got.tracks.iter().zip(&s.tracks) {
        assert_eq!(g.states[..], t.states[..=current]);
    }
    assert_eq!(got.dynamic_map_states.len(), s.dynamic_map_states.len());
    assert_eq!(got.dynamic_map_states[current], s.dynamic_map_states[current]);
    assert!(got.dynamic_map_states.iter().enumerate().all(|(i, d)| i == current || d.lane_states.is_empty()));
    // The full horizon keeps every state.
    let full = decode_scenario(&s.encode_to_vec(), Horizon::Full).unwrap();
    assert!(full.tracks.iter().zip(&s.tracks).all(|(g, t)| g.states == t.states));
}

#[test]
fn a_bad_future_state_is_refused_in_full_and_never_read_for_history() {
    let mut s = scenario(&FixtureSpec::small(4));
    let last = s.tracks[0].states.len() - 1;
    s.tracks[0].states[last].center_x = Some(f64::NAN);
    let bytes = s.encode_to_vec();
    let limits = Limits::default();
    let err = Scene::from_womd_bytes_to(&bytes, Horizon::Full, &limits, "w").unwrap_err();
    assert_eq!(err.field(), format!("w.tracks[0].states[{last}].center_x"));
    Scene::from_womd_bytes_to(&bytes, Horizon::History, &limits, "w").unwrap();
}

/// Appends a field (tag, wire type) and its raw body.
fn field(out: &mut Vec<u8>, tag: u32, wire: u8, body: &[u8]) {
    prost::encoding::encode_varint(u64::from(tag << 3 | u32::from(wire)), out);
    if wire == 2 {
        prost::encoding::encode_varint(body.len() as u64, out);
    }
    out.extend_from_slice(body);
}

fn double(tag: u32, v: f64) -> Vec<u8> {
    let mut out = Vec::new();
    field(&mut out, tag, 1, &v.to_le_bytes());
    out
}

#[test]
fn unusual_encodings_decode_as_prost_decodes_them() {
    let base = scenario(&FixtureSpec::small(5)).encode_to_vec();
    let point = |parts: &[Vec<u8>]| parts.concat();
    // Points: y before x, x only, an unknown field inside, x twice (last wins).
    let points = [
        point(&[double(2, 4.0), double(1, 3.0)]),
        point(&[double(1, 3.0)]),
        point(&[double(1, 3.0), double(2, 4.0), double(3, 1.0), double(15, 9.0)]),
        point(&[double(1, 1.0), double(1, 2.0), double(2, 5.0)]),
        Vec::new(),
    ];
    let mut lane = Vec::new();
    field(&mut lane, 2, 0, &[1]);
    for p in &points {
        field(&mut lane, 8, 2, p);
    }
    field(&mut lane, 9, 2, &[1, 2, 3]); // packed entry lanes: skipped
    let mut road_line = Vec::new();
    field(&mut road_line, 1, 0, &[6]);
    field(&mut road_line, 2, 2, &point(&[double(1, 7.0), double(2, 8.0), double(3, 0.0)]));

    let mut cases: Vec<Vec<u8>> = Vec::new();
    // The same variant twice merges; another variant replaces it.
    for bodies in [vec![(3, &lane), (3, &lane)], vec![(3, &lane), (4, &road_line)], vec![(4, &road_line), (3, &lane)]] {
        let mut feature = Vec::new();
        field(&mut feature, 1, 0, &[0x90, 0x4e]); // id 10000
        for (tag, body) in bodies {
            field(&mut feature, tag, 2, body);
        }
        let mut bytes = base.clone();
        field(&mut bytes, 8, 2, &feature);
        cases.push(bytes);
    }
    // A stop sign whose position comes in two halves (merged).
    let mut stop = Vec::new();
    field(&mut stop, 1, 2, &[5, 6]);
    field(&mut stop, 2, 2, &double(1, 1.5));
    field(&mut stop, 2, 2, &double(2, 2.5));
    let mut feature = Vec::new();
    field(&mut feature, 1, 0, &[0x91, 0x4e]);
    field(&mut feature, 7, 2, &stop);
    let mut bytes = base.clone();
    field(&mut bytes, 8, 2, &feature);
    cases.push(bytes);
    // objects_of_interest unpacked after packed, a second current_time_index,
    // an unknown top-level field and a group.
    let mut bytes = base.clone();
    field(&mut bytes, 4, 0, &[9]);
    field(&mut bytes, 10, 0, &[10]);
    field(&mut bytes, 99, 0, &[1]);
    field(&mut bytes, 98, 3, &[]);
    field(&mut bytes, 98, 4, &[]);
    cases.push(bytes);
    for (i, bytes) in cases.iter().enumerate() {
        assert!(agrees(bytes), "case {i} should decode");
    }
    // What prost refuses in a field we read, we refuse too.
    let mut wrong_wire = base.clone();
    field(&mut wrong_wire, 10, 2, &[1]);
    assert!(reference_decode(&wrong_wire, Horizon::Full).is_err());
    assert!(decode_scenario(&wrong_wire, Horizon::Full).is_err());
}

/// Runs of canonical points are read a run at a time (`map_points`): a run
/// broken by other layouts and fields, with and without z, decodes as
/// prost decodes it, and bytes after a lane that read as one more of its
/// points are the next field's, refused as prost refuses them.
#[test]
fn runs_of_points_stop_where_their_layout_or_their_message_ends() {
    let base = scenario(&FixtureSpec::small(5)).encode_to_vec();
    let xyz = |x: f64| [double(1, x), double(2, -x), double(3, 0.5)].concat();
    let xy = |x: f64| [double(1, x), double(2, x + 1.0)].concat();
    let mut lane = Vec::new();
    for p in [xyz(1.0), xyz(2.0), xy(3.0), xyz(4.0)] {
        field(&mut lane, 8, 2, &p);
    }
    field(&mut lane, 2, 0, &[2]); // the type between two runs
    field(&mut lane, 8, 2, &[double(2, 6.0), double(1, 5.0)].concat()); // y first: prost's path
    for p in [xyz(7.0), xy(8.0)] {
        field(&mut lane, 8, 2, &p);
    }
    let mut feature = Vec::new();
    field(&mut feature, 1, 0, &[0x92, 0x4e]);
    field(&mut feature, 3, 2, &lane);
    let mut bytes = base.clone();
    field(&mut bytes, 8, 2, &feature);
    assert!(agrees(&bytes), "mixed runs");
    let decoded = decode_scenario(&bytes, Horizon::History).unwrap();
    let Some(waymo::map_feature::FeatureData::Lane(l)) = &decoded.map_features.last().unwrap().feature_data else {
        panic!("a lane")
    };
    let xs: Vec<f64> = l.polyline.iter().map(|p| p.x.unwrap()).collect();
    assert_eq!(xs, [1.0, 2.0, 3.0, 4.0, 5.0, 7.0, 8.0]);

    // After the lane, the feature's field 8 (a crosswalk, key 0x42 like the
    // lane's points) holding what reads as one more canonical point: prost
    // refuses it (field 1 of a crosswalk is a message, not a fixed64), and
    // so do we.
    let mut feature = Vec::new();
    field(&mut feature, 1, 0, &[0x93, 0x4e]);
    field(&mut feature, 3, 2, &lane);
    field(&mut feature, 8, 2, &xyz(9.0));
    let mut bytes = base.clone();
    field(&mut bytes, 8, 2, &feature);
    assert!(reference_decode(&bytes, Horizon::Full).is_err());
    assert!(decode_scenario(&bytes, Horizon::Full).is_err(), "a run read past its lane");
}

#[test]
fn every_cut_of_a_record_decodes_as_prost_decodes_it_or_is_refused() {
    let bytes = scenario(&FixtureSpec::small(6)).encode_to_vec();
    let mut decoded = 0;
    for cut in (0..bytes.len()).step_by(53) {
        decoded += usize::from(agrees(&bytes[..cut]));
        // Never a panic, either way.
        let _ = decode_scenario(&bytes[..cut], Horizon::History);
    }
    assert!(decoded > 0);
}

/// The fuzz target's first find: a NaN in a state, which made the two
/// decodes compare unequal (NaN != NaN) though they were the same bits.
#[test]
fn a_nan_in_a_state_decodes_to_the_same_bits() {
    let mut s = scenario(&FixtureSpec::small(8));
    s.tracks[1].states[3].heading = Some(f32::NAN);
    s.tracks[0].states[20].center_x = Some(f64::from_bits(0x7ff8_dead_beef_0001));
    assert!(agrees(&s.encode_to_vec()));
}

#[test]
fn real_scenes_decode_as_prost_decodes_them() {
    let mut seen = 0;
    for file in ["womd/real-1.tfrecord", "womd/real-dev-62.tfrecord.gz", "womd/random-64.tfrecord"] {
        let Some(path) = shared_data(file) else {
            eprintln!("skipping {file}: ../shared is absent");
            continue;
        };
        for rec in air2_core::tfrecord::RecordReader::open(&path).unwrap() {
            assert!(agrees(&rec.unwrap()), "{file}");
            seen += 1;
        }
    }
    assert!(seen > 0 || !under_ci(), "CI must see the real scenes");
}
