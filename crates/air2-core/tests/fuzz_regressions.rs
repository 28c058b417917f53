//! Replays the fuzz targets' committed inputs through the very checks the
//! fuzzer runs (`air2_core::fuzz_checks`): the seed corpora (`fuzz/seeds/`, made
//! by `cargo run -p air2-core --example fuzz_seeds`), which must also stay meaningful
//! (request seeds pass validation, record seeds hold a scenario), and every
//! input a fuzzer once failed on (`fuzz/regressions/<target>/`), which must
//! now pass.

use std::path::{Path, PathBuf};

/// The inputs in `fuzz/<dir>`, which must exist: a folder that moved or
/// vanished would otherwise pass as "nothing to replay".
fn files(dir: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz").join(dir);
    let entries = std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let mut v: Vec<PathBuf> =
        entries.map(|e| e.unwrap().path()).filter(|p| p.is_file() && p.extension().is_none_or(|x| x != "md")).collect();
    v.sort();
    v
}

#[test]
fn request_seeds_pass_validation() {
    let seeds = files("seeds/request");
    assert!(seeds.len() >= 2, "the request seed corpus is missing");
    for f in seeds {
        assert!(
            air2_core::fuzz_checks::request(&std::fs::read(&f).unwrap()),
            "{} does not pass validation",
            f.display()
        );
    }
}

#[test]
fn tfrecord_seeds_hold_scenarios() {
    let seeds = files("seeds/tfrecord");
    assert!(seeds.len() >= 2, "the tfrecord seed corpus is missing");
    for f in seeds {
        assert_eq!(air2_core::fuzz_checks::tfrecord(&std::fs::read(&f).unwrap()), 1, "{}", f.display());
    }
}

#[test]
fn inputs_that_once_failed_now_pass() {
    for f in files("regressions/request") {
        eprintln!("request {}", f.display());
        air2_core::fuzz_checks::request(&std::fs::read(&f).unwrap());
    }
    for f in files("regressions/tfrecord") {
        eprintln!("tfrecord {}", f.display());
        air2_core::fuzz_checks::tfrecord(&std::fs::read(&f).unwrap());
    }
}
