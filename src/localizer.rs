//! The layered localizer: the map side built once ([`MapIndex::build`]), then, per scan,
//! the CIF fast path (hypotheses from matched keypoint triangles and pairs -> weighted ICP ->
//! verification) and, when it has no confident answer, the exhaustive branch-and-bound fallback whose
//! candidates go through the same ICP and verification. One decision over all verified candidates.

use crate::bnb::{BnbConfig, BnbMatcher, BnbResult};
use crate::cif::{CifConfig, CifExtractor, Descriptor};
use crate::error::ConfigError;
use crate::geometry::{heading, pose2, Pose2};
use crate::heading_prior::{HeadingMask, HeadingPriorConfig, WallDirections};
use crate::icp::{Alignment, Feature, IcpConfig, IcpMap};
use crate::keypoints::{KeypointConfig, KeypointDetector};
use crate::map::OccupancyGrid;
use crate::resample::{ResampleConfig, Resampler};
use crate::scan::Scan;
use crate::triangles::{Hypothesis, MapFeatures, TriangleConfig};
use crate::verify::{Decision, PoseScore, ScoreProgress, Status, Verifier, VerifyConfig};
use nalgebra::{Matrix3, Point2};
use serde::{Deserialize, Serialize};
use std::time::Instant;

mod diagnose;
pub use diagnose::{Diagnosis, LostAt, NEAR_TRUTH};

