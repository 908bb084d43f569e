//! Segment labeling (as rl-teacher and Uni-RLHF label): a pair shown as two clips of the same
//! steps `[start, end)` cut from its two trajectories, instead of two whole episodes. The pair
//! records the window; each side shows the window's part of its own trajectory, `[start,
//! min(end, T))`, as the states `start..=min(end, T)`. The synthetic label compares the rewards
//! of the shown steps, the export says which steps were shown, and DPO counts the
//! log-likelihood of the shown steps only (a GRU still carries its hidden state from reset).
//!
//! Both trajectories of a pair start from the same state, so the window is the same stretch of
//! time in both. It is drawn inside the shorter trajectory, so both clips have the window's
//! length; where the shorter one has fewer steps than the window, the window starts at 0 and
//! the shorter clip ends where its episode did (a fall is part of what is shown). A branch
//! pair's window starts at its branch and needs to fit only the longer trajectory: where a
//! twin falls within it, its clip ends with the fall while the other's goes on.

use serde::{Deserialize, Serialize};

use crate::data::trajectory::Trajectory;

/// How a batch's segments are cut.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SegmentSpec {
    /// Steps per clip (at least 1).
    pub steps: usize,
    /// The first step shown; `None`: drawn per pair, uniformly where the window fits in the
    /// shorter trajectory. A fixed start past that point is moved back so the window fits.
    pub start: Option<usize>,
}

impl SegmentSpec {
    /// Refuses a spec that cannot cut a clip.
    pub fn check(&self) -> Result<(), String> {
        if self.steps == 0 {
            return Err("a segment needs at least 1 step".into());
        }
        Ok(())
    }

    /// The window `[start, end)` of a pair whose trajectories have `len_a` and `len_b` steps;
    /// `draw(n)` returns a uniform integer in `0..n` (the caller's seeded generator).
    /// `branch`: a branch pair's first sampled step (`noise_window[0]`). Without a fixed start
    /// the clip then starts there (moved back where the window would not fit the longer
    /// trajectory; the shorter one's clip ends where its episode did), since before it both
    /// trajectories are one and the same episode: a clip drawn there would show two identical
    /// films and count no step of the pair's difference.
    pub fn window(
        &self,
        len_a: usize,
        len_b: usize,
        branch: Option<usize>,
        draw: impl FnOnce(usize) -> usize,
    ) -> [usize; 2] {
        let shorter = len_a.min(len_b);
        let longer = len_a.max(len_b);
        let room = shorter.saturating_sub(self.steps);
        let start = match (self.start, branch) {
            (Some(s), _) => s.min(room),
            // Moved back only as far as the longer trajectory needs: where a twin ends before
            // the clip would, its clip ends with its episode, so the clips show the one
            // falling and the other going on (a window kept inside the shorter one would end
            // both at the fall and show mostly the steps they share).
            (None, Some(b)) => b
                .min(longer.saturating_sub(self.steps))
                .min(shorter.saturating_sub(1)),
            (None, None) => draw(room + 1),
        };
        [start, (start + self.steps).min(longer)]
    }
}

/// A branch pair's clip: its noise window (`[start, end)` as recorded) and `tail` steps after
/// it. A segment starts at its pair's branch, so this is the segment of the window's length
/// plus the tail; where a twin fell inside its window the recorded window is cut short, so the
/// longer of the pair's two windows is the one to pass.
pub fn branch_clip(noise_window: [usize; 2], tail: usize) -> SegmentSpec {
    SegmentSpec {
        steps: noise_window[1].saturating_sub(noise_window[0]) + tail,
        start: None,
    }
}

/// The steps of a `len`-step trajectory that a pair's window shows: `[start, min(end, len))`.
pub fn shown(window: [usize; 2], len: usize) -> std::ops::Range<usize> {
    window[0].min(len)..window[1].min(len)
}

/// Checks a recorded window against a pair's trajectories: it must be non-empty and start
/// inside both.
pub fn check_window(window: [usize; 2], len_a: usize, len_b: usize) -> Result<(), String> {
    let [start, end] = window;
    if start >= end {
        return Err(format!("segment [{start}, {end}) is empty"));
    }
    let shorter = len_a.min(len_b);
    if start >= shorter {
        return Err(format!(
            "segment [{start}, {end}) starts after the end of a trajectory of {shorter} steps"
        ));
    }
    Ok(())
}

