//! Training at scale, in miniature: examples streamed from many shard folders
//! with memory that does not grow with their number, training straight from
//! TFRecord files, data parallel replicas, and (with the `vulkan` feature)
//! the Vulkan device from the command line, each ending in a model the
//! server loads.

use std::path::{Path, PathBuf};
use std::process::Command;

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(args).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

fn p(path: &Path) -> String {
    path.to_str().unwrap().to_string()
}

/// The log's lines as JSON.
fn log(run_dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The server's own loader accepts the model.
fn server_loads(model: &str) {
    let bytes = std::fs::read(model.trim()).unwrap();
    air2::inference::AirModel::load(&bytes, &air2::runtime::SessionOptions::default()).expect("the server loads it");
}

fn config(data: &str, anchors: &Path, out: &Path, extra: &str) -> String {
    format!(
        "{data}\nanchors = {:?}\nout = {:?}\nversion = \"test\"\nsteps = 3\nbatch_size = 3\nwarmup_steps = 1\n{extra}\n",
        p(anchors),
        p(out)
    )
}

/// Splits a TFRecord file into files of `per` records each.
fn split(file: &Path, per: usize, dir: &Path) -> Vec<PathBuf> {
    let records: Vec<Vec<u8>> = air2_core::tfrecord::RecordReader::open(file).unwrap().map(Result::unwrap).collect();
    records
        .chunks(per)
        .enumerate()
        .map(|(i, chunk)| {
            let path = dir.join(format!("part-{i}.tfrecord"));
            let mut w = air2_core::tfrecord::RecordWriter::create(&path).unwrap();
            for r in chunk {
                w.write_record(r).unwrap();
            }
            drop(w);
            path
        })
        .collect()
}

/// The same examples as 1 shard and as 24: the run over 24 holds no more
/// memory (peak RSS, which the trainer logs each step) than the run over 1,
/// beyond noise. Loading or mapping every shard would grow it with the
/// shards' 100+ MB of images.
#[test]
fn memory_does_not_grow_with_the_number_of_shards() {
    let dir = tempfile::tempdir().unwrap();
    let d = |s: &str| dir.path().join(s);
    run(&["simulate", "--scenarios", "72", "--seed", "21", "--out", &p(&d("s.tfrecord"))]);
    std::fs::create_dir(d("parts")).unwrap();
    let parts = split(&d("s.tfrecord"), 3, &d("parts"));
    assert_eq!(parts.len(), 24);
    run(&["examples", "--scenarios", &p(&d("s.tfrecord")), "--out", &p(&d("one"))]);
    let many: Vec<String> = parts
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let out = d(&format!("shard-{i}"));
            run(&["examples", "--scenarios", &p(f), "--out", &p(&out)]);
            p(&out)
        })
        .collect();
    run(&["anchors", "--shards", &p(&d("one")), "--out", &p(&d("anchors.json"))]);
    let rows = |s: &str| -> u64 {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(Path::new(s).join("meta.json")).unwrap()).unwrap();
        m["rows"].as_u64().unwrap()
    };
    assert_eq!(many.iter().map(|s| rows(s)).sum::<u64>(), rows(&p(&d("one"))), "the same examples");
    let peak = |shards: &[String], name: &str| -> u64 {
        let list = shards.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ");
        let cfg = config(&format!("shards = [{list}]"), &d("anchors.json"), &d(name), "steps = 6\nbatch_size = 4");
        let cfg = cfg.replace("steps = 3\nbatch_size = 3\n", "");
        std::fs::write(d(&format!("{name}.toml")), cfg).unwrap();
        server_loads(&run(&["train-air", "--config", &p(&d(&format!("{name}.toml")))]));
        log(&d(name)).iter().map(|l| l["peak_rss_bytes"].as_u64().expect("peak RSS logged")).max().unwrap()
    };
    let (one, twenty_four) = (peak(&[p(&d("one"))], "run-one"), peak(&many, "run-many"));
    eprintln!("peak RSS: 1 shard {} MB, 24 shards {} MB", one >> 20, twenty_four >> 20);
    assert!(
        twenty_four <= one + one / 10 + (16 << 20),
        "24 shards: {} MB against 1 shard: {} MB",
        twenty_four >> 20,
        one >> 20
    );
}

