//! Where a query's right answer was lost: for an answer that is not right, which stage of the
//! localizer would have had to do better (the "find which stage loses the right answer").
//!
//! Given the true pose, the stages are checked from the last to the first:
//! - **decision**: the best candidate is right, but it was not accepted (score bar or margin);
//! - **ICP**: refined from the truth itself, ICP converges away from it;
//! - **verification**: a wrong pose scores at least as high as the truth refined by ICP, so finding
//!   the truth would not have changed the answer;
//! - otherwise the truth would have won had it been among the candidates, and the search lost it:
//!   **not proposed** (no fast-path hypothesis near it), **ranked out** (one exists, but below the
//!   refined ones), or **refined away** (a refined hypothesis near it did not end at a pose that
//!   beats the answer). For `bnb` alone every search loss is "not proposed".

use super::{MapIndex, Method};
use crate::geometry::{pose_error, Pose2};
use crate::localizer::Localization;
use crate::scan::Scan;

/// A hypothesis this close to the truth (translation [m], rotation [rad]) counts as proposing it:
/// ICP's basin of convergence, well beyond the 0.3 m / 3 degree tolerance of a right answer.
pub const NEAR_TRUTH: (f64, f64) = (1.0, 10.0 * std::f64::consts::PI / 180.0);

/// The stage that lost a query's right answer (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LostAt {
    /// No fast-path hypothesis near the truth (keypoints or matching), and no fallback candidate
    /// near it either (in `auto` also when the fast path answered alone, so the fallback never ran).
    NotProposed,
    /// A hypothesis near the truth exists, but ranked below the ones refined.
    RankedOut,
    /// A hypothesis near the truth was refined, but did not end at a pose that beats the answer.
    RefinedAway,
    /// ICP started at the truth converges away from it.
    Icp,
    /// A wrong pose scores at least as high as the truth refined by ICP.
    Verification,
    /// The best candidate is right, but it was not accepted.
    Decision,
}

impl LostAt {
    /// Every stage, in the order of the module documentation's search-to-decision walk.
    pub const ALL: [LostAt; 6] = [
        LostAt::NotProposed,
        LostAt::RankedOut,
        LostAt::RefinedAway,
        LostAt::Icp,
        LostAt::Verification,
        LostAt::Decision,
    ];

    /// The spelling in reports (`not_proposed`, ...).
    pub fn as_str(self) -> &'static str {
        match self {
            LostAt::NotProposed => "not_proposed",
            LostAt::RankedOut => "ranked_out",
            LostAt::RefinedAway => "refined_away",
            LostAt::Icp => "icp",
            LostAt::Verification => "verification",
            LostAt::Decision => "decision",
        }
    }
}

/// Why one query's answer is not right, with the figures the verdict rests on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diagnosis {
    /// The stage that lost the right answer.
    pub lost_at: LostAt,
    /// Rank (0 = first) in the fast path's refinement order (then the hypotheses it leaves out, by
    /// support) of the first hypothesis within [`NEAR_TRUTH`] of the truth;
    /// `None` when there is none (or the method was `bnb`).
    pub truth_rank: Option<usize>,
    /// The verifier's score of the truth refined by ICP (0 when ICP found too few
    /// correspondences).
    pub refined_truth_score: f64,
    /// How far ICP moved the truth (translation [m], rotation [rad]).
    pub refined_truth_shift: (f64, f64),
}

/// The verdict from the measured facts (the walk of the module documentation).
pub fn lost_at(
    best_is_right: bool,
    truth_drifts: bool,
    refined_truth_score: f64,
    answer_score: f64,
    truth_rank: Option<usize>,
    refined: usize,
) -> LostAt {
    if best_is_right {
        LostAt::Decision
    } else if truth_drifts {
        LostAt::Icp
    } else if refined_truth_score <= answer_score {
        LostAt::Verification
    } else {
        match truth_rank {
            None => LostAt::NotProposed,
            Some(r) if r >= refined => LostAt::RankedOut,
            Some(_) => LostAt::RefinedAway,
        }
    }
}

impl MapIndex {
    /// Why `answer` (what [`MapIndex::localize`] returned for `scan` with `method`) is not right
    /// against the true pose `truth`, where right means within `tolerance` (translation [m],
    /// rotation [rad]); `None` when it is right. Recomputes the hypotheses, ICP from the truth and
    /// the verifier's score there: a few milliseconds, for evaluation rather than for queries.
    pub fn diagnose(
        &self,
        scan: &Scan,
        truth: &Pose2,
        answer: &Localization,
        method: Method,
        tolerance: (f64, f64),
    ) -> Option<Diagnosis> {
        let within = |p: &Pose2, (dt, da): (f64, f64)| {
            let (t, a) = pose_error(p, truth);
            t <= dt && a <= da
        };
        let localized = answer.status == crate::verify::Status::Localized;
        if localized && answer.map_from_laser.is_some_and(|p| within(&p, tolerance)) {
            return None;
        }
        let scan = &scan.with_canonical_angles();
        let inputs = self.scan_inputs(scan, method != Method::Bnb);
        let (truth_rank, refined_count) = if method == Method::Bnb {
            (None, 0)
        } else {
            let hypotheses = self
                .features
                .hypotheses_within(&inputs.descriptors, &inputs.headings)
                .0;
            // The refinement order, then the hypotheses it leaves out, by support.
            let mut order = self.refinement_order(scan, &hypotheses);
            let refined = order.len();
            for h in &hypotheses {
                if !order.contains(&h.map_from_laser) {
                    order.push(h.map_from_laser);
                }
            }
            let rank = order.iter().position(|p| within(p, NEAR_TRUTH));
            (rank, refined)
        };
        let refined = self.icp.refine(&inputs.points, &inputs.features, truth);
        let (refined_truth_score, refined_truth_shift) = match &refined {
            Some(r) => (
                self.verifier.score(scan, &r.map_from_laser).score,
                pose_error(&r.map_from_laser, truth),
            ),
            None => (0.0, (0.0, 0.0)),
        };
        let best_is_right = answer.best_candidate.is_some_and(|p| within(&p, tolerance));
        let truth_drifts = refined.is_some()
            && (refined_truth_shift.0 > tolerance.0 || refined_truth_shift.1 > tolerance.1);
        Some(Diagnosis {
            lost_at: lost_at(
                best_is_right,
                truth_drifts,
                refined_truth_score,
                answer.score,
                truth_rank,
                refined_count,
            ),
            truth_rank,
            refined_truth_score,
            refined_truth_shift,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_walk_blames_the_last_stage_that_could_have_saved_the_answer() {
        // A right best overrides everything after it.
        assert_eq!(lost_at(true, true, 0.9, 0.5, None, 12), LostAt::Decision);
        // ICP leaving the truth is blamed before the scores are compared.
        assert_eq!(lost_at(false, true, 0.9, 0.5, Some(0), 12), LostAt::Icp);
        // A wrong pose scoring as high as the truth: verification, ties included.
        assert_eq!(
            lost_at(false, false, 0.7, 0.7, Some(0), 12),
            LostAt::Verification
        );
        assert_eq!(
            lost_at(false, false, 0.6, 0.7, None, 12),
            LostAt::Verification
        );
        // The truth would have won: the search lost it, by rank.
        assert_eq!(
            lost_at(false, false, 0.8, 0.7, None, 12),
            LostAt::NotProposed
        );
        assert_eq!(
            lost_at(false, false, 0.8, 0.7, Some(12), 12),
            LostAt::RankedOut
        );
        assert_eq!(
            lost_at(false, false, 0.8, 0.7, Some(11), 12),
            LostAt::RefinedAway
        );
    }
}