/// The sum of the rewards of the shown steps (what a segment pair's synthetic label compares);
/// absent for a trajectory without rewards.
pub fn shown_return(t: &Trajectory, window: [usize; 2]) -> Option<f64> {
    t.has_rewards()
        .then(|| t.rewards[shown(window, t.len())].iter().sum())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_fits_in_the_shorter_trajectory_and_a_fixed_start_is_moved_back() {
        let random = SegmentSpec {
            steps: 25,
            start: None,
        };
        // room = 80 - 25: the draw sees 56 choices and its answer is the start.
        let mut asked = 0;
        let w = random.window(100, 80, None, |n| {
            asked = n;
            n - 1
        });
        assert_eq!((asked, w), (56, [55, 80]));
        assert_eq!(random.window(100, 80, None, |_| 0), [0, 25]);
        // Shorter than the window: from 0, as far as the longer one goes.
        assert_eq!(random.window(10, 40, None, |n| n - 1), [0, 25]);
        assert_eq!(random.window(10, 12, None, |_| 0), [0, 12]);
        let fixed = SegmentSpec {
            steps: 25,
            start: Some(70),
        };
        assert_eq!(fixed.window(100, 100, None, |_| unreachable!()), [70, 95]);
        assert_eq!(fixed.window(100, 80, None, |_| unreachable!()), [55, 80]);
        // A branch pair's clip starts at its branch, moved back where it would not fit; a
        // fixed start still wins.
        assert_eq!(
            random.window(100, 80, Some(30), |_| unreachable!()),
            [30, 55]
        );
        // The branch's clip needs to fit only the longer trajectory: the shorter clip ends
        // where its episode did (steps 70..80), the longer shows the window (70..95).
        assert_eq!(
            random.window(100, 80, Some(70), |_| unreachable!()),
            [70, 95]
        );
        assert_eq!(shown([70, 95], 80), 70..80);
        assert_eq!(
            random.window(100, 80, Some(90), |_| unreachable!()),
            [75, 100]
        );
        assert_eq!(
            random.window(100, 100, Some(90), |_| unreachable!()),
            [75, 100]
        );
        // A branch past the shorter one's end (not a real branch pair) still starts inside it.
        assert_eq!(
            random.window(100, 40, Some(60), |_| unreachable!()),
            [39, 64]
        );
        check_window([39, 64], 100, 40).unwrap();
        assert_eq!(
            fixed.window(100, 100, Some(3), |_| unreachable!()),
            [70, 95]
        );
        assert_eq!(shown([0, 25], 10), 0..10);
        assert_eq!(shown([55, 80], 100), 55..80);
        for (a, b) in [(100, 80), (10, 40), (10, 12), (1, 1)] {
            for d in [0, usize::MAX] {
                let w = random.window(a, b, None, |n| d.min(n - 1));
                check_window(w, a, b).unwrap();
            }
        }
        assert!(
            SegmentSpec {
                steps: 0,
                start: None
            }
            .check()
            .is_err()
        );
    }

    #[test]
    fn a_branch_clip_is_its_window_and_the_tail_from_the_branch() {
        let clip = branch_clip([40, 50], 20);
        assert_eq!(clip.steps, 30);
        // The window starts at the branch and shows the noise and the 20 steps after it.
        assert_eq!(
            clip.window(100, 100, Some(40), |_| unreachable!()),
            [40, 70]
        );
        // A twin that fell in its window (recorded [40, 45)): its clip ends with the fall.
        assert_eq!(clip.window(45, 100, Some(40), |_| unreachable!()), [40, 70]);
        assert_eq!(shown([40, 70], 45), 40..45);
        assert_eq!(branch_clip([7, 8], 0).steps, 1);
    }

    #[test]
    fn a_bad_window_is_named() {
        assert_eq!(
            check_window([5, 5], 10, 10).unwrap_err(),
            "segment [5, 5) is empty"
        );
        assert_eq!(
            check_window([12, 20], 30, 12).unwrap_err(),
            "segment [12, 20) starts after the end of a trajectory of 12 steps"
        );
        check_window([11, 20], 30, 12).unwrap();
    }
}
