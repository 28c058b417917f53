//! `air2-train inspect` reads the shipped fixture through the root library.

use std::process::Command;

#[test]
fn inspect_prints_one_json_line_per_scenario() {
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/fixtures/intersections.tfrecord");
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(["inspect", "--scenarios", fixture]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3, "two scenarios and the summary");
    assert_eq!(lines[2], serde_json::json!({"scenes_used": 2, "scenes_skipped": 0, "implausible_states_ignored": 0}));
    for (i, l) in lines[..2].iter().enumerate() {
        assert_eq!(l["index"], i);
        assert_eq!(l["objects_of_interest"].as_array().unwrap().len(), 2);
        assert!(l["map_points"].as_u64().unwrap() > 1000);
    }
}

#[test]
fn inspect_fails_clearly_on_a_corrupt_file() {
    let dir = std::env::temp_dir().join(format!("air2-inspect-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.tfrecord");
    std::fs::write(&path, [1u8, 0, 0, 0, 0, 0, 0, 0, 9, 9, 9, 9]).unwrap();
    let o =
        Command::new(env!("CARGO_BIN_EXE_air2-train")).args(["inspect", "--scenarios"]).arg(&path).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("record at byte 0") && err.contains("checksum"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}
