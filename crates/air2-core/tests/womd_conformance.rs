//! Conformance with the official WOMD tooling: every `../shared/womd/*.tfrecord`
//! is read by our TFRecord reader and proto schema, and every value of the
//! matching `.digest.json` (written by the official Waymo package) is checked
//! exactly; `interactive-8.first.json` (MessageToDict of record 0) is checked
//! field by field. The domain conversion (`Scene::from_womd`) must accept
//! every scenario and keep its numbers.
//!
//! ../shared exists on the project's machines, not in a user's clone: there
//! the tests print why they skip and pass; under `CI` they fail.

use std::path::{Path, PathBuf};

use air2_core::proto::waymo::{self, Scenario, map_feature::FeatureData};
use air2_core::scene::{Limits, Scene};
use air2_core::tfrecord::RecordReader;
use prost::Message;
use serde_json::Value;

fn shared_womd() -> Option<PathBuf> {
    air2_core::fixture::shared_data("womd")
}

fn records(path: &Path) -> Vec<Vec<u8>> {
    RecordReader::open(path).unwrap().collect::<Result<_, _>>().unwrap()
}

fn load_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn i(v: &Value) -> i64 {
    v.as_i64().unwrap_or_else(|| panic!("not an integer: {v}"))
}

/// Exact comparison of a double (digests hold shortest round-trip decimals).
#[track_caller]
fn eq(got: f64, want: &Value, what: &str) {
    assert!(got == f(want) || (got.is_nan() && f(want).is_nan()), "{what}: got {got:?}, digest {want}");
}

fn sum(values: impl Iterator<Item = f64>) -> f64 {
    values.fold(0.0, |a, v| a + v)
}

fn feature_points(f: &waymo::MapFeature) -> (&'static str, Vec<&waymo::MapPoint>) {
    match f.feature_data.as_ref().unwrap() {
        FeatureData::Lane(l) => ("lane", l.polyline.iter().collect()),
        FeatureData::RoadLine(l) => ("road_line", l.polyline.iter().collect()),
        FeatureData::RoadEdge(l) => ("road_edge", l.polyline.iter().collect()),
        FeatureData::StopSign(s) => ("stop_sign", s.position.iter().collect()),
        FeatureData::Crosswalk(p) => ("crosswalk", p.polygon.iter().collect()),
        FeatureData::SpeedBump(p) => ("speed_bump", p.polygon.iter().collect()),
        FeatureData::Driveway(p) => ("driveway", p.polygon.iter().collect()),
    }
}

