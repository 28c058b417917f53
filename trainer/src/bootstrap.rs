//! Bootstrap intervals for `air2-train eval`: how far a score on a few dozen
//! scenes can be trusted.
//!
//! The scored scenes are drawn with replacement, as many as were scored,
//! `resamples` times, from a fixed seed (a rerun prints the same numbers).
//! Every method is scored on every draw, the same draw for all of them, so
//! the difference between two methods is paired: it moves only where their
//! predictions of the drawn scenes differ. A draw's mAP is `mAP_averaged`
//! over the breakdowns its scenes make present, as the metric reports it
//! (`air2_metrics::SceneScores`). The 2.5th and 97.5th percentiles of the
//! draws bound the 95% interval. On real-dev-62, whose cyclist breakdowns
//! rest on one pair, that pair is in about 63% of the draws and its three
//! breakdowns with it: the width shows how much of a headline it carries.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use air2_metrics::SceneScores;

use crate::stats::percentile;

/// The seed of the draws (any fixed number: it makes reruns agree).
pub const SEED: u64 = 0x5eed_b007;

/// A 95% interval: the 2.5th and 97.5th percentiles of the draws.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Interval {
    pub low: f64,
    pub high: f64,
}

impl Interval {
    fn of(mut draws: Vec<f64>) -> Self {
        draws.sort_by(f64::total_cmp);
        Self { low: percentile(&draws, 0.025), high: percentile(&draws, 0.975) }
    }
}

/// One method's mAP over all scored scenes and its interval.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodMap {
    pub method: String,
    pub map: f64,
    pub interval: Interval,
}

/// The reference method's mAP minus another's, its interval, and the share
/// of draws in which the reference scored higher.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Lead {
    pub over: String,
    pub difference: f64,
    pub interval: Interval,
    pub share_ahead: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Bootstrap {
    pub resamples: usize,
    pub seed: u64,
    pub scenes: usize,
    pub reference: String,
    pub methods: Vec<MethodMap>,
    pub leads: Vec<Lead>,
}

/// Draws `resamples` resamples of the scenes behind `scores` (every method
/// scored on the same scenes, in the same order) and summarises each
/// method's mAP and `reference`'s lead over each other method. None without
/// resamples or scenes.
pub fn bootstrap(scores: &[(String, SceneScores)], reference: &str, resamples: usize, seed: u64) -> Option<Bootstrap> {
    let n = scores.first()?.1.len();
    if resamples == 0 || n == 0 {
        return None;
    }
    assert!(scores.iter().all(|(_, s)| s.len() == n), "every method is scored on the same scenes");
    let r = scores.iter().position(|(name, _)| name == reference)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // draws[method][resample]
    let mut draws = vec![Vec::with_capacity(resamples); scores.len()];
    let mut indices = vec![0; n];
    for _ in 0..resamples {
        for i in indices.iter_mut() {
            *i = rng.random_range(0..n);
        }
        for (d, (_, s)) in draws.iter_mut().zip(scores) {
            d.push(s.map_averaged(indices.iter().copied()));
        }
    }
    let full: Vec<f64> = scores.iter().map(|(_, s)| s.map_averaged(0..n)).collect();
    let methods = scores
        .iter()
        .zip(&draws)
        .zip(&full)
        .map(|(((name, _), d), &map)| MethodMap { method: name.clone(), map, interval: Interval::of(d.clone()) })
        .collect();
    let leads = (0..scores.len())
        .filter(|&m| m != r)
        .map(|m| {
            let diff: Vec<f64> = draws[r].iter().zip(&draws[m]).map(|(a, b)| a - b).collect();
            Lead {
                over: scores[m].0.clone(),
                difference: full[r] - full[m],
                share_ahead: diff.iter().filter(|&&d| d > 0.0).count() as f64 / resamples as f64,
                interval: Interval::of(diff),
            }
        })
        .collect();
    Some(Bootstrap { resamples, seed, scenes: n, reference: reference.to_string(), methods, leads })
}

/// The two markdown tables `eval` prints under its metrics.
pub fn markdown(b: &Bootstrap) -> String {
    let mut md = format!(
        "Bootstrap over the {} scored scenes ({} resamples with replacement, seed {:#x}; 95% intervals):\n\n\
         | method | mAP | 95% interval |\n| --- | ---: | ---: |\n",
        b.scenes, b.resamples, b.seed
    );
    for m in &b.methods {
        md += &format!("| `{}` | {:.4} | {:.4} – {:.4} |\n", m.method, m.map, m.interval.low, m.interval.high);
    }
    md += &format!(
        "\n| `{}` against | mAP difference | 95% interval | resamples where `{}` is higher |\n| --- | ---: | ---: | ---: |\n",
        b.reference, b.reference
    );
    for l in &b.leads {
        md += &format!(
            "| `{}` | {:+.4} | {:+.4} – {:+.4} | {:.1}% |\n",
            l.over,
            l.difference,
            l.interval.low,
            l.interval.high,
            100.0 * l.share_ahead
        );
    }
    md
}