/// When the fast path's answer is trusted without the fallback, and how much work each path does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LayeringConfig {
    /// Hypotheses of the fast path refined by ICP and verified, best first by support (with the
    /// `promoted_cif_hypotheses` after them). Default 10.
    ///
    /// Measured and not adopted (2026-12-15):
    /// - Refining 12 more in `auto` before the fallback (on some ACES queries a pose near the
    ///   truth ranks below the 12th: query 204's 16th): the whole ACES case stayed at 76.9 %
    ///   right, Intel gained a wrong answer (0.7 to 1.0 %), and the fallback's queries took longer.
    /// - A cascade: triangle hypotheses alone (no pairs), the best 4 refined, the same accept
    ///   tiers, before the full fast path. `auto`'s median fell to 0.4x and `cif`'s to 0.56x on the
    ///   report's queries (two workers), but `auto` went from 1.2 to 2.1 % wrong: with 4 candidates a
    ///   wrong best often has no distinct runner-up, so its margin is its whole score. Held to a
    ///   score of 0.85 the cascade would have answered 90 of the 422 alone (none wrong), too few to
    ///   move the median.
    /// - Refining 12 hypotheses at least 1 m or 10 degrees apart (skipping those near a better
    ///   one): on the ACES case's queries a pose near the truth was among them for 105 instead of
    ///   101, but on the whole cases `auto` lost one right answer, and `cif` lost 3 right answers
    ///   and gained 1, with 1 wrong answer more and 2 fewer.
    /// - 8 instead of 12: the queries the fast path answered took 0.79x the time, but `auto` lost
    ///   2 right answers and `cif` went from 73.9 / 4.5 % to 72.5 / 5.2 % on the report's queries.
    /// - Refining all 12 on voxel-filtered points (0.2 m) and again on all points only when a
    ///   candidate becomes the best or the runner-up: refinement proper took 0.6x the time, but
    ///   the re-refinements gave it back (the fast path's total was unchanged back to back), and
    ///   outcomes moved both ways.
    /// - Refinement in two stages (2026-12-18): 4 ICP iterations for each of the 12, then to the
    ///   end only those whose score bound there reached the best exact score so far less 0.3 (in
    ///   the full or the strict score), the others kept as candidates at their coarse pose, with
    ///   the bound there. Refinement took 0.65x the time on the Intel case's queries and 0.75-0.8x
    ///   on ACES (the fast path 0.8-0.9x), and on every 7th query (203) no outcome of `auto` or `cif`
    ///   changed; but on every 5th (567) `auto` turned freiburg-079 query 400 from right to wrong.
    ///   Its fast path's runner-up, refined, scores 0.47 against the wrong best's 0.57, which keeps
    ///   the third tier (margin 0.2) shut; after 4 iterations that hypothesis's bound was under
    ///   0.27, so it was left behind, the margin became 0.33 and the fast path answered alone. A
    ///   coarse bound does not bound the refined score, and the tiers read margins of 0.2-0.25.
    ///   (`abandon_after_iterations` now stops such refinements only 0.5 under the best bound,
    ///   after 8 iterations, and keeps them as candidates.)
    /// - 4 + 1 instead of 10 + 2 (2026-12-18, afternoon; every 2nd localizable query of the five
    ///   logs, 1225, and the whole cases, 396): the fast path 0.6-0.7x, `auto` 1041 right / 25
    ///   wrong on the logs against 1023 / 16 (1036 / 23 with the ICP phases and the abandonment),
    ///   the corridor's 180-degree and repeated-room twins never refined.
    ///   Offline, on the cases' queries, a band wide enough to keep every hypothesis that ends
    ///   within 0.3 of the best would finish 47 % of them (0.4 after 6 iterations) to 58 % (0.5
    ///   after 8). Of the 12 refined poses only 5-8 % end within 1-10 cm of an earlier one, so
    ///   stopping runs that meet one saves little too.
    /// - 8 + 2 instead of 10 + 2 (2026-12-18, evening, with `IcpConfig::approximate_stride` at 2): on
    ///   the 1225 log queries `auto` 1034 / 21 against 1031 / 20 and `cif` 937 / 50 against
    ///   934 / 44; the whole cases unchanged (364 / 3, 343 / 9).
    pub max_cif_hypotheses: usize,
    /// Hypotheses below the first `max_cif_hypotheses` (by support) that are refined and verified
    /// too: those whose unrefined pose puts the most scan endpoints within `prerank_hit_distance_m`
    /// of an occupied cell ([`Verifier::coarse_hit_fraction`]). 0 promotes none. Default 2 (with
    /// 10 by support).
    ///
    /// Support and descriptor similarity miss poses that geometry shows at once: on the two cases'
    /// localizable queries (2026-12-18) a hypothesis that ICP takes to the truth ranked within the
    /// first 12 by support for 249 of the 262 Intel queries that have one among the 50 (84 of 92 on
    /// ACES), within the first 4 by this coarse share for 253 (86), within its first 12 for 261
    /// (88). Measured against the 12 by support (`auto` and `cif`, one worker each, right / wrong
    /// %):
    /// - these 10 + 2: the report's 422 queries `cif` 78.4 / 3.6 against 73.9 / 4.7, `auto` 86.0 /
    ///   0.9 against 86.5 / 0.7; every 7th of the five logs and the cases (409) `cif` 73.1 / 4.6
    ///   against 68.9 / 4.4, `auto` 85.3 / 1.5 both; every 5th (566) `cif` 77.7 / 3.7 against 71.9 /
    ///   4.1, `auto` 86.4 / 1.2 against 85.7 / 1.2. Same time. Of the 5 right `auto` answers the
    ///   report's queries lost (3 gained), 3 are ACES queries (44, 47, 202) where a 180-degree
    ///   twin is now refined: on query 44 it scores 0.597 and the truth, refined, 0.39 (0.59 once
    ///   polished), a verification weakness the support ranking had hidden.
    /// - the 12 best by the coarse share alone: `cif` 78.0 / 3.3, `auto` 86.3 / 1.2 on the report's
    ///   queries.
    /// - fewer refined, on the whole cases (right / wrong answers against 258 / 11 on Intel and
    ///   81 / 3 on ACES for `cif`, 280 / 3 and 87 / 1 for `auto`): 8 + 2 `cif` 257 / 15 and 80 / 5,
    ///   6 + 2 258 / 13 and 80 / 6, 6 + 4 256 / 11 and 80 / 5; `auto` the same but 279 / 3 at 6 + 4.
    ///   Fewer refined means fewer runner-ups, and more confident wrong answers.
    /// - an early stop (the first 4 by support, or those and 2 promoted, then the rest only when
    ///   the accept tiers do not hold): `auto`'s median 0.66-0.72x and `cif`'s 0.77-0.9x on the
    ///   report's queries, but `auto` 1-2 more wrong there and 2-3 more on every 7th. The
    ///   abstentions it turned into answers were right and wrong about equally, at margins of
    ///   0.2-0.9 either way: the runner-ups that keep the decision honest are often among
    ///   hypotheses 5-12. Counting the unrefined ones as runner-ups at their coarse share kept the
    ///   answers but gave back most of the time.
    pub promoted_cif_hypotheses: usize,
    /// See `promoted_cif_hypotheses` [m]. Default 0.3: on the two cases' queries it ranked the
    /// hypotheses better than 0.2 and 0.5 did (0.2 m was as good on ACES, 0.5 m on Intel).
    pub prerank_hit_distance_m: f64,
    /// Candidates of branch and bound refined and verified.
    pub max_bnb_candidates: usize,
    /// In `auto`, the fallback searches the heading steps the scan's heading prior allows first
    /// (the prior the fast path's matches pass, [`crate::heading_prior`]) and decides on them
    /// alone. When that decision is `ambiguous`, it is the answer: the headings left out could
    /// only add runner-ups, or a better best at a heading the prior rules out. Otherwise the
    /// search is completed to every heading ([`BnbMatcher::search_rest`], from the runner-up floor
    /// of the allowed headings' best) and the answer is the full search's, so the prior never
    /// changes a `localized` answer nor hides its runner-ups: the true heading of a cluttered
    /// scan can be one it rules out. `--method bnb` always searches every heading. Default true.
    ///
    /// Measured 2026-12-25 on the `znver1` host, one thread, the report's 422 queries, on and off
    /// alternated in two rounds: the same answer for every query; `auto`'s 95th percentile 143.4
    /// and 104.2 ms against 151.4 and 127.7, its median 6.01 and 5.07 ms against 5.91 and 5.26.
    /// Of the 179 queries that fell back, the 45 answered `ambiguous` at the allowed headings took
    /// a per-query median of 0.43x the search time, the 134 completed 1.02x. Outcomes the same on
    /// all of the two cases' queries, localizable or not (455 + 220), and on the shipped sample.
    ///
    /// Measured and not taken: the allowed headings alone, searching the others only when nothing
    /// fits at all. It halved the 95th percentile (82 ms against 179-189) with the same answers
    /// on every localizable query tried (the report's 422, every 5th query of the five indoor
    /// logs, the whole cases), but runner-ups at the headings left out had kept two scans of
    /// unmapped places from wrong answers: Intel case query 80 (`ambiguous`, margin 0.07, became
    /// `localized` 12 m off with 0.12) and the shipped sample's query 35 (`not_found` became
    /// `localized` 17 m off).
    pub fallback_heading_prior: bool,
    /// In `auto`, the fast path answers alone when one of these tiers holds for its `localized` best
    /// (any one suffices); otherwise the fallback runs. More keypoints agreeing on one pose is evidence
    /// a lower score lacks, so the tiers trade keypoints for score.
    pub accept_tiers: Vec<AcceptTier>,
    /// A refinement whose pose, after this many ICP iterations, has a score bound
    /// ([`Verifier::score_bounds`]) under the best bound so far less `abandon_below_best` stops
    /// there: it stays a candidate at that pose and bound (verified in full only if it becomes
    /// the best or the runner-up), so the runner-ups that keep the decision honest are still
    /// there. 0 never abandons. Default 8: the correspondence distance has reached its final
    /// value (after 6 iterations) and the pose moves centimetres at most from there.
    ///
    /// Measured 2026-12-18 with `IcpConfig::approximate_until_m` (one thread): ICP iterations on
    /// the Intel case's queries 80 -> 55 thousand, ACES 30.7 -> 25.3 (refinement 0.8x and 0.9x);
    /// every 2nd localizable query of the five logs (1225) `auto` 1021 right / 18 wrong -> 1022 /
    /// 18, `cif` 928 / 40 -> 929 / 40; the whole cases (396) the same counts. After 6 iterations,
    /// or with a band of 0.4, the answers were as close (one wrong answer more or fewer) and the
    /// time within the noise. A band of 0.3 after 4 iterations had turned a right answer wrong
    /// (see `max_cif_hypotheses`): 0.5 is the band that keeps every hypothesis ending within 0.3
    /// of the best on the cases' queries.
    pub abandon_after_iterations: usize,
    /// See `abandon_after_iterations`. Default 0.5.
    pub abandon_below_best: f64,
    /// The fast path refines its first this many poses (in `refinement_order`) as above; the others
    /// are probes: after `probe_iterations` ICP iterations, a probe whose score bound is under the
    /// best bound so far less `probe_below_best` stops there and stays a candidate at that pose and
    /// bound, like an abandoned refinement. The probes are there for the runner-ups they may turn
    /// into (a 180-degree twin, a repeated room); most of them are not close, and two iterations
    /// tell. Default 2 (with 2 iterations and a band of 0.2); `usize::MAX` refines every pose to
    /// the end.
    ///
    /// Measured 2026-12-24 against no probes (one thread for times; right / wrong %):
    /// - the fast path's median on the cases' and the ACES and CSAIL logs' queries (every 2nd,
    ///   295, each query run with both settings in turn): over two runs 0.82-0.92x per building,
    ///   0.86x and 0.85x pooled;
    /// - every 2nd localizable query of the five logs and the cases (1423): `auto` 85.2 / 1.5
    ///   against 84.8 / 1.5, `cif` 77.7 / 3.9 against 77.4 / 3.4; the report's 422: `auto` 87.0 /
    ///   0.5 against 86.7 / 0.7, `cif` 79.9 / 3.3 against 79.9 / 2.6; the whole cases `auto` 282 / 2
    ///   (Intel) and 87 / 0 (ACES) against 281 / 2 and 87 / 0.
    /// - every 5th (567): `auto` 85.5 / 1.8 against 85.9 / 1.4, `cif` 78.5 / 4.2 against 79.0 /
    ///   3.4. Its 4 changed outcomes all went the wrong way: freiburg-079 400 and 2285 from
    ///   ambiguous to wrong (a runner-up left as a probe would have come within the decision's
    ///   margin; 400 is the twin of `max_cif_hypotheses`'s notes), and ACES 30 and freiburg-079 2205
    ///   from right to not_found. On the 1423, 3 abstentions turned wrong (freiburg-079 400 and
    ///   1306, both twins at the margin) and one wrong answer (1308) became an abstention. Over
    ///   every sample together the probes answer more right and about as many wrong; a band of 0.3
    ///   after 4 iterations (85.7 / 1.4 on every 5th) gives 0.92x instead of 0.85x.
    /// - on the 1423: after 4 (3) poses, 4 (3) iterations and a band of 0.3 (0.25), `auto` 84.9 /
    ///   1.5 (85.0 / 1.4); after the first pose, 2 (1) iterations and 0.2, 85.1 / 1.7 (85.2 / 1.8);
    ///   2 iterations and 0.15, 85.2 / 1.7.
    /// - refining fewer poses instead (4 by support and 1 promoted, no probes): the fast path's
    ///   median about 0.75x, but `auto` 85.7 / 1.9 on the 1423 (the Infinite Corridor 70.2 / 5.7
    ///   against 69.5 / 0.7: repeated corridor sections 9 and 37 m apart, answered by the fast path
    ///   alone with no runner-up); the 5 best by the coarse share alone, 85.7 / 2.0.
    /// - 2026-12-24, later (the same 295 interleaved, pooled medians against these defaults): probes
    ///   of 1 iteration with bands of 0.2, 0.25 and 0.3, 0.96x, 0.98x and 0.98x; only the first pose
    ///   in full, 0.965x; both, with a band of 0.25, 0.93x. That last on the 1423: `auto` 85.2 / 1.5
    ///   and `cif` 77.7 / 3.9 as with the defaults, but 5 outcomes of `auto` moved: the Intel case's
    ///   query 194 from right to wrong (the truth, second by support, stopped as a probe after one
    ///   iteration, so a 180-degree twin was answered alone), freiburg-079 1356 from ambiguous to
    ///   wrong, 400 and 1306 from wrong to abstentions, the corridor's 886 from ambiguous to right.
    ///   Not taken: a new wrong answer on the Intel case, whose wrong-rate bar is the tightest.
    pub full_refinements: usize,
    /// See `full_refinements`. Default 2.
    pub probe_iterations: usize,
    /// See `full_refinements`. Default 0.2.
    pub probe_below_best: f64,
    /// Scans with fewer valid beams are `not_found` at once.
    pub min_valid_beams: usize,
    /// The fallback's initial bound is the fast path's best pose (by the strict score) scored by
    /// branch and bound, times this (0 disables the seed). At 1 the fallback looks only for poses at
    /// least as good, in its own score, as the fast path's best; the runner-ups it then no longer
    /// finds are the fast path's.
    pub bnb_bound_factor: f64,
    /// When set, a near-tie (margin below `verify.min_margin`) is still `localized` when its margin
    /// reaches this and both paths reached the best pose but not the runner-up. Default `None` (off).
    pub agreed_min_margin: Option<f64>,
    /// When set, a `localized` answer's pose is polished: a hill climb of the verifier's strict hit
    /// fraction in steps of 0.05 m and 0.5 degrees (then halved once) from the refined pose, taken
    /// when the verifier's strict score rises by at least this (the decision is not retaken). ICP's
    /// optimum can sit away from the verifier's (clutter pulls it): on case intel query 66 ICP
    /// started at the truth converges 3.2 degrees off, where the verifier scores 0.656 against
    /// 0.772 at the truth. The climb counts strict hits only: with the unknown-cell hits in it
    /// (`verify.unknown_hit_distance_m` 0.25, 2026-12-18) query 66 stayed 3.2 degrees off, a wrong
    /// answer. Default 0.05. Measured 2026-12-15 (`auto`): on the report's queries one wrong answer
    /// became right (that query) and none moved the other way, and the median / p95 error of the
    /// right ones went from 0.047 m / 0.44 deg and 0.135 m / 1.35 deg to 0.048 / 0.41 and 0.126 /
    /// 1.23; on every 5th (566) and every 7th (203) query one wrong answer each became right (a
    /// corridor query) and nothing else moved; no measurable time. `None` turns it off.
    ///
    /// Climbing on the full score the 4 best distinct candidates of an answer that is not
    /// `localized`, then deciding again (2026-12-15, the whole cases), took ACES from 76.9 / 1.9 % to
    /// 79.8 / 3.8 % and Intel from 95.9 / 0.7 to 96.6 / 0.7: a climb raises every score by
    /// 0.03-0.15, and it lifted ACES query 204's wrong best (the truth never proposed) from 0.41 to
    /// 0.56, level with query 91's right one at 0.57. Not adopted. Those climbs moved the poses by
    /// at most 0.2 m and 1.5 degrees: the full score is jagged at that scale (which beams graze a
    /// wall cell), so on ACES the 0.08 margin sits at the score's own noise: moves of 2.5 cm or
    /// 0.25 degrees change a right answer's score by a standard deviation of 0.019 on the Intel
    /// case and 0.025 on ACES. Deciding on the mean score over the pose and its six such
    /// neighbours (or at 5 cm / 0.5 degrees) changed 3 (4) outcomes of the whole cases: one right
    /// answer more, two (three) fewer, no wrong one. The noise is not what loses ACES.
    ///
    /// Climbing the runner-up of a `localized` answer the same way and withdrawing the answer when
    /// the climbed runner-up comes within the margin of the polished best (2026-12-18, a check that
    /// can only abstain; with the promoted hypotheses): the report's queries `auto` 85.1 / 0.5 %
    /// against 86.0 / 0.9 (4 right answers withdrawn and 2 wrong ones, ACES queries 44 and 143),
    /// every 5th query 85.2 / 1.2 against 86.4 / 1.2 (7 right answers withdrawn, no wrong one).
    pub polish_min_gain: Option<f64>,
    /// A best pose that puts fewer than this share of the scan's keypoints within
    /// `keypoint_agreement_radius_m` of a map keypoint is not `localized` (`not_found`, its pose
    /// kept as `best_candidate`), for scans with at least `keypoint_agreement_min_keypoints`. The
    /// map keypoints come from virtual scans through the same detector, so the right pose puts the
    /// scan's corners on the map's; a wrong place that explains the walls leaves them off. 0 turns
    /// the check off. Default 0.5.
    ///
    /// Measured 2026-12-18 on `auto`'s `localized` answers to the whole cases' localizable queries,
    /// with the heading prior: of 368 right answers 365 put at least 60 % of their keypoints on map
    /// keypoints, 2 between 50 and 60 %, 1 at 47 % (Intel 236, 15 keypoints); of the 5 wrong
    /// ones, the two with more than 4 keypoints at 36 % (Intel 387, 11 keypoints, a place 15 m off
    /// scoring 0.63) and 43 % (ACES 44, 7 keypoints, the 180-degree twin 39 m away), the three
    /// with 2-4 keypoints at 100 %.
    pub min_keypoint_agreement: f64,
    /// See `min_keypoint_agreement` [m]. Default 0.3 (map keypoints are merged within 0.2 m).
    pub keypoint_agreement_radius_m: f64,
    /// See `min_keypoint_agreement`: fewer keypoints are too few to count. Default 5.
    pub keypoint_agreement_min_keypoints: usize,
}

