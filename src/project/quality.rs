//! Label-quality statistics: per-labeler counts, decision times, position bias (left-choice
//! rate), agreement with synthetic labels (the paper reports 95%), gold-pair accuracy,
//! self-consistency on repeated pairs, and inter-labeler agreement (Cohen's kappa per pair of
//! labelers, Fleiss' kappa over all pairs with two or more labels).

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;

use crate::store::labels::Choice;
use crate::store::stats::HumanLabel;

/// A share: `agree` of `n` (rate absent when n = 0).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct Share {
    pub n: usize,
    pub agree: usize,
    pub rate: Option<f64>,
}

impl Share {
    fn add(&mut self, ok: bool) {
        self.n += 1;
        self.agree += ok as usize;
        self.rate = Some(self.agree as f64 / self.n as f64);
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct LabelerQuality {
    pub labeler: String,
    pub labels: usize,
    pub left: usize,
    pub right: usize,
    pub equal: usize,
    pub cant_tell: usize,
    pub median_decision_ms: Option<f64>,
    /// left / (left + right): 0.5 is no position bias.
    pub left_rate: Option<f64>,
    /// Decisive labels on pairs with unequal returns that pick the higher return.
    pub synthetic_agreement: Share,
    /// The same on gold pairs (large return gaps) only.
    pub gold_accuracy: Share,
    /// A pair and its repeat answered the same way (same trajectory, or both equal).
    pub self_consistency: Share,
    /// How far apart a labeler answered a pair and its repeat.
    pub repeat_spacing: RepeatSpacing,
}

/// The distance between a labeler's answers to a pair and to its repeat (either first): the
/// labeler's labels in between, and minutes. A short distance measures memory, not
/// consistency.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct RepeatSpacing {
    /// Original–repeat pairs answered by the same labeler.
    pub n: usize,
    pub min_labels_between: Option<usize>,
    pub median_labels_between: Option<f64>,
    pub min_minutes: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct CohenKappa {
    pub labelers: [String; 2],
    pub common_pairs: usize,
    pub kappa: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Quality {
    pub overall: LabelerQuality,
    pub labelers: Vec<LabelerQuality>,
    pub fleiss_kappa: Option<f64>,
    /// Pairs (with two or more usable labels) that the Fleiss kappa is over.
    pub fleiss_pairs: usize,
    pub cohen_kappa: Vec<CohenKappa>,
}

/// A label's verdict on the pair's stored trajectories: 0 = a, 1 = b, 2 = about equal;
/// `None` for "can't tell".
fn category(l: &HumanLabel) -> Option<usize> {
    match l.choice {
        Choice::CantTell => None,
        Choice::Equal => Some(2),
        Choice::Left | Choice::Right => Some(if l.chosen_traj == Some(l.traj_a) {
            0
        } else {
            1
        }),
    }
}

fn median(v: &mut [i64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_unstable();
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2] as f64
    } else {
        (v[n / 2 - 1] + v[n / 2]) as f64 / 2.0
    })
}

fn summarize(name: &str, labels: &[&HumanLabel], all: &[HumanLabel]) -> LabelerQuality {
    let mut q = LabelerQuality {
        labeler: name.to_string(),
        labels: labels.len(),
        ..Default::default()
    };
    let mut times = Vec::new();
    for l in labels {
        times.push(l.decision_ms);
        match l.choice {
            Choice::Left => q.left += 1,
            Choice::Right => q.right += 1,
            Choice::Equal => q.equal += 1,
            Choice::CantTell => q.cant_tell += 1,
        }
        if let (Some(c), Some(s)) = (l.chosen_traj, l.synthetic_chosen) {
            q.synthetic_agreement.add(c == s);
            if l.gold {
                q.gold_accuracy.add(c == s);
            }
        }
    }
    q.median_decision_ms = median(&mut times);
    if q.left + q.right > 0 {
        q.left_rate = Some(q.left as f64 / (q.left + q.right) as f64);
    }
    // Repeats: the same labeler's answer on the original pair.
    for l in labels.iter().filter(|l| l.repeat_of.is_some()) {
        if l.choice == Choice::CantTell {
            continue;
        }
        let original = all.iter().find(|o| {
            Some(o.pair_id) == l.repeat_of && o.labeler == l.labeler && o.choice != Choice::CantTell
        });
        if let Some(o) = original {
            q.self_consistency.add(o.chosen_traj == l.chosen_traj);
        }
    }
    // Repeat spacing: over this summary's labels, per labeler in label-id order.
    let mut between = Vec::new();
    let mut minutes: Vec<f64> = Vec::new();
    for l in labels.iter().filter(|l| l.repeat_of.is_some()) {
        let Some(o) = labels
            .iter()
            .find(|o| Some(o.pair_id) == l.repeat_of && o.labeler == l.labeler)
        else {
            continue;
        };
        let (lo, hi) = (o.id.min(l.id), o.id.max(l.id));
        between.push(
            labels
                .iter()
                .filter(|x| x.labeler == l.labeler && x.id > lo && x.id < hi)
                .count() as i64,
        );
        minutes.push((l.created_at - o.created_at).abs() as f64 / 60_000.0);
    }
    q.repeat_spacing = RepeatSpacing {
        n: between.len(),
        min_labels_between: between.iter().min().map(|&b| b as usize),
        median_labels_between: median(&mut between),
        min_minutes: minutes.iter().copied().reduce(f64::min),
    };
    q
}

/// Fleiss' kappa for items rated by varying numbers of raters: `counts[i][j]` raters put item
/// i in category j; items with fewer than two ratings are skipped.
pub fn fleiss_kappa(counts: &[[usize; 3]]) -> (Option<f64>, usize) {
    let items: Vec<&[usize; 3]> = counts
        .iter()
        .filter(|c| c.iter().sum::<usize>() >= 2)
        .collect();
    if items.is_empty() {
        return (None, 0);
    }
    let mut p_bar = 0.0;
    let mut totals = [0usize; 3];
    let mut all = 0usize;
    for c in &items {
        let n: usize = c.iter().sum();
        let agree: usize = c.iter().map(|&k| k * k).sum::<usize>() - n;
        p_bar += agree as f64 / (n * (n - 1)) as f64;
        for j in 0..3 {
            totals[j] += c[j];
        }
        all += n;
    }
    p_bar /= items.len() as f64;
    let p_e: f64 = totals
        .iter()
        .map(|&t| (t as f64 / all as f64).powi(2))
        .sum();
    let kappa = (p_e < 1.0).then(|| (p_bar - p_e) / (1.0 - p_e));
    (kappa, items.len())
}

/// Cohen's kappa of two raters' categories over the same items.
pub fn cohen_kappa(pairs: &[(usize, usize)]) -> Option<f64> {
    if pairs.is_empty() {
        return None;
    }
    let n = pairs.len() as f64;
    let p_o = pairs.iter().filter(|(a, b)| a == b).count() as f64 / n;
    let mut ma = [0usize; 3];
    let mut mb = [0usize; 3];
    for &(a, b) in pairs {
        ma[a] += 1;
        mb[b] += 1;
    }
    let p_e: f64 = (0..3).map(|j| ma[j] as f64 * mb[j] as f64 / (n * n)).sum();
    (p_e < 1.0).then(|| (p_o - p_e) / (1.0 - p_e))
}

pub fn quality(labels: &[HumanLabel]) -> Quality {
    let mut by_labeler: BTreeMap<&str, Vec<&HumanLabel>> = BTreeMap::new();
    for l in labels {
        by_labeler.entry(&l.labeler).or_default().push(l);
    }
    let everyone: Vec<&HumanLabel> = labels.iter().collect();
    let mut counts: BTreeMap<i64, [usize; 3]> = BTreeMap::new();
    // (labeler, pair) -> category, for Cohen's kappa.
    let mut rated: HashMap<(&str, i64), usize> = HashMap::new();
    for l in labels {
        if let Some(c) = category(l) {
            counts.entry(l.pair_id).or_default()[c] += 1;
            rated.insert((&l.labeler, l.pair_id), c);
        }
    }
    let (fleiss_kappa, fleiss_pairs) = fleiss_kappa(&counts.values().copied().collect::<Vec<_>>());
    let names: Vec<&str> = by_labeler.keys().copied().collect();
    let mut cohen = Vec::new();
    for (i, a) in names.iter().enumerate() {
        for b in &names[i + 1..] {
            let common: Vec<(usize, usize)> = rated
                .iter()
                .filter(|((who, _), _)| who == a)
                .filter_map(|((_, pair), &ca)| rated.get(&(*b, *pair)).map(|&cb| (ca, cb)))
                .collect();
            if !common.is_empty() {
                cohen.push(CohenKappa {
                    labelers: [a.to_string(), b.to_string()],
                    common_pairs: common.len(),
                    kappa: cohen_kappa(&common),
                });
            }
        }
    }
    Quality {
        overall: summarize("(all)", &everyone, labels),
        labelers: by_labeler
            .iter()
            .map(|(name, ls)| summarize(name, ls, labels))
            .collect(),
        fleiss_kappa,
        fleiss_pairs,
        cohen_kappa: cohen,
    }
}

/// Per pair: the share of its usable human labels that agree with the pair's majority verdict
/// (1.0 = unanimous); pairs without usable labels are absent.
pub fn pair_agreement(labels: &[HumanLabel]) -> HashMap<i64, f64> {
    let mut counts: HashMap<i64, [usize; 3]> = HashMap::new();
    for l in labels {
        if let Some(c) = category(l) {
            counts.entry(l.pair_id).or_default()[c] += 1;
        }
    }
    counts
        .into_iter()
        .map(|(p, c)| {
            let n: usize = c.iter().sum();
            (p, *c.iter().max().unwrap_or(&0) as f64 / n as f64)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cohen_matches_the_textbook_example() {
        // 50 items: yes/yes 20, yes/no 5, no/yes 10, no/no 15: p_o 0.7, p_e 0.5, kappa 0.4.
        let mut v = vec![(0, 0); 20];
        v.extend(vec![(0, 1); 5]);
        v.extend(vec![(1, 0); 10]);
        v.extend(vec![(1, 1); 15]);
        assert!((cohen_kappa(&v).unwrap() - 0.4).abs() < 1e-12);
        assert_eq!(cohen_kappa(&[(0, 0), (0, 0)]), None);
    }

    #[test]
    fn fleiss_is_one_for_unanimous_and_negative_for_split_raters() {
        let (k, n) = fleiss_kappa(&[[3, 0, 0], [0, 3, 0], [0, 0, 2], [1, 0, 0]]);
        assert_eq!(n, 3);
        assert!((k.unwrap() - 1.0).abs() < 1e-12);
        let (k, _) = fleiss_kappa(&[[1, 1, 0], [1, 1, 0]]);
        assert!(k.unwrap() < 0.0);
    }
}
