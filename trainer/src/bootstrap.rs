//! Bootstrap intervals for `air2-train eval`: how far a score on a few dozen
//! scenes can be trusted.
//!
//! The scored scenes are drawn with replacement, as many as were scored,
//! `resamples` times, from a fixed seed (a rerun prints the same numbers).
//! Every method is scored on every draw, the same draw for all of them, so
//! the difference between two methods is paired: it moves only where their
//! predictions of the drawn scenes differ. A draw's mAP is `mAP_averaged`
//! over the breakdowns its scenes make present, as the metric reports it
//! (`air2_metrics::SceneScores`), and so is its overlap rate (lower is
//! better: the most confident mode runs into another road user). The 2.5th
//! and 97.5th percentiles of the draws bound the 95% interval. On real-dev-62, whose cyclist breakdowns
//! rest on one pair, that pair is in about 63% of the draws and its three
//! breakdowns with it: the width shows how much of a headline it carries.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use air2_metrics::{MetricValues, SceneScores};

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

/// One method's mAP and overlap rate over all scored scenes, and their
/// intervals.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodScores {
    pub method: String,
    pub map: f64,
    pub map_interval: Interval,
    pub overlap_rate: f64,
    pub overlap_rate_interval: Interval,
}

/// The reference method's mAP and overlap rate minus another's, their
/// intervals, the share of draws in which the reference's mAP is higher,
/// and the share in which its overlap rate is no higher.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Lead {
    pub over: String,
    pub map_difference: f64,
    pub map_interval: Interval,
    pub share_ahead: f64,
    pub overlap_rate_difference: f64,
    pub overlap_rate_interval: Interval,
    pub share_overlap_no_higher: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Bootstrap {
    pub resamples: usize,
    pub seed: u64,
    pub scenes: usize,
    pub reference: String,
    pub methods: Vec<MethodScores>,
    pub leads: Vec<Lead>,
}

/// Draws `resamples` resamples of the scenes behind `scores` (every method
/// scored on the same scenes, in the same order) and summarises each
/// method's mAP and overlap rate and `reference`'s lead over each other
/// method. None without resamples, scenes or `reference`.
pub fn bootstrap(scores: &[(String, SceneScores)], reference: &str, resamples: usize, seed: u64) -> Option<Bootstrap> {
    let n = scores.first()?.1.len();
    if resamples == 0 || n == 0 {
        return None;
    }
    assert!(scores.iter().all(|(_, s)| s.len() == n), "every method is scored on the same scenes");
    let r = scores.iter().position(|(name, _)| name == reference)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // draws[method][resample]
    let mut draws: Vec<Vec<MetricValues>> = vec![Vec::with_capacity(resamples); scores.len()];
    let mut indices = vec![0; n];
    for _ in 0..resamples {
        for i in indices.iter_mut() {
            *i = rng.random_range(0..n);
        }
        for (d, (_, s)) in draws.iter_mut().zip(scores) {
            d.push(s.average(indices.iter().copied()));
        }
    }
    let full: Vec<MetricValues> = scores.iter().map(|(_, s)| s.average(0..n)).collect();
    let of = |d: &[MetricValues], f: fn(&MetricValues) -> f64| Interval::of(d.iter().map(f).collect());
    let methods = scores
        .iter()
        .zip(&draws)
        .zip(&full)
        .map(|(((name, _), d), all)| MethodScores {
            method: name.clone(),
            map: all.map,
            map_interval: of(d, |m| m.map),
            overlap_rate: all.overlap_rate,
            overlap_rate_interval: of(d, |m| m.overlap_rate),
        })
        .collect();
    let leads = (0..scores.len())
        .filter(|&m| m != r)
        .map(|m| {
            let diff = |f: fn(&MetricValues) -> f64| -> Vec<f64> {
                draws[r].iter().zip(&draws[m]).map(|(a, b)| f(a) - f(b)).collect()
            };
            let share =
                |d: &[f64], keep: fn(f64) -> bool| d.iter().filter(|&&x| keep(x)).count() as f64 / resamples as f64;
            let (map, overlap) = (diff(|v| v.map), diff(|v| v.overlap_rate));
            Lead {
                over: scores[m].0.clone(),
                map_difference: full[r].map - full[m].map,
                share_ahead: share(&map, |x| x > 0.0),
                map_interval: Interval::of(map),
                overlap_rate_difference: full[r].overlap_rate - full[m].overlap_rate,
                share_overlap_no_higher: share(&overlap, |x| x <= 0.0),
                overlap_rate_interval: Interval::of(overlap),
            }
        })
        .collect();
    Some(Bootstrap { resamples, seed, scenes: n, reference: reference.to_string(), methods, leads })
}

/// The two markdown tables `eval` prints under its metrics.
pub fn markdown(b: &Bootstrap) -> String {
    let range = |i: &Interval| format!("{:.4} – {:.4}", i.low, i.high);
    let signed = |i: &Interval| format!("{:+.4} – {:+.4}", i.low, i.high);
    let mut md = format!(
        "Bootstrap over the {} scored scenes ({} resamples with replacement, seed {:#x}; 95% intervals):\n\n\
         | method | mAP | 95% interval | overlap rate | 95% interval |\n| --- | ---: | ---: | ---: | ---: |\n",
        b.scenes, b.resamples, b.seed
    );
    for m in &b.methods {
        md += &format!(
            "| `{}` | {:.4} | {} | {:.4} | {} |\n",
            m.method,
            m.map,
            range(&m.map_interval),
            m.overlap_rate,
            range(&m.overlap_rate_interval)
        );
    }
    md += &format!(
        "\n| `{0}` against | mAP difference | 95% interval | `{0}` higher | overlap-rate difference | 95% interval | `{0}` no higher |\n\
         | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
        b.reference
    );
    for l in &b.leads {
        md += &format!(
            "| `{}` | {:+.4} | {} | {:.1}% | {:+.4} | {} | {:.1}% |\n",
            l.over,
            l.map_difference,
            signed(&l.map_interval),
            100.0 * l.share_ahead,
            l.overlap_rate_difference,
            signed(&l.overlap_rate_interval),
            100.0 * l.share_overlap_no_higher
        );
    }
    md
}