impl Default for LayeringConfig {
    fn default() -> Self {
        Self {
            abandon_after_iterations: 8,
            abandon_below_best: 0.5,
            full_refinements: 2,
            probe_iterations: 2,
            probe_below_best: 0.2,
            max_cif_hypotheses: 10,
            promoted_cif_hypotheses: 2,
            prerank_hit_distance_m: 0.3,
            max_bnb_candidates: 8,
            fallback_heading_prior: true,
            // Of the fast path's own answers in two runs of the report's queries (421 + every 7th,
            // 203), those from scans with 2-3 keypoints were 2 right and 2 wrong (180-degree flips);
            // with 4 or more, 184 right and 1 wrong: the first tier.
            //
            // The other two (2026-12-13): offline, the fast path's `localized` answers on queries
            // where `auto` fell back, on the report's queries (421), every 7th (203) and every 5th
            // (566). With >= 8 keypoints at score 0.7 / margin 0.2: the same outcome for every
            // query of all three (confirmed by running `auto`), the fallback running for 59 / 53 / 54 %
            // of them instead of 72 / 67 / 68 %; at 6 keypoints +2 wrong, at score 0.6 +1 wrong. Adding
            // >= 10 keypoints at score 0.5: +1 right, 0 / +1 right, none wrong, the fallback at 46 /
            // 41 / 42 %; at 8 keypoints and 0.5, +3 wrong; at 10 and 0.4, +1 wrong (every 7th).
            accept_tiers: vec![
                AcceptTier {
                    min_keypoints: 4,
                    min_score: 0.8,
                    min_margin: 0.25,
                },
                AcceptTier {
                    min_keypoints: 8,
                    min_score: 0.7,
                    min_margin: 0.2,
                },
                AcceptTier {
                    min_keypoints: 10,
                    min_score: 0.5,
                    min_margin: 0.2,
                },
            ],
            min_valid_beams: 20,
            // 1.0 against 0.75, `auto`, two workers: the report's 421 queries 84.8 % right / 1.4 % wrong
            // against 81.9 / 1.7 at 0.62x the median time; every 7th query (203) 86.7 / 2.5 against
            // 83.7 / 3.0 at 0.68x; every 5th (566) 84.5 / 1.9 for both at 0.67x (0.9 lay between).
            // The bnb runner-ups it no longer returns had made right answers ambiguous more often than
            // they had stopped wrong ones. On the whole ACES case (2026-12-15): 0.95 gave
            // 76.0 / 2.9 % and 0 (no seed) 74.0 / 1.9, against 76.9 / 1.9. Seeding with the
            // search's own score of the lattice pose nearest the fast path's best (not of its
            // continuous pose): one right answer lost there.
            bnb_bound_factor: 1.0,
            // At 0.02, when it came in: every 5th localizable query of the five corrected logs and the
            // two cases 79.9 -> 81.3 % correct, 1.2 -> 1.6 % wrong; every 7th without those 78.3 ->
            // 80.4 %, 1.5 -> 1.8 %. Re-measured 2026-12-17 (`auto`), after the tiers, the seeded bound
            // and the polish: +4 right / +1 wrong on every 5th (567), +1 / +1 on every 7th (203),
            // +1 / +2 on the report's 422, 0 / +1 on the whole cases. Turned off 2026-12-18 with the
            // verifier's unknown-cell hits (`verify.unknown_hit_distance_m` 0.2), which resolve many
            // of the near-ties it was for: with them the rule gave +4 / 0 on every 5th, +1 / +1 on
            // every 7th, +3 / +4 on the report's queries and +2 / +2 on the whole cases (two ACES
            // 180-degree twins let through).
            agreed_min_margin: None,
            polish_min_gain: Some(0.05),
            min_keypoint_agreement: 0.5,
            keypoint_agreement_radius_m: 0.3,
            keypoint_agreement_min_keypoints: 5,
        }
    }
}

impl LayeringConfig {
    /// Checks the fields that have a range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let d = self.prerank_hit_distance_m;
        if !(d.is_finite() && d > 0.0) {
            return Err(ConfigError {
                field: "prerank_hit_distance_m",
                message: format!("must be a positive number of metres, got {d}"),
            });
        }
        let band = self.abandon_below_best;
        if !(band.is_finite() && band >= 0.0) {
            return Err(ConfigError {
                field: "abandon_below_best",
                message: format!("must be 0 or more, got {band}"),
            });
        }
        let band = self.probe_below_best;
        if !(band.is_finite() && band >= 0.0) {
            return Err(ConfigError {
                field: "probe_below_best",
                message: format!("must be 0 or more, got {band}"),
            });
        }
        let share = self.min_keypoint_agreement;
        if !(share.is_finite() && (0.0..=1.0).contains(&share)) {
            return Err(ConfigError {
                field: "min_keypoint_agreement",
                message: format!("must lie in [0, 1], got {share}"),
            });
        }
        let r = self.keypoint_agreement_radius_m;
        if !(r.is_finite() && r > 0.0) {
            return Err(ConfigError {
                field: "keypoint_agreement_radius_m",
                message: format!("must be a positive number of metres, got {r}"),
            });
        }
        if let Some(gain) = self.polish_min_gain {
            if !(gain.is_finite() && gain >= 0.0) {
                return Err(ConfigError {
                    field: "polish_min_gain",
                    message: format!("must be a finite number >= 0, got {gain}"),
                });
            }
        }
        Ok(())
    }
}