fn check_scenario(s: &Scenario, bytes: usize, d: &Value, at: &str) {
    assert_eq!(s.scenario_id(), d["scenario_id"].as_str().unwrap(), "{at}");
    assert_eq!(bytes as i64, i(&d["serialized_bytes"]), "{at}");
    assert_eq!(i64::from(s.current_time_index()), i(&d["current_time_index"]), "{at}");
    assert_eq!(i64::from(s.sdc_track_index()), i(&d["sdc_track_index"]), "{at}");
    assert_eq!(s.timestamps_seconds.len() as i64, i(&d["num_timestamps"]), "{at}");
    for (k, (t, w)) in s.timestamps_seconds.iter().zip(d["timestamps_seconds"].as_array().unwrap()).enumerate() {
        eq(*t, w, &format!("{at} timestamps_seconds[{k}]"));
    }
    let ooi: Vec<i64> = d["objects_of_interest"].as_array().unwrap().iter().map(i).collect();
    assert_eq!(s.objects_of_interest.iter().map(|&v| i64::from(v)).collect::<Vec<_>>(), ooi, "{at}");
    let ttp = d["tracks_to_predict"].as_array().unwrap();
    assert_eq!(s.tracks_to_predict.len(), ttp.len(), "{at}");
    for (r, w) in s.tracks_to_predict.iter().zip(ttp) {
        assert_eq!(i64::from(r.track_index()), i(&w["track_index"]), "{at}");
        assert_eq!(i64::from(r.difficulty.unwrap_or(0)), i(&w["difficulty"]), "{at}");
    }

    assert_eq!(s.tracks.len() as i64, i(&d["num_tracks"]), "{at}");
    for (ti, (t, w)) in s.tracks.iter().zip(d["tracks"].as_array().unwrap()).enumerate() {
        let at = format!("{at} tracks[{ti}]");
        assert_eq!(i64::from(t.id()), i(&w["id"]), "{at}");
        assert_eq!(i64::from(t.object_type.unwrap_or(0)), i(&w["object_type"]), "{at}");
        assert_eq!(t.object_type().as_str_name(), w["object_type_name"].as_str().unwrap(), "{at}");
        assert_eq!(t.states.len() as i64, i(&w["num_states"]), "{at}");
        let valid: Vec<_> = t.states.iter().filter(|s| s.valid()).collect();
        assert_eq!(valid.len() as i64, i(&w["num_valid"]), "{at}");
        eq(sum(valid.iter().map(|s| s.center_x())), &w["sum_center_x"], &format!("{at} sum_center_x"));
        eq(sum(valid.iter().map(|s| s.center_y())), &w["sum_center_y"], &format!("{at} sum_center_y"));
        eq(sum(valid.iter().map(|s| f64::from(s.heading()))), &w["sum_heading"], &format!("{at} sum_heading"));
        let c = &t.states[s.current_time_index() as usize];
        let wc = &w["state_at_current_time_index"];
        eq(c.center_x(), &wc["center_x"], &format!("{at} center_x"));
        eq(c.center_y(), &wc["center_y"], &format!("{at} center_y"));
        eq(c.center_z(), &wc["center_z"], &format!("{at} center_z"));
        for (name, v) in [
            ("length", c.length()),
            ("width", c.width()),
            ("height", c.height()),
            ("heading", c.heading()),
            ("velocity_x", c.velocity_x()),
            ("velocity_y", c.velocity_y()),
        ] {
            eq(f64::from(v), &wc[name], &format!("{at} {name}"));
        }
        assert_eq!(c.valid(), wc["valid"].as_bool().unwrap(), "{at} valid");
    }

    assert_eq!(s.map_features.len() as i64, i(&d["num_map_features"]), "{at}");
    for (fi, (m, w)) in s.map_features.iter().zip(d["map_features"].as_array().unwrap()).enumerate() {
        let at = format!("{at} map_features[{fi}]");
        assert_eq!(m.id(), i(&w["id"]), "{at}");
        let (kind, pts) = feature_points(m);
        assert_eq!(kind, w["kind"].as_str().unwrap(), "{at}");
        assert_eq!(pts.len() as i64, i(&w["num_points"]), "{at}");
        eq(sum(pts.iter().map(|p| p.x())), &w["sum_x"], &format!("{at} sum_x"));
        eq(sum(pts.iter().map(|p| p.y())), &w["sum_y"], &format!("{at} sum_y"));
        match m.feature_data.as_ref().unwrap() {
            FeatureData::Lane(l) => {
                assert_eq!(i64::from(l.r#type.unwrap_or(0)), i(&w["type"]), "{at}");
                assert_eq!(l.r#type().as_str_name(), w["type_name"].as_str().unwrap(), "{at}");
                let ids = |k: &str| w[k].as_array().unwrap().iter().map(i).collect::<Vec<_>>();
                assert_eq!(l.entry_lanes, ids("entry_lanes"), "{at}");
                assert_eq!(l.exit_lanes, ids("exit_lanes"), "{at}");
                eq(l.speed_limit_mph(), &w["speed_limit_mph"], &format!("{at} speed_limit_mph"));
                assert_eq!(l.interpolating(), w["interpolating"].as_bool().unwrap(), "{at}");
                assert_eq!(l.left_neighbors.len() as i64, i(&w["num_left_neighbors"]), "{at}");
                assert_eq!(l.right_neighbors.len() as i64, i(&w["num_right_neighbors"]), "{at}");
                assert_eq!(l.left_boundaries.len() as i64, i(&w["num_left_boundaries"]), "{at}");
                assert_eq!(l.right_boundaries.len() as i64, i(&w["num_right_boundaries"]), "{at}");
            }
            FeatureData::RoadLine(l) => {
                assert_eq!(i64::from(l.r#type.unwrap_or(0)), i(&w["type"]), "{at}");
                assert_eq!(l.r#type().as_str_name(), w["type_name"].as_str().unwrap(), "{at}");
            }
            FeatureData::RoadEdge(l) => {
                assert_eq!(i64::from(l.r#type.unwrap_or(0)), i(&w["type"]), "{at}");
                assert_eq!(l.r#type().as_str_name(), w["type_name"].as_str().unwrap(), "{at}");
            }
            FeatureData::StopSign(st) => {
                let p = st.position.as_ref().unwrap();
                eq(p.x(), &w["position"]["x"], &format!("{at} x"));
                eq(p.y(), &w["position"]["y"], &format!("{at} y"));
                eq(p.z(), &w["position"]["z"], &format!("{at} z"));
                assert_eq!(st.lane, w["lanes"].as_array().unwrap().iter().map(i).collect::<Vec<_>>(), "{at}");
            }
            _ => {}
        }
    }

    assert_eq!(s.dynamic_map_states.len() as i64, i(&d["num_dynamic_map_states"]), "{at}");
    let counts: Vec<i64> = s.dynamic_map_states.iter().map(|m| m.lane_states.len() as i64).collect();
    assert_eq!(counts, d["lane_state_counts"].as_array().unwrap().iter().map(i).collect::<Vec<_>>(), "{at}");
    let at10 = d["lane_states_at_step_10"].as_array().unwrap();
    let got10 = &s.dynamic_map_states[10].lane_states;
    assert_eq!(got10.len(), at10.len(), "{at}");
    for (g, w) in got10.iter().zip(at10) {
        assert_eq!(g.lane(), i(&w["lane"]), "{at}");
        assert_eq!(i64::from(g.state.unwrap_or(0)), i(&w["state"]), "{at}");
        assert_eq!(g.state().as_str_name(), w["state_name"].as_str().unwrap(), "{at}");
        let p = g.stop_point.as_ref().unwrap();
        eq(p.x(), &w["stop_point"]["x"], &format!("{at} stop x"));
        eq(p.y(), &w["stop_point"]["y"], &format!("{at} stop y"));
        eq(p.z(), &w["stop_point"]["z"], &format!("{at} stop z"));
    }
}

/// The domain scene keeps what the digest says.
fn check_scene(scene: &Scene, d: &Value, at: &str) {
    assert_eq!(scene.scenario_id, d["scenario_id"].as_str().unwrap());
    assert_eq!(scene.current_index as i64, i(&d["current_time_index"]));
    let sdc = i(&d["sdc_track_index"]) as usize;
    for (ti, (a, w)) in scene.agents.iter().zip(d["tracks"].as_array().unwrap()).enumerate() {
        let at = format!("{at} agents[{ti}]");
        assert_eq!(a.id, i(&w["id"]), "{at}");
        assert_eq!(a.is_sdc, ti == sdc, "{at}");
        let c = scene.current_state(ti);
        let wc = &w["state_at_current_time_index"];
        assert_eq!(c.valid, wc["valid"].as_bool().unwrap(), "{at}");
        if c.valid {
            eq(c.x, &wc["center_x"], &at);
            eq(c.y, &wc["center_y"], &at);
            eq(f64::from(c.length), &wc["length"], &at);
            eq(f64::from(c.width), &wc["width"], &at);
        }
    }
    for w in d["map_features"].as_array().unwrap() {
        if i(&w["num_points"]) == 0 {
            continue;
        }
        let m = scene
            .map_features
            .iter()
            .find(|m| m.id == i(&w["id"]))
            .unwrap_or_else(|| panic!("{at}: feature {}", w["id"]));
        eq(sum(m.points.iter().map(|p| p[0])), &w["sum_x"], at);
        eq(sum(m.points.iter().map(|p| p[1])), &w["sum_y"], at);
    }
    let n10 = d["lane_states_at_step_10"].as_array().unwrap().len();
    assert_eq!(scene.signals.len(), n10, "{at}");
}

#[test]
fn every_shared_tfrecord_matches_its_official_digest() {
    let Some(dir) = shared_womd() else { return };
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "tfrecord") {
            continue;
        }
        let digest = load_json(&path.with_extension("digest.json"));
        let recs = records(&path);
        assert_eq!(recs.len() as i64, i(&digest["num_scenarios"]), "{}", path.display());
        for (k, (bytes, d)) in recs.iter().zip(digest["scenarios"].as_array().unwrap()).enumerate() {
            let at = format!("{}[{k}]", path.file_name().unwrap().to_string_lossy());
            let s = Scenario::decode(bytes.as_slice()).unwrap();
            check_scenario(&s, bytes.len(), d, &at);
            let scene = Scene::from_womd(&s, &Limits::default(), "scenario").unwrap_or_else(|e| panic!("{at}: {e}"));
            check_scene(&scene, d, &at);
            checked += 1;
        }
    }
    assert_eq!(checked, 8 + 64 + 1, "scenarios checked");
}

/// Compares a JSON tree from our decoder with the official MessageToDict.
fn compare(got: &Value, want: &Value, path: &str, diffs: &mut Vec<String>) {
    const FLOAT32: [&str; 6] = ["length", "width", "height", "heading", "velocity_x", "velocity_y"];
    match (got, want) {
        (Value::Object(g), Value::Object(w)) => {
            for k in w.keys().chain(g.keys()) {
                match (g.get(k), w.get(k)) {
                    (Some(a), Some(b)) => compare(a, b, &format!("{path}.{k}"), diffs),
                    (a, b) => diffs.push(format!("{path}.{k}: ours {a:?}, official {b:?}")),
                }
            }
        }
        (Value::Array(g), Value::Array(w)) => {
            if g.len() != w.len() {
                diffs.push(format!("{path}: {} items, official {}", g.len(), w.len()));
            }
            for (n, (a, b)) in g.iter().zip(w).enumerate() {
                compare(a, b, &format!("{path}[{n}]"), diffs);
            }
        }
        (Value::Number(a), Value::Number(b)) => {
            let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            let key = path.rsplit('.').next().unwrap_or("");
            let same = if FLOAT32.contains(&key) { a as f32 == b as f32 } else { a == b };
            if !same {
                diffs.push(format!("{path}: ours {a}, official {b}"));
            }
        }
        (a, b) if a == b => {}
        (a, b) => diffs.push(format!("{path}: ours {a}, official {b}")),
    }
}

#[test]
fn first_interactive_scenario_matches_message_to_dict_field_by_field() {
    let Some(dir) = shared_womd() else { return };
    let want = load_json(&dir.join("interactive-8.first.json"));
    let bytes = &records(&dir.join("interactive-8.tfrecord"))[0];
    // Decode with our generated types, re-encode, and render the result as
    // protobuf JSON through the descriptors of our schema: a field our types
    // dropped or misread shows up as a difference.
    let typed = Scenario::decode(bytes.as_slice()).unwrap();
    let pool = prost_reflect::DescriptorPool::decode(air2_core::proto::FILE_DESCRIPTOR_SET).unwrap();
    let desc = pool.get_message_by_name("waymo.open_dataset.Scenario").unwrap();
    let dynamic = prost_reflect::DynamicMessage::decode(desc, typed.encode_to_vec().as_slice()).unwrap();
    let opts = prost_reflect::SerializeOptions::new().use_proto_field_name(true).skip_default_fields(true);
    let mut ser = serde_json::Serializer::new(Vec::new());
    dynamic.serialize_with_options(&mut ser, &opts).unwrap();
    let got: Value = serde_json::from_slice(&ser.into_inner()).unwrap();
    let mut diffs = Vec::new();
    compare(&got, &want, "scenario", &mut diffs);
    assert!(diffs.is_empty(), "{} differences, first: {:#?}", diffs.len(), &diffs[..diffs.len().min(10)]);
    // The re-encoded bytes are the original record: nothing lost, same encoding.
    assert_eq!(typed.encode_to_vec(), *bytes, "re-encoding reproduces the record byte for byte");
}