/// `scenarios = [...]` trains straight from TFRecord files (rasterized on
/// the fly), here on two replicas (`device = "flex,flex"`), and exports a
/// model the server loads; AIR² trains on its pairs the same way.
#[test]
fn training_reads_tfrecord_files_on_two_replicas() {
    let dir = tempfile::tempdir().unwrap();
    let d = |s: &str| dir.path().join(s);
    run(&["simulate", "--scenarios", "24", "--seed", "5", "--out", &p(&d("s.tfrecord"))]);
    run(&["examples", "--scenarios", &p(&d("s.tfrecord")), "--out", &p(&d("shard"))]);
    run(&["anchors", "--shards", &p(&d("shard")), "--out", &p(&d("anchors.json"))]);
    let data = format!("scenarios = [{:?}]", p(&d("s.tfrecord")));
    std::fs::write(
        d("air.toml"),
        config(&data, &d("anchors.json"), &d("air"), "device = \"flex,flex\"\nshuffle_buffer = 8"),
    )
    .unwrap();
    server_loads(&run(&["train-air", "--config", &p(&d("air.toml"))]));
    let lines = log(&d("air"));
    assert_eq!(lines.len(), 3);
    assert!(lines.iter().all(|l| l["loss"].as_f64().unwrap().is_finite()));
    let joint = format!(
        "scenarios = [{:?}]\nanchors = {:?}\nair_run = {:?}\nout = {:?}\nsteps = 2\nbatch_size = 2\nwarmup_steps = 1\nshuffle_buffer = 4\n",
        p(&d("s.tfrecord")),
        p(&d("anchors.json")),
        p(&d("air")),
        p(&d("joint"))
    );
    std::fs::write(d("joint.toml"), joint).unwrap();
    let air2 = run(&["train-air2", "--config", &p(&d("joint.toml")), "--device", "flex,flex"]);
    let air = air2::inference::AirModel::load(
        &std::fs::read(d("air/air.onnx")).unwrap(),
        &air2::runtime::SessionOptions::default(),
    )
    .unwrap();
    air2::inference::JointModel::load(&std::fs::read(air2.trim()).unwrap(), Some(air), &Default::default())
        .expect("the server loads the AIR² model");
}

/// Both data sources given, or neither: a clear error, not a guess.
#[test]
fn a_config_names_one_data_source() {
    let dir = tempfile::tempdir().unwrap();
    let d = |s: &str| dir.path().join(s);
    let both = config("shards = [\"a\"]\nscenarios = [\"b\"]", &d("x.json"), &d("r"), "");
    std::fs::write(d("both.toml"), both).unwrap();
    std::fs::write(d("x.json"), "{}").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train"))
        .args(["train-air", "--config", &p(&d("both.toml"))])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not both") || err.contains("x.json"), "{err}");
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train"))
        .args(["train-air", "--config", &p(&d("both.toml")), "--device", "gpu:0"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("device `gpu:0`"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `train-air --device vulkan:cpu` (lavapipe standing in for a GPU) trains
/// and exports a model the server loads. Skips without a Vulkan device
/// unless `CI` is set.
#[cfg(feature = "vulkan")]
#[test]
fn train_air_on_vulkan_exports_a_model_the_server_loads() {
    let dir = tempfile::tempdir().unwrap();
    let d = |s: &str| dir.path().join(s);
    run(&["simulate", "--scenarios", "12", "--seed", "6", "--out", &p(&d("s.tfrecord"))]);
    run(&["examples", "--scenarios", &p(&d("s.tfrecord")), "--out", &p(&d("shard"))]);
    run(&["anchors", "--shards", &p(&d("shard")), "--out", &p(&d("anchors.json"))]);
    let data = format!("shards = [{:?}]", p(&d("shard")));
    std::fs::write(d("air.toml"), config(&data, &d("anchors.json"), &d("air"), "device = \"vulkan:0\"")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train"))
        .args(["train-air", "--config", &p(&d("air.toml")), "--device", "vulkan:cpu"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    if !o.status.success() && err.contains("device `vulkan:cpu`") && !air2_core::fixture::under_ci() {
        eprintln!("SKIP: no Vulkan CPU device (install mesa-vulkan-drivers): {err}");
        return;
    }
    assert!(o.status.success(), "{err}");
    server_loads(&String::from_utf8(o.stdout).unwrap());
    // The flag overrode the config, and the run folder records what ran.
    assert!(std::fs::read_to_string(d("air/config.toml")).unwrap().contains("device = \"vulkan:cpu\""));
}