/// When the fast path's best answers alone in `auto`: the scan has at least `min_keypoints` keypoints
/// and the best verified pose scores at least `min_score` and beats the runner-up by `min_margin`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AcceptTier {
    /// Scan keypoints with descriptors: a pose from one keypoint pair or triangle has no other
    /// keypoints to contradict it.
    pub min_keypoints: usize,
    /// Verification score of the best.
    pub min_score: f64,
    /// Its margin over the best distinct runner-up.
    pub min_margin: f64,
}

/// Every stage's settings, readable from TOML/JSON with serde; each field documents its default.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizerConfig {
    /// Stage 1: resampling.
    pub resample: ResampleConfig,
    /// Stage 2: keypoints.
    pub keypoints: KeypointConfig,
    /// Stage 3: CIF descriptors.
    pub cif: CifConfig,
    /// Stage 4: map keypoints, triangle and pair matching.
    pub triangles: TriangleConfig,
    /// Stage 4: the headings the scan's wall directions allow its matches.
    pub heading_prior: HeadingPriorConfig,
    /// Stage 5: weighted ICP.
    pub icp: IcpConfig,
    /// Verification and the decision.
    pub verify: VerifyConfig,
    /// The branch-and-bound fallback.
    pub bnb: BnbConfig,
    /// How the two paths are layered.
    pub layering: LayeringConfig,
}

/// Which path(s) to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The fast path, then the fallback when the fast path is not confident.
    Auto,
    /// The CIF fast path alone.
    Cif,
    /// Branch and bound alone.
    Bnb,
}

impl Method {
    /// The command-line spelling (`auto`, `cif`, `bnb`).
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Auto => "auto",
            Method::Cif => "cif",
            Method::Bnb => "bnb",
        }
    }
}

/// Which path produced a candidate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PathName {
    /// The CIF fast path.
    Cif,
    /// The branch-and-bound fallback.
    Bnb,
}

impl PathName {
    /// The EVAL.md diagnostic spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            PathName::Cif => "cif",
            PathName::Bnb => "bnb",
        }
    }
}

/// How long map indexing took and what it holds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IndexStats {
    /// Distance field and verification [ms].
    pub verify_ms: f64,
    /// Map keypoints from virtual scans, triangle and pair indices [ms].
    pub features_ms: f64,
    /// k-d trees and normals for ICP [ms].
    pub icp_ms: f64,
    /// Max-pooled grids of branch and bound [ms].
    pub bnb_ms: f64,
    /// Virtual viewpoints the map keypoints were observed from.
    pub map_viewpoints: usize,
    /// Their lattice spacing [m] (wider than configured when the viewpoint budget capped it).
    pub viewpoint_spacing_m: f64,
    /// Map keypoints after merging.
    pub map_keypoints: usize,
    /// Triangles indexed.
    pub map_triangles: usize,
    /// Keypoint pairs indexed.
    pub map_pairs: usize,
    /// Their records: a pair whose order is ambiguous within the direction tolerance is stored in
    /// both orders, so that a scan pair is looked up once.
    pub map_pair_records: usize,
    /// Occupied points indexed for ICP.
    pub map_points: usize,
}

/// The map side, built once per map and never mutated (Cartographer builds its matcher's grids once).
pub struct MapIndex {
    resampler: Resampler,
    detector: KeypointDetector,
    extractor: CifExtractor,
    features: MapFeatures,
    walls: WallDirections,
    icp: IcpMap,
    verifier: Verifier,
    bnb: BnbMatcher,
    layering: LayeringConfig,
    stats: IndexStats,
}

impl std::fmt::Debug for MapIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MapIndex")
            .field("stats", &self.stats)
            .finish()
    }
}

/// The runner-up: the best verified candidate distinct from the answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunnerUp {
    /// Its pose.
    pub map_from_laser: Pose2,
    /// Its verification score.
    pub score: f64,
    /// The path that proposed it.
    pub method: PathName,
}

/// Counts and timings of one localization.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct LocalizeStats {
    /// Valid beams of the scan.
    pub valid_beams: usize,
    /// Scan keypoints with descriptors.
    pub keypoints: usize,
    /// Fast-path hypotheses proposed.
    pub cif_hypotheses: usize,
    /// Branch-and-bound candidates returned.
    pub bnb_candidates: usize,
    /// Candidates refined by ICP and scored: each gets its score's bound, the best and its
    /// runner-up the full verification.
    pub verified: usize,
    /// Whether the fallback ran.
    pub fallback_ran: bool,
    /// Share of the headings the heading prior allowed the fast path's matches (0 when the fast
    /// path did not run).
    pub headings_allowed: f64,
    /// Triangle and pair matches the heading prior dropped.
    pub turned_away: usize,
    /// Pair matches `TriangleConfig::max_pair_matches` left out.
    pub pair_matches_left_out: usize,
    /// Share of the fallback's heading steps it searched (0 when it did not run); under 1 when
    /// `LayeringConfig::fallback_heading_prior` left out the headings the prior rules out.
    pub fallback_headings: f64,
    /// Whether the fallback, after the allowed headings, searched the ones the prior rules out
    /// too (for every answer but one `ambiguous` at the allowed headings).
    pub fallback_completed: bool,
    /// Share of the scan's keypoints within `keypoint_agreement_radius_m` of a map keypoint at the
    /// best pose; `None` when the check did not apply (too few keypoints, no best pose, off).
    pub keypoint_agreement: Option<f64>,
    /// Resampling, keypoints and descriptors [ms].
    pub features_ms: f64,
    /// Hypothesis generation, and the coarse fit that picks the promoted ones [ms].
    pub hypotheses_ms: f64,
    /// ICP and verification of all candidates [ms].
    pub refine_ms: f64,
    /// Branch and bound [ms].
    pub bnb_ms: f64,
    /// Everything, from the scan to the answer (the pose polish included) [ms].
    pub total_ms: f64,
}

/// The answer for one scan, describing itself (small_gicp's RegistrationResult).
#[derive(Debug, Clone, PartialEq)]
pub struct Localization {
    /// localized, ambiguous or not_found.
    pub status: Status,
    /// The best pose (`None` when not_found).
    pub map_from_laser: Option<Pose2>,
    /// Its verification score in [0, 1] (0 without a pose).
    pub score: f64,
    /// The best verified candidate even when it is not good enough to answer (diagnostics).
    pub best_candidate: Option<Pose2>,
    /// The path that produced the best pose.
    pub method: Option<PathName>,
    /// The best distinct alternative.
    pub runner_up: Option<RunnerUp>,
    /// Best score minus runner-up score (the best's score when there is no runner-up).
    pub margin: Option<f64>,
    /// Share of endpoints near walls at the best pose.
    pub hit_fraction: Option<f64>,
    /// Share of beams through walls at the best pose.
    pub through_wall_fraction: Option<f64>,
    /// Whether both paths (CIF and branch and bound) reached the best pose.
    pub paths_agree: bool,
    /// ICP covariance of (x, y, theta) at the best pose.
    pub covariance: Option<Matrix3<f64>>,
    /// Counts and timings.
    pub stats: LocalizeStats,
}

/// What the paths take from one scan (see [`MapIndex::scan_inputs`]).
struct ScanInputs {
    points: Vec<Point2<f64>>,
    descriptors: Vec<Descriptor>,
    features: Vec<Feature>,
    headings: HeadingMask,
}

#[derive(Debug, Clone)]
struct Candidate {
    map_from_laser: Pose2,
    /// The verifier's score once `settled`; before, only `score.score` and `score.strict_score`
    /// are set, to upper bounds of them ([`Verifier::score_bounds`], then
    /// [`Verifier::score_of`] as `progress` traces).
    score: PoseScore,
    settled: bool,
    /// The full score under way (`None` until begun).
    progress: Option<ScoreProgress>,
    method: PathName,
    /// ICP's refinement, whose statistics (the covariance) are computed for the answer only.
    alignment: Option<Alignment>,
}

impl MapIndex {
    /// Builds everything a query needs from the map, once.
    ///
    /// Its large arrays go on huge pages where the binary's allocator can
    /// ([`crate::huge_pages`]).
    pub fn build(grid: &OccupancyGrid, config: &LocalizerConfig) -> Result<Self, ConfigError> {
        crate::huge_pages::with_huge_pages(|| Self::build_on(grid, config))
    }

