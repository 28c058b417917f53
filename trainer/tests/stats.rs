//! `air2-train stats` end to end on generated fixture files: one column per
//! file, and numbers that follow from how the fixture's pair moves (two
//! vehicles on straight paths at 9 and 8 m/s, valid throughout).

use std::path::Path;
use std::process::Command;

use air2_core::fixture::{FixtureSpec, scenario};

fn write(path: &Path, seeds: &[u64]) {
    let mut w = air2_core::tfrecord::RecordWriter::create(path).unwrap();
    for &seed in seeds {
        w.write_scenario(&scenario(&FixtureSpec::small(seed))).unwrap();
    }
    w.into_inner().unwrap();
}

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(args).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn stats_describe_each_file_side_by_side() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, json) = (dir.path().join("a.tfrecord"), dir.path().join("b.tfrecord"), dir.path().join("s.json"));
    write(&a, &[1, 2, 3]);
    write(&b, &[4, 5]);
    let out = run(&[
        "stats",
        "--scenarios",
        a.to_str().unwrap(),
        "--scenarios",
        b.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        out.contains(&format!("{}: scenes: 3 used, 0 skipped, 0 implausible states ignored", a.display())),
        "{out}"
    );
    assert!(out.contains("| statistic | `a.tfrecord` | `b.tfrecord` |"), "{out}");
    assert!(out.contains("| scenes used / skipped | 3 / 0 | 2 / 0 |"), "{out}");
    assert!(out.contains("| speed now, m/s: median (p10 – p90) | 8.5 (8.0 – 9.0) | 8.5 (8.0 – 9.0) |"), "{out}");

    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["thresholds"]["view_m"], serde_json::json!([-44.8, 134.4, -44.8, 44.8]));
    let f = &v["files"][0];
    let n = |k: &str| f[k].as_f64().unwrap();
    assert_eq!((f["pair_agents"].as_u64(), f["with_8s_future"].as_u64()), (Some(6), Some(6)));
    assert_eq!(f["types"]["vehicle"], 1.0);
    // 8 s at 9 and 8 m/s: 72 and 64 m, straight on, both go, on the map.
    let d = &f["displacement_8s_m"];
    assert!(
        (d["median"].as_f64().unwrap() - 68.0).abs() < 0.01 && (d["p90"].as_f64().unwrap() - 72.0).abs() < 0.01,
        "{d}"
    );
    assert_eq!((n("going_straight"), n("turning_left"), n("changing_lanes"), n("off_map")), (1.0, 0.0, 0.0, 0.0));
    assert!(f["acceleration_mps2"]["p90"].as_f64().unwrap().abs() < 1e-4);
    assert!(f["map_distance_m"]["p90"].as_f64().unwrap() < 2.0, "{}", f["map_distance_m"]);
    let dep = &f["dependence"];
    assert_eq!((dep["pairs"].as_u64(), dep["p_both_go"].as_f64()), (Some(3), Some(1.0)));
    assert_eq!(dep["mutual_information_bits"], 0.0);
    assert!(f["map_points_in_view"]["median"].as_f64().unwrap() > 1000.0);
    assert_eq!(v["files"][1]["scenes"]["used"], 2);

    // The files may also follow one flag.
    let out = run(&["stats", "--scenarios", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(out.contains("| scenes used / skipped | 3 / 0 | 2 / 0 |"), "{out}");
}

#[test]
fn stats_on_the_shared_files_count_every_scene() {
    let mut files = Vec::new();
    for f in ["real-dev-62.tfrecord.gz", "random-64.tfrecord", "real-1.tfrecord"] {
        let Some(path) = air2_core::fixture::shared_data(&format!("womd/{f}")) else { return };
        files.push(path);
    }
    let args: Vec<&str> =
        ["stats"].into_iter().chain(files.iter().flat_map(|f| ["--scenarios", f.to_str().unwrap()])).collect();
    let out = run(&args);
    assert!(out.contains("| scenes used / skipped | 62 / 0 | 64 / 0 | 1 / 0 |"), "{out}");
}
