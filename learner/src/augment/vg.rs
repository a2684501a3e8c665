//! Value-guided filtering (VG): rank candidate segments by their advantage under a critic
//! trained on the real demonstrations, and keep the top fraction.
//!
//! The score of a segment of n steps from `o_0` to `o_n` with rewards `r_0 … r_{n−1}` is its
//! n-step advantage `Σ_{j<n} γʲ·r_j + γⁿ·V(o_n) − V(o_0)` (no bootstrap when it terminated) —
//! not its Q or its return, which would favour the carry-and-hold phase (rewards ~20 per step)
//! over the reach and grasp phases (rewards ~1), whose segments a policy needs as much. A
//! segment scores high when it does better than the critic expects from where it starts.

use shared::layout::OBS_DIM;

/// One candidate, as the scorer needs it.
#[derive(Clone, Copy, Debug)]
pub struct Candidate<'a> {
    /// Its first observation.
    pub first: &'a [f32],
    /// The observation after its last step.
    pub last: &'a [f32],
    /// Its rewards, in the critic's units.
    pub rewards: &'a [f32],
    /// Its last step ended the episode by failure.
    pub terminated: bool,
}

/// The advantages of `cands` under `value` (which fills V for a batch of observations
/// `[b, 36]`), per control step discount `gamma`, evaluated in batches of `batch`.
pub fn advantages(cands: &[Candidate<'_>], gamma: f32, batch: usize, mut value: impl FnMut(&[f32], &mut [f32])) -> Vec<f64> {
    let mut out = Vec::with_capacity(cands.len());
    let mut obs = vec![0.0f32; 2 * batch * OBS_DIM];
    let mut v = vec![0.0f32; 2 * batch];
    for chunk in cands.chunks(batch.max(1)) {
        let b = chunk.len();
        for (i, c) in chunk.iter().enumerate() {
            obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(c.first);
            obs[(b + i) * OBS_DIM..(b + i + 1) * OBS_DIM].copy_from_slice(c.last);
        }
        value(&obs[..2 * b * OBS_DIM], &mut v[..2 * b]);
        for (i, c) in chunk.iter().enumerate() {
            let g = gamma as f64;
            let ret: f64 = c.rewards.iter().enumerate().map(|(j, &r)| g.powi(j as i32) * r as f64).sum();
            let boot = if c.terminated { 0.0 } else { g.powi(c.rewards.len() as i32) * v[b + i] as f64 };
            out.push(ret + boot - v[i] as f64);
        }
    }
    out
}

/// The indices of the `keep` fraction (0 < keep ≤ 1) of `scores` with the highest values (at
/// least one if there are any), in descending score order; ties by index.
pub fn top_fraction(scores: &[f64], keep: f64) -> Vec<usize> {
    let n = ((scores.len() as f64 * keep).round() as usize).clamp(usize::from(!scores.is_empty()), scores.len());
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    idx.truncate(n);
    idx
}

/// What value guidance writes: the top `keep` fraction of `scores` ([`top_fraction`]), cut to the
/// `want` best of those when there are more, returned in generation (index) order. The cut is by
/// score: cutting the generation-ordered list instead would drop kept segments at random.
pub fn select(scores: &[f64], keep: f64, want: usize) -> Vec<usize> {
    let mut idx = top_fraction(scores, keep);
    idx.truncate(want);
    idx.sort_unstable();
    idx
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A constructed set under a known critic V(o) = 10·o[0]: the kept segments are those with
    /// the highest advantage, not the highest return.
    #[test]
    fn keeps_high_advantage_segments_not_high_return_ones() {
        let o = |x: f32| {
            let mut v = vec![0.0f32; OBS_DIM];
            v[0] = x;
            v
        };
        // (start, end, rewards, terminated) and the advantage worked out by hand (γ = 0.5):
        let set = [
            (o(5.0), o(0.0), vec![4.0, 4.0], false), // return 6, adv 6 + 0.25·0 − 50 = −44
            (o(0.0), o(1.0), vec![0.5, 0.5], false), // return 0.75, adv 0.75 + 2.5 − 0 = 3.25
            (o(1.0), o(1.0), vec![1.0, 0.0], false), // adv 1 + 2.5 − 10 = −6.5
            (o(0.0), o(9.0), vec![0.0, 0.0], true),  // terminated: no bootstrap, adv 0
            (o(0.2), o(3.0), vec![0.0, 1.0], false), // adv 0.5 + 7.5 − 2 = 6
        ];
        let cands: Vec<Candidate<'_>> =
            set.iter().map(|(a, b, r, t)| Candidate { first: a, last: b, rewards: r, terminated: *t }).collect();
        let adv = advantages(&cands, 0.5, 2, |obs, v| {
            for (i, o) in obs.chunks_exact(OBS_DIM).enumerate() {
                v[i] = 10.0 * o[0];
            }
        });
        for (a, want) in adv.iter().zip([-44.0, 3.25, -6.5, 0.0, 6.0]) {
            assert!((a - want).abs() < 1e-5, "{adv:?}");
        }
        assert_eq!(top_fraction(&adv, 0.4), vec![4, 1]);
        assert_eq!(top_fraction(&adv, 1.0), vec![4, 1, 3, 2, 0]);
        assert_eq!(top_fraction(&adv, 0.01), vec![4], "at least one");
        assert!(top_fraction(&[], 0.5).is_empty());
        // More kept than wanted: the best ones by score, written in generation order.
        assert_eq!(select(&adv, 0.6, 2), vec![1, 4]);
        assert_eq!(select(&adv, 0.6, 10), vec![1, 3, 4]);
        assert_eq!(select(&[1.0, 5.0, 2.0, 4.0, 3.0, 0.0], 1.0, 3), vec![1, 3, 4]);
    }
}