    fn build_on(grid: &OccupancyGrid, config: &LocalizerConfig) -> Result<Self, ConfigError> {
        config.layering.validate()?;
        let resampler = Resampler::new(config.resample)?;
        let detector = KeypointDetector::new(config.keypoints)?;
        let extractor = CifExtractor::new(config.cif)?;
        let t = Instant::now();
        let verifier = Verifier::new(grid, config.verify.clone())?
            .with_coarse_distance(config.layering.prerank_hit_distance_m);
        let verify_ms = elapsed_ms(t);
        // The verifier's distance field serves the virtual scans and the fallback's grids too:
        // computed once instead of three times (on freiburg-campus, 28 million cells, it is
        // about 2.5 s of a one-thread build each time on a znver1 host).
        let field = verifier.distances();
        let t = Instant::now();
        let features = MapFeatures::build_with_field(
            grid,
            field,
            &resampler,
            &detector,
            &extractor,
            &config.triangles,
            t,
        )?;
        let features_ms = elapsed_ms(t);
        let t = Instant::now();
        let map_features: Vec<Feature> = features
            .keypoints()
            .iter()
            .map(|k| Feature {
                position: k.position_m,
                descriptor: k.histograms.to_vec(),
            })
            .collect();
        let points = grid.occupied_points();
        let map_points = points.len();
        let icp = IcpMap::new(points, map_features, config.icp.clone())?;
        let walls = WallDirections::from_normals(icp.normals(), config.heading_prior.clone())?;
        let icp_ms = elapsed_ms(t);
        let t = Instant::now();
        let bnb = BnbMatcher::with_field(grid, field, &config.bnb)?;
        let bnb_ms = elapsed_ms(t);
        let stats = IndexStats {
            verify_ms,
            features_ms,
            icp_ms,
            bnb_ms,
            map_viewpoints: features.stats().viewpoints,
            viewpoint_spacing_m: features.stats().viewpoint_spacing_m,
            map_keypoints: features.keypoints().len(),
            map_triangles: features.stats().triangles,
            map_pairs: features.stats().pairs,
            map_pair_records: features.stats().pair_records,
            map_points,
        };
        Ok(Self {
            resampler,
            detector,
            extractor,
            features,
            walls,
            icp,
            verifier,
            bnb,
            layering: config.layering.clone(),
            stats,
        })
    }

    /// The same index answering with other layering settings (a query-time switch that needs no
    /// rebuild; consumes `self`, so a built index never changes behind a user's back).
    pub fn with_layering(mut self, layering: LayeringConfig) -> Result<Self, ConfigError> {
        layering.validate()?;
        self.verifier = self
            .verifier
            .with_coarse_distance(layering.prerank_hit_distance_m);
        self.layering = layering;
        Ok(self)
    }

    /// What the index holds and how long it took.
    pub fn stats(&self) -> &IndexStats {
        &self.stats
    }

    /// Localizes one scan with no initial guess.
    pub fn localize(&self, scan: &Scan, method: Method) -> Localization {
        let started = Instant::now();
        let scan = &scan.with_canonical_angles();
        let mut stats = LocalizeStats {
            valid_beams: scan.valid_count(),
            ..LocalizeStats::default()
        };
        if stats.valid_beams < self.layering.min_valid_beams {
            return self.answer(scan, &[], &[], &[], stats, started);
        }
        let t = Instant::now();
        let ScanInputs {
            points,
            descriptors,
            features: scan_features,
            headings,
        } = self.scan_inputs(scan, method != Method::Bnb);
        let mut candidates = Vec::new();
        if method != Method::Bnb {
            stats.keypoints = descriptors.len();
            stats.features_ms = elapsed_ms(t);
            let t = Instant::now();
            let (hypotheses, found) = self.features.hypotheses_within(&descriptors, &headings);
            stats.headings_allowed = headings.share();
            stats.turned_away = found.turned_away;
            stats.pair_matches_left_out = found.pair_matches_left_out;
            stats.cif_hypotheses = hypotheses.len();
            let poses = self.refinement_order(scan, &hypotheses);
            stats.hypotheses_ms = elapsed_ms(t);
            let t = Instant::now();
            self.refine_and_verify(
                scan,
                &points,
                &scan_features,
                poses.into_iter(),
                PathName::Cif,
                &mut candidates,
            );
            stats.refine_ms += elapsed_ms(t);
            self.settle(scan, &mut candidates);
            // The fast path answers alone when it is confident and the best's keypoints agree.
            let confident = || {
                self.confident_best(&candidates, stats.keypoints)
                    .is_some_and(|i| {
                        self.keypoints_agree(&scan_features, &candidates[i].map_from_laser)
                    })
            };
            if method == Method::Cif || confident() {
                stats.verified = candidates.len();
                return self.answer(scan, &points, &scan_features, &candidates, stats, started);
            }
        } else {
            stats.features_ms = elapsed_ms(t);
        }
        stats.fallback_ran = true;
        let t = Instant::now();
        // Seed the bound with the fast path's best, in the search's own score (times
        // `bnb_bound_factor`): the search prunes from the start and returns only poses that compete
        // with the fast path's best; the fast path's own candidates stay in the decision.
        let bound = candidates
            .iter()
            .map(|c| c.score.strict_score)
            .zip(&candidates)
            .max_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, best)| {
                let points = self.bnb.scan_points(scan);
                self.bnb.score_pose(&points, &best.map_from_laser) * self.layering.bnb_bound_factor
            });
        let refine_bnb = |result: &BnbResult, out: &mut Vec<Candidate>| {
            let poses = result
                .candidates
                .iter()
                .take(self.layering.max_bnb_candidates)
                .map(|c| c.map_from_laser);
            self.refine_and_verify(scan, &points, &scan_features, poses, PathName::Bnb, out);
            self.settle(scan, out);
        };
        // The search's result and, when the fallback stops at the prior's headings, the
        // candidates already refined and settled there.
        let mut trial_ms = 0.0;
        let (result, settled) = if self.layering.fallback_heading_prior {
            // The headings the prior allows first, decided on their own in a copy.
            let split = self.bnb.search_split(scan, bound, &headings);
            let refining = Instant::now();
            let mut trial = candidates.clone();
            refine_bnb(split.within(), &mut trial);
            trial_ms = elapsed_ms(refining);
            if split.is_complete() || self.decide(&trial).status == Status::Ambiguous {
                // An abstention stays one: the headings left out could only add runner-ups, or
                // a better best at a heading the prior rules out. (With none left out, the
                // search was the full one.)
                (split.into_within(), Some(trial))
            } else {
                // A pose to answer with, or none at all: the search completed to every heading,
                // so that the answer is the full search's (its runner-ups at the headings the
                // prior rules out included).
                stats.fallback_completed = true;
                (self.bnb.search_rest(split), None)
            }
        } else {
            (self.bnb.search(scan, bound), None)
        };
        stats.bnb_ms = elapsed_ms(t) - trial_ms;
        stats.refine_ms += trial_ms;
        stats.fallback_headings = share_searched(&result);
        stats.bnb_candidates = result.candidates.len();
        match settled {
            Some(trial) => candidates = trial,
            None => {
                let t = Instant::now();
                refine_bnb(&result, &mut candidates);
                stats.refine_ms += elapsed_ms(t);
            }
        }
        stats.verified = candidates.len();
        self.answer(scan, &points, &scan_features, &candidates, stats, started)
    }

    /// The poses of `hypotheses` (support order) the fast path refines: the first
    /// `max_cif_hypotheses`, then the `promoted_cif_hypotheses` of the others whose unrefined pose
    /// explains the most endpoints ([`Verifier::coarse_hit_fraction`] at `prerank_hit_distance_m`).
    fn refinement_order(&self, scan: &Scan, hypotheses: &[Hypothesis]) -> Vec<Pose2> {
        let l = &self.layering;
        let by_support = l.max_cif_hypotheses.min(hypotheses.len());
        let mut poses: Vec<Pose2> = hypotheses[..by_support]
            .iter()
            .map(|h| h.map_from_laser)
            .collect();
        let promote = l.promoted_cif_hypotheses;
        if promote > 0 && hypotheses.len() > by_support {
            let endpoints: Vec<Point2<f64>> =
                scan.endpoints().into_iter().map(|(_, p)| p).collect();
            // The best `promote` so far by their endpoint counts, best first. Equal counts keep the
            // support order, so a later hypothesis gets in only by counting more than the last one
            // kept, and is given up as soon as it cannot.
            let mut promoted: Vec<(usize, Pose2)> = Vec::with_capacity(promote + 1);
            for h in &hypotheses[by_support..] {
                let to_beat = (promoted.len() == promote).then(|| promoted[promote - 1].0);
                let Some(hits) = self.verifier.coarse_hits(
                    &endpoints,
                    &h.map_from_laser,
                    l.prerank_hit_distance_m,
                    to_beat,
                ) else {
                    continue;
                };
                let at = promoted.partition_point(|&(kept, _)| kept >= hits);
                promoted.insert(at, (hits, h.map_from_laser));
                promoted.truncate(promote);
            }
            poses.extend(promoted.iter().map(|&(_, pose)| pose));
        }
        poses
    }

    fn refine_and_verify(
        &self,
        scan: &Scan,
        points: &[Point2<f64>],
        scan_features: &[Feature],
        poses: impl Iterator<Item = Pose2>,
        method: PathName,
        out: &mut Vec<Candidate>,
    ) {
        let l = &self.layering;
        // The best score bound so far, the fast path's candidates included when the fallback's
        // are refined.
        let mut best_bound = out
            .iter()
            .map(|c| c.score.score)
            .fold(f64::NEG_INFINITY, f64::max);
        for (position, pose) in poses.enumerate() {
            let probe = method == PathName::Cif && position >= l.full_refinements;
            // The band a refinement is held to after this many iterations, if any.
            let band = |iterations: usize| {
                if probe && iterations == l.probe_iterations {
                    Some(l.probe_below_best)
                } else {
                    (iterations == l.abandon_after_iterations).then_some(l.abandon_below_best)
                }
            };
            let keep_going = |iterations: usize, pose: &Pose2| {
                band(iterations).is_none_or(|band| {
                    self.verifier.score_bounds(scan, pose).0 >= best_bound - band
                })
            };
            let Some(refined) = self
                .icp
                .align_while(points, scan_features, &pose, keep_going)
            else {
                continue;
            };
            let progress = self.verifier.start_score(scan, &refined.map_from_laser);
            let bounds = self.verifier.score_of(&progress);
            best_bound = best_bound.max(bounds.score);
            out.push(Candidate {
                map_from_laser: refined.map_from_laser,
                score: bounds,
                settled: false,
                progress: Some(progress),
                method,
                alignment: Some(refined),
            });
        }
    }

    /// What the paths take from a scan (canonical angles): ICP's points and, when `describe`, the
    /// keypoint descriptors and ICP's keypoint features.
    fn scan_inputs(&self, scan: &Scan, describe: bool) -> ScanInputs {
        let polylines = self.resampler.resample(scan);
        // ICP aligns the uniformly resampled points: even density, no clutter shorter than a polyline.
        let mut points = self
            .icp
            .scan_points(polylines.iter().flat_map(|p| p.points_m.iter().copied()));
        if points.len() < 10 {
            points = scan.endpoints().into_iter().map(|(_, p)| p).collect();
        }
        if !describe {
            return ScanInputs {
                points,
                descriptors: Vec::new(),
                features: Vec::new(),
                headings: HeadingMask::all(),
            };
        }
        let headings = self.walls.mask(&polylines);
        let keypoints = self.detector.detect(&polylines);
        let descriptors = self.extractor.describe(&polylines, &keypoints);
        let features = descriptors
            .iter()
            .map(|d| Feature {
                position: d.keypoint.position_m,
                descriptor: d.histograms.to_vec(),
            })
            .collect();
        ScanInputs {
            points,
            descriptors,
            features,
            headings,
        }
    }

    /// The polished candidate (see `LayeringConfig::polish_min_gain`), `None` when the climb does not
    /// gain `min_gain` in the verifier's score. Its covariance stays ICP's at the refined pose, a few
    /// centimetres or tenths of a degree away.
    fn polish(&self, scan: &Scan, best: &Candidate, min_gain: f64) -> Option<Candidate> {
        // The climb is on the strict bound of `Verifier::score_bounds` (see
        // `LayeringConfig::polish_min_gain`), counted in strict hits: over one scan's valid beams
        // the bounds compare as their counts do.
        let hits_reaching =
            |p: &Pose2, min_hits: usize| self.verifier.strict_hits_reaching(scan, p, min_hits);
        let mut pose = best.map_from_laser;
        // Every count reaches 0.
        let mut hits = hits_reaching(&pose, 0).unwrap_or(0);
        for (step_m, step_rad) in [(0.05, 0.5f64.to_radians()), (0.025, 0.25f64.to_radians())] {
            // The move that led here: its opposite leads back to a pose the climb left for a higher
            // bound, so it is not evaluated again.
            let mut came_by: Option<usize> = None;
            for _ in 0..20 {
                let (x, y, t) = (pose.translation.x, pose.translation.y, heading(&pose));
                // The move to the neighbour with the most hits, more than here (the last of equals,
                // as `Iterator::max_by` chose when each was counted in full). A neighbour's count
                // stops once it cannot reach the best so far: the same climb, the fast path
                // 0.986-0.987x (per-query ratio medians in one process, on against off, two runs,
                // 2026-12-24).
                let mut next: Option<(Pose2, usize, usize)> = None;
                for (k, (dx, dy, dt)) in [
                    (step_m, 0.0, 0.0),
                    (-step_m, 0.0, 0.0),
                    (0.0, step_m, 0.0),
                    (0.0, -step_m, 0.0),
                    (0.0, 0.0, step_rad),
                    (0.0, 0.0, -step_rad),
                ]
                .into_iter()
                .enumerate()
                {
                    if came_by.is_some_and(|by| k == by ^ 1) {
                        continue;
                    }
                    let p = pose2(x + dx, y + dy, t + dt);
                    let min_hits = next.map_or(hits + 1, |(_, best, _)| best.max(hits + 1));
                    if let Some(h) = hits_reaching(&p, min_hits) {
                        next = Some((p, h, k));
                    }
                }
                let Some((p, h, by)) = next else {
                    break;
                };
                (pose, hits, came_by) = (p, h, Some(by));
            }
        }
        // A climb whose bound ends under the gain is given up without tracing, and the tracing
        // stops as soon as the bound falls under it. With the opposite moves skipped: the same
        // answers, the fast path 0.993-0.995x (per-query ratio medians in one process, on against
        // off, 2026-12-24).
        let score =
            self.verifier
                .score_reaching(scan, &pose, best.score.strict_score + min_gain)?;
        Some(Candidate {
            map_from_laser: pose,
            score,
            ..best.clone()
        })
    }

    /// Verifies lazily: the full score (whose sphere tracing through free space is most of
    /// verification's time) only for candidates that become the best or its runner-up, traced a
    /// share of the beams at a time ([`Verifier::trace_next`]) so that one whose bound falls below
    /// the others' is left part-traced. The others keep an upper bound that no exact score
    /// exceeds, so the decision, the margin and every score reported are those over exact scores
    /// (ties included: the bound never falls below its score). Tracing in four phases instead of
    /// whole scores (2026-12-18): the same answers, the time after refinement 0.75-0.8x on the
    /// cases' queries.
    fn settle(&self, scan: &Scan, candidates: &mut [Candidate]) {
        loop {
            let (decision, strict) = (self.decide(candidates), self.decide_strictly(candidates));
            let Some(i) = [
                decision.best,
                decision.runner_up,
                strict.best,
                strict.runner_up,
            ]
            .into_iter()
            .flatten()
            .find(|&i| !candidates[i].settled) else {
                return;
            };
            // One phase of the tracing at a time: the bound falls as it goes, and the decision
            // may turn to another candidate before this one is complete.
            let candidate = &mut candidates[i];
            let pose = candidate.map_from_laser;
            let progress = candidate
                .progress
                .get_or_insert_with(|| self.verifier.start_score(scan, &pose));
            self.verifier.trace_next(scan, &pose, progress);
            candidate.score = self.verifier.score_of(progress);
            candidate.settled = progress.is_complete();
        }
    }

    /// The decision over verified candidates (indices into `candidates`): the verifier's, except
    /// that, when `layering.agreed_min_margin` is set (it is off by default), a near-tie is
    /// `localized` when the two paths agree on the best pose and not on the runner-up. Two
    /// independent searches (keypoint matching and exhaustive correlation) converging after ICP are
    /// evidence the scores alone lack. In the near-ties (margin < 0.08) of every 5th query of the
    /// shared buildings where one of best and runner-up was right, only the right one was agreed 16
    /// times and only the wrong one 3 times (every 7th query: 11 and 1).
    fn decide(&self, candidates: &[Candidate]) -> Decision {
        self.decide_on(candidates, |c| c.score)
    }

    /// [`decide`](Self::decide) on the strict scores ([`PoseScore::strict_score`]).
    fn decide_strictly(&self, candidates: &[Candidate]) -> Decision {
        self.decide_on(candidates, |c| c.score.strict())
    }

    fn decide_on(
        &self,
        candidates: &[Candidate],
        score: impl Fn(&Candidate) -> PoseScore,
    ) -> Decision {
        let mut decision = self.verifier.decide_by(candidates.len(), |i| {
            (candidates[i].map_from_laser, score(&candidates[i]))
        });
        if let (Status::Ambiguous, Some(best), Some(runner)) =
            (decision.status, decision.best, decision.runner_up)
        {
            let margin = score(&candidates[best]).score - score(&candidates[runner]).score;
            if self
                .layering
                .agreed_min_margin
                .is_some_and(|min_margin| margin >= min_margin)
                && self.paths_agree(candidates, best)
                && !self.paths_agree(candidates, runner)
            {
                decision.status = Status::Localized;
            }
        }
        decision
    }

    /// Whether candidates of both paths reached candidate `i`'s pose (are not distinct from it).
    fn paths_agree(&self, candidates: &[Candidate], i: usize) -> bool {
        let reached_by = |method| {
            candidates.iter().any(|c| {
                c.method == method
                    && !self
                        .verifier
                        .distinct(&c.map_from_laser, &candidates[i].map_from_laser)
            })
        };
        reached_by(PathName::Cif) && reached_by(PathName::Bnb)
    }

    /// [`confident_best`](Self::confident_best) as a yes or no.
    #[cfg(test)]
    fn confident(&self, candidates: &[Candidate], scan_keypoints: usize) -> bool {
        self.confident_best(candidates, scan_keypoints).is_some()
    }

    /// The fast path's best verified candidate (an index into `candidates`, by the strict
    /// decision) when it is good enough to skip the fallback: `localized` and one of the accept
    /// tiers holds.
    fn confident_best(&self, candidates: &[Candidate], scan_keypoints: usize) -> Option<usize> {
        let tiers = &self.layering.accept_tiers;
        if tiers.iter().all(|t| scan_keypoints < t.min_keypoints) {
            return None;
        }
        let decision = self.decide_strictly(candidates);
        let best = decision.best?;
        let best_score = candidates[best].score.strict_score;
        let runner = decision
            .runner_up
            .map_or(0.0, |i| candidates[i].score.strict_score);
        let margin = best_score - runner;
        let accepted = decision.status == Status::Localized
            && tiers.iter().any(|t| {
                scan_keypoints >= t.min_keypoints
                    && best_score >= t.min_score
                    && margin >= t.min_margin
            });
        accepted.then_some(best)
    }

    /// Whether `map_from_laser` puts enough of the scan's keypoints on map keypoints (see
    /// `LayeringConfig::min_keypoint_agreement`); true for scans with too few keypoints to tell.
    fn keypoints_agree(&self, scan_features: &[Feature], map_from_laser: &Pose2) -> bool {
        self.agreement_suffices(self.keypoint_agreement(scan_features, map_from_laser))
    }

    /// The rule of `LayeringConfig::min_keypoint_agreement` on a measured share (`None`: too few
    /// keypoints to tell, or the check is off).
    fn agreement_suffices(&self, share: Option<f64>) -> bool {
        share.is_none_or(|share| share >= self.layering.min_keypoint_agreement)
    }

    /// The share of the scan's keypoints that `map_from_laser` puts on map keypoints, `None` when
    /// the check is off or the scan has too few keypoints.
    fn keypoint_agreement(&self, scan_features: &[Feature], map_from_laser: &Pose2) -> Option<f64> {
        let l = &self.layering;
        if l.min_keypoint_agreement <= 0.0
            || scan_features.len() < l.keypoint_agreement_min_keypoints.max(1)
        {
            return None;
        }
        let near = scan_features
            .iter()
            .filter(|f| {
                self.icp
                    .nearest_feature_distance(&(map_from_laser * f.position))
                    .is_some_and(|d| d < l.keypoint_agreement_radius_m)
            })
            .count();
        Some(near as f64 / scan_features.len() as f64)
    }

    fn answer(
        &self,
        scan: &Scan,
        points: &[Point2<f64>],
        scan_features: &[Feature],
        candidates: &[Candidate],
        mut stats: LocalizeStats,
        started: Instant,
    ) -> Localization {
        let mut decision = self.decide(candidates);
        stats.keypoint_agreement = decision
            .best
            .and_then(|i| self.keypoint_agreement(scan_features, &candidates[i].map_from_laser));
        if decision.status == Status::Localized
            && !self.agreement_suffices(stats.keypoint_agreement)
        {
            decision.status = Status::NotFound;
        }
        let polished = match (
            decision.status,
            decision.best,
            self.layering.polish_min_gain,
        ) {
            (Status::Localized, Some(i), Some(gain)) => self.polish(scan, &candidates[i], gain),
            _ => None,
        };
        let best = polished.as_ref().or(decision.best.map(|i| &candidates[i]));
        let runner_up = decision.runner_up.map(|i| RunnerUp {
            map_from_laser: candidates[i].map_from_laser,
            score: candidates[i].score.score,
            method: candidates[i].method,
        });
        let with_pose = decision.status != Status::NotFound;
        let covariance = best
            .and_then(|c| c.alignment.as_ref())
            .and_then(|a| self.icp.statistics(points, scan_features, a).covariance);
        // Everything up to here, the pose polish and the covariance included.
        stats.total_ms = elapsed_ms(started);
        Localization {
            status: decision.status,
            map_from_laser: best.filter(|_| with_pose).map(|c| c.map_from_laser),
            score: best.map_or(0.0, |c| c.score.score),
            best_candidate: best.map(|c| c.map_from_laser),
            method: best.map(|c| c.method),
            margin: best.map(|c| c.score.score - runner_up.map_or(0.0, |r| r.score)),
            runner_up,
            hit_fraction: best.map(|c| c.score.hit_fraction),
            through_wall_fraction: best.map(|c| c.score.through_wall_fraction),
            paths_agree: decision
                .best
                .is_some_and(|i| self.paths_agree(candidates, i)),
            covariance,
            stats,
        }
    }
}

/// The share of the search's heading steps it searched.
fn share_searched(result: &BnbResult) -> f64 {
    let stats = &result.stats;
    if stats.headings == 0 {
        return 0.0;
    }
    stats.headings_searched as f64 / stats.headings as f64
}

fn elapsed_ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose2;
    use crate::map::{Cell, FREE, OCCUPIED, UNKNOWN};

    /// An empty 6 x 4 m room: the map side only needs to exist, the candidates are made by hand.
    fn index() -> MapIndex {
        MapIndex::build(&room(), &LocalizerConfig::default()).unwrap()
    }

    fn room() -> OccupancyGrid {
        let mut grid =
            OccupancyGrid::filled(130, 90, 0.05, pose2(-0.5, -0.5, 0.0), UNKNOWN).unwrap();
        for row in 0..90 {
            for col in 0..130 {
                let p = grid.cell_center(Cell { col, row });
                let inside = (0.0..=6.0).contains(&p.x) && (0.0..=4.0).contains(&p.y);
                let wall = inside && (p.x < 0.05 || p.x > 5.95 || p.y < 0.05 || p.y > 3.95);
                if wall {
                    grid.set(Cell { col, row }, OCCUPIED);
                } else if inside {
                    grid.set(Cell { col, row }, FREE);
                }
            }
        }
        grid
    }

    #[test]
    fn layering_settings_out_of_range_are_refused_naming_the_field() {
        for (layering, field) in [
            (
                LayeringConfig {
                    prerank_hit_distance_m: f64::NAN,
                    ..LayeringConfig::default()
                },
                "prerank_hit_distance_m",
            ),
            (
                LayeringConfig {
                    polish_min_gain: Some(-0.1),
                    ..LayeringConfig::default()
                },
                "polish_min_gain",
            ),
            (
                LayeringConfig {
                    min_keypoint_agreement: 1.5,
                    ..LayeringConfig::default()
                },
                "min_keypoint_agreement",
            ),
            (
                LayeringConfig {
                    keypoint_agreement_radius_m: 0.0,
                    ..LayeringConfig::default()
                },
                "keypoint_agreement_radius_m",
            ),
            (
                LayeringConfig {
                    probe_below_best: -0.1,
                    ..LayeringConfig::default()
                },
                "probe_below_best",
            ),
            (
                LayeringConfig {
                    abandon_below_best: f64::NAN,
                    ..LayeringConfig::default()
                },
                "abandon_below_best",
            ),
        ] {
            let config = LocalizerConfig {
                layering: layering.clone(),
                ..LocalizerConfig::default()
            };
            assert_eq!(MapIndex::build(&room(), &config).unwrap_err().field, field);
            assert_eq!(index().with_layering(layering).unwrap_err().field, field);
        }
        let fewer = LayeringConfig {
            max_cif_hypotheses: 3,
            ..LayeringConfig::default()
        };
        assert_eq!(
            index()
                .with_layering(fewer)
                .unwrap()
                .layering
                .max_cif_hypotheses,
            3
        );
    }

    fn candidate(x: f64, score: f64, method: PathName) -> Candidate {
        Candidate {
            map_from_laser: pose2(x, 2.0, 0.0),
            score: PoseScore {
                hit_fraction: score,
                through_wall_fraction: 0.0,
                laser_in_free_space: true,
                score,
                strict_hit_fraction: score,
                strict_score: score,
            },
            settled: true,
            progress: None,
            method,
            alignment: None,
        }
    }

    /// The room, its index and a full-circle scan of it from (2, 1.5): the scan's 180-degree twin
    /// fits as well as the truth, which makes near-ties.
    fn room_index_and_scan() -> (OccupancyGrid, MapIndex, Scan) {
        let grid = room();
        let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
        let scan = crate::triangles::virtual_scan(
            &grid,
            index.verifier.distances(),
            &Point2::new(2.0, 1.5),
            &TriangleConfig::default(),
        );
        (grid, index, scan)
    }

    #[test]
    fn probes_stop_after_their_iterations_only_well_below_the_best() {
        let (_, mut index, scan) = room_index_and_scan();
        let inputs = index.scan_inputs(&scan, true);
        let poses = [
            pose2(2.05, 1.45, 0.03),
            // Turned a quarter: the rectangle's walls do not fit.
            pose2(3.0, 2.0, std::f64::consts::FRAC_PI_2 + 0.1),
            pose2(3.95, 2.55, std::f64::consts::PI - 0.03),
        ];
        let mut refine = |layering: &LayeringConfig| {
            index.layering = layering.clone();
            let mut out = Vec::new();
            index.refine_and_verify(
                &scan,
                &inputs.points,
                &inputs.features,
                poses.into_iter(),
                PathName::Cif,
                &mut out,
            );
            out.iter()
                .map(|c| c.alignment.as_ref().unwrap().iterations)
                .collect::<Vec<_>>()
        };
        let probing = LayeringConfig::default();
        assert_eq!(probing.full_refinements, 2);
        let one_full = LayeringConfig {
            full_refinements: 1,
            ..probing.clone()
        };
        let all_full = LayeringConfig {
            full_refinements: usize::MAX,
            ..probing.clone()
        };
        let (probed, full) = (refine(&one_full), refine(&all_full));
        assert_eq!(probed.len(), 3, "{probed:?}");
        // The quarter turn stops after the probe's iterations; the twin, as good as the best, does not.
        assert_eq!(probed[1], one_full.probe_iterations, "{probed:?}");
        assert!(full[1] > one_full.probe_iterations, "{full:?}");
        assert!(probed[2] > one_full.probe_iterations, "{probed:?}");
        assert_eq!((probed[0], probed[2]), (full[0], full[2]));
    }

    #[test]
    fn lazy_verification_decides_as_full_verification() {
        use rand::{Rng, SeedableRng};
        let (_, index, scan) = room_index_and_scan();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut left_unsettled = 0;
        for round in 0..40 {
            let poses: Vec<Pose2> = (0..12)
                .map(|k| match k % 3 {
                    // Near the truth and near its twin, and anywhere.
                    0 => pose2(
                        2.0 + rng.random_range(-0.3..0.3),
                        1.5 + rng.random_range(-0.3..0.3),
                        rng.random_range(-0.1..0.1),
                    ),
                    1 => pose2(
                        4.0 + rng.random_range(-0.3..0.3),
                        2.5 + rng.random_range(-0.3..0.3),
                        std::f64::consts::PI + rng.random_range(-0.1..0.1),
                    ),
                    _ => pose2(
                        rng.random_range(-0.5..6.5),
                        rng.random_range(-0.5..4.5),
                        rng.random_range(-3.2..3.2),
                    ),
                })
                .collect();
            let method = |k: usize| {
                if (k + round).is_multiple_of(2) {
                    PathName::Cif
                } else {
                    PathName::Bnb
                }
            };
            let exact: Vec<Candidate> = poses
                .iter()
                .enumerate()
                .map(|(k, p)| Candidate {
                    map_from_laser: *p,
                    score: index.verifier.score(&scan, p),
                    settled: true,
                    progress: None,
                    method: method(k),
                    alignment: None,
                })
                .collect();
            let mut lazy: Vec<Candidate> = exact
                .iter()
                .map(|c| {
                    let (score, strict_score) =
                        index.verifier.score_bounds(&scan, &c.map_from_laser);
                    Candidate {
                        score: PoseScore {
                            score,
                            strict_score,
                            ..c.score
                        },
                        settled: false,
                        progress: None,
                        ..c.clone()
                    }
                })
                .collect();
            index.settle(&scan, &mut lazy);
            left_unsettled += lazy.iter().filter(|c| !c.settled).count();
            let (a, b) = (index.decide(&exact), index.decide(&lazy));
            assert_eq!(
                (a.status, a.best, a.runner_up),
                (b.status, b.best, b.runner_up)
            );
            for i in [a.best, a.runner_up].into_iter().flatten() {
                assert_eq!(exact[i].score, lazy[i].score);
            }
            assert_eq!(index.confident(&exact, 12), index.confident(&lazy, 12));
        }
        assert!(left_unsettled > 100, "{left_unsettled}");
    }

    #[test]
    fn polish_climbs_to_the_verifiers_optimum_only_for_a_real_gain() {
        let grid = room();
        let index = MapIndex::build(&grid, &LocalizerConfig::default()).unwrap();
        let truth = pose2(2.0, 1.5, 0.0);
        let scan = crate::triangles::virtual_scan(
            &grid,
            index.verifier.distances(),
            &Point2::from(truth.translation.vector),
            &TriangleConfig::default(),
        );
        let off = pose2(2.12, 1.42, 2f64.to_radians());
        let start = Candidate {
            map_from_laser: off,
            score: index.verifier.score(&scan, &off),
            settled: true,
            progress: None,
            method: PathName::Cif,
            alignment: None,
        };
        let polished = index.polish(&scan, &start, 0.05).expect("a clear gain");
        let (before, _) = crate::geometry::pose_error(&off, &truth);
        let (after, rotation) = crate::geometry::pose_error(&polished.map_from_laser, &truth);
        assert!(
            after < before / 2.0 && rotation < 1f64.to_radians(),
            "{after} {rotation}"
        );
        assert!(polished.score.score >= start.score.score + 0.05);
        // At the optimum there is nothing to gain.
        assert!(index.polish(&scan, &polished, 0.05).is_none());
        assert!(index.polish(&scan, &start, 1.0).is_none());
    }

    #[test]
    fn a_near_tie_is_localized_only_when_both_paths_agree_on_the_best_alone() {
        let mut config = LocalizerConfig::default();
        config.layering.agreed_min_margin = Some(0.02);
        let index = MapIndex::build(&room(), &config).unwrap();
        let (cif, bnb) = (PathName::Cif, PathName::Bnb);
        // 0.05 apart: below min_margin (0.08), above agreed_min_margin (0.02).
        let status = |candidates: &[Candidate]| index.decide(candidates).status;
        let agreed_best = [
            candidate(1.0, 0.90, bnb),
            candidate(1.05, 0.88, cif),
            candidate(4.0, 0.85, bnb),
        ];
        assert_eq!(status(&agreed_best), Status::Localized);
        // The rule is off by default.
        assert_eq!(self::index().decide(&agreed_best).status, Status::Ambiguous);
        let both_agreed = [
            candidate(1.0, 0.90, bnb),
            candidate(1.05, 0.88, cif),
            candidate(4.0, 0.85, bnb),
            candidate(4.1, 0.80, cif),
        ];
        assert_eq!(status(&both_agreed), Status::Ambiguous);
        let one_path = [candidate(1.0, 0.90, bnb), candidate(4.0, 0.85, bnb)];
        assert_eq!(status(&one_path), Status::Ambiguous);
        let too_close = [
            candidate(1.0, 0.90, bnb),
            candidate(1.05, 0.88, cif),
            candidate(4.0, 0.89, bnb),
        ];
        assert_eq!(status(&too_close), Status::Ambiguous);
        // A clear margin needs no agreement, and the answer says whether there was one.
        let clear = [candidate(1.0, 0.90, bnb), candidate(4.0, 0.60, cif)];
        assert_eq!(status(&clear), Status::Localized);
        // The fast path answers alone only from scans with enough keypoints to contradict it.
        let strong = [candidate(1.0, 0.95, cif), candidate(4.0, 0.30, cif)];
        assert!(index.confident(&strong, 8));
        assert!(!index.confident(&strong, 3));
        // Lower scores answer alone only from scans with more keypoints, and only with a margin.
        let fair = [candidate(1.0, 0.75, cif), candidate(4.0, 0.5, cif)];
        assert!(index.confident(&fair, 8));
        assert!(!index.confident(&fair, 7));
        let low = [candidate(1.0, 0.55, cif), candidate(4.0, 0.3, cif)];
        assert!(index.confident(&low, 10));
        assert!(!index.confident(&low, 9));
        let close = [candidate(1.0, 0.75, cif), candidate(4.0, 0.6, cif)];
        assert!(!index.confident(&close, 12));
        let no_beams = Scan {
            stamp_s: 0.0,
            angle_min_rad: 0.0,
            angle_increment_rad: 0.01,
            range_min_m: 0.0,
            range_max_m: 10.0,
            ranges_m: vec![],
        };
        let answer = index.answer(
            &no_beams,
            &[],
            &[],
            &agreed_best,
            LocalizeStats::default(),
            Instant::now(),
        );
        assert!(answer.paths_agree);
        assert!(
            !index
                .answer(
                    &no_beams,
                    &[],
                    &[],
                    &clear,
                    LocalizeStats::default(),
                    Instant::now()
                )
                .paths_agree
        );
    }
}
