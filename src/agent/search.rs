//! The planner's search over candidate viewpoints: the paper's single uniform draw, refined by the
//! cross-entropy method (CEM).
//!
//! A plan has a budget of candidates to score. Without refinement all of them are one seeded
//! uniform draw from the viewpoint ranges, as in the paper. With `rounds` of refinement the budget
//! is split into `rounds + 1` equal rounds: the first is the uniform draw; after each round the
//! best-scoring candidates seen so far (the elites) are fitted with a Gaussian over azimuth (a
//! circular mean and spread), elevation and radius, and the next round is drawn from it, clamped to
//! the ranges. The planner thus spends most of its budget where the model's expected free energy
//! is lowest, instead of on views the first round already ruled out. Every scored candidate is
//! kept, so the result is never worse than the uniform round alone.

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{Viewpoint, ViewpointRanges, ViewpointSampler};
use crate::model::standard_normal_values;

/// Share of a round's candidates kept as elites for fitting the next round.
const ELITE_FRACTION: f64 = 0.05;

/// The fewest elites a fit uses (a spread needs several points).
const MIN_ELITES: usize = 8;

/// The fewest candidates a refinement round scores; smaller budgets are not refined.
const MIN_ROUND: usize = 16;

/// The narrowest spread a fit keeps, as a share of each range's width (so that a round never
/// collapses onto one point and can still move).
const MIN_SPREAD: f32 = 0.01;

/// What a search scored: every candidate, in scoring order, and its expected free energy.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// The candidates.
    pub candidates: Vec<Viewpoint>,
    /// Their expected free energies, in the same order.
    pub efe: Vec<f32>,
}

/// A Gaussian over viewpoints that a refinement round draws from.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Proposal {
    azimuth: (f32, f32),
    elevation: (f32, f32),
    radius: (f32, f32),
}

/// Scores `budget` candidates over `ranges`: `seeds` first (viewpoints worth scoring whatever the
/// draw, e.g. staying where the camera is), the rest of the first round drawn uniformly with
/// `seed` (exactly `ViewpointSampler::new(ranges, seed).sample_many(..)`), then `rounds` rounds of
/// cross-entropy refinement. `score` maps a slice of candidates to their EFE (lower is better; NaN
/// counts as worst).
pub fn cross_entropy(
    ranges: &ViewpointRanges,
    seed: u64,
    budget: usize,
    rounds: usize,
    seeds: &[Viewpoint],
    mut score: impl FnMut(&[Viewpoint]) -> Result<Vec<f32>>,
) -> Result<Scored> {
    let rounds = if budget / (rounds + 1) < MIN_ROUND {
        0
    } else {
        rounds
    };
    let per_round = budget / (rounds + 1);
    let first_round = budget - rounds * per_round;
    let mut candidates: Vec<Viewpoint> = seeds.iter().take(first_round).copied().collect();
    candidates
        .extend(ViewpointSampler::new(*ranges, seed)?.sample_many(first_round - candidates.len()));
    let mut efe = score(&candidates)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6365_6d00_0000_0000);
    for _ in 0..rounds {
        let elites = elites(&efe, per_round);
        let proposal = Proposal::fit(elites.iter().map(|&i| candidates[i]), ranges);
        let round = proposal.sample(per_round, ranges, &mut rng);
        efe.extend(score(&round)?);
        candidates.extend(round);
    }
    Ok(Scored { candidates, efe })
}

/// Indices of the lowest-EFE candidates (NaN last, ties to the lower index): as many as
/// [`ELITE_FRACTION`] of a round, at least [`MIN_ELITES`].
fn elites(efe: &[f32], per_round: usize) -> Vec<usize> {
    lowest(
        efe,
        ((per_round as f64 * ELITE_FRACTION).ceil() as usize).max(MIN_ELITES),
    )
}

/// The order of two candidates by EFE: NaN counts as worst, ties go to the lower index.
pub(super) fn by_efe(efe: &[f32]) -> impl Fn(&usize, &usize) -> std::cmp::Ordering + '_ {
    let key = |i: usize| {
        if efe[i].is_nan() {
            f32::INFINITY
        } else {
            efe[i]
        }
    };
    move |&a, &b| key(a).total_cmp(&key(b)).then(a.cmp(&b))
}

/// Indices of the `count` (at least 1) lowest-EFE candidates by [`by_efe`], in no particular
/// order: a selection, not a sort.
pub(crate) fn lowest(efe: &[f32], count: usize) -> Vec<usize> {
    let count = count.clamp(1, efe.len());
    let mut order: Vec<usize> = (0..efe.len()).collect();
    if count < order.len() {
        order.select_nth_unstable_by(count - 1, by_efe(efe));
        order.truncate(count);
    }
    order
}

impl Proposal {
    /// The mean and spread of `points`: azimuth by its circular mean and the spread of the wrapped
    /// differences to it, elevation and radius by mean and standard deviation; each spread at
    /// least [`MIN_SPREAD`] of its range's width.
    fn fit(points: impl Iterator<Item = Viewpoint> + Clone, ranges: &ViewpointRanges) -> Self {
        let n = points.clone().count().max(1) as f32;
        let (sin, cos) = points.clone().fold((0.0f32, 0.0f32), |(s, c), v| {
            let a = v.azimuth.to_radians();
            (s + a.sin(), c + a.cos())
        });
        let azimuth_mean = sin.atan2(cos).to_degrees();
        let azimuth_spread = (points
            .clone()
            .map(|v| wrap_degrees(v.azimuth - azimuth_mean).powi(2))
            .sum::<f32>()
            / n)
            .sqrt();
        let linear = |value: fn(&Viewpoint) -> f32| {
            let mean = points.clone().map(|v| value(&v)).sum::<f32>() / n;
            let var = points
                .clone()
                .map(|v| (value(&v) - mean).powi(2))
                .sum::<f32>()
                / n;
            (mean, var.sqrt())
        };
        let floor = |(mean, spread): (f32, f32), [lo, hi]: [f32; 2]| {
            (mean, spread.max(MIN_SPREAD * (hi - lo)))
        };
        Self {
            azimuth: floor((azimuth_mean, azimuth_spread), ranges.azimuth),
            elevation: floor(linear(|v| v.elevation), ranges.elevation),
            radius: floor(linear(|v| v.radius), ranges.radius),
        }
    }

    /// `count` viewpoints drawn from the proposal and brought into `ranges` (azimuth wrapped when
    /// the range is a full turn, every other value clamped).
    fn sample(&self, count: usize, ranges: &ViewpointRanges, rng: &mut impl Rng) -> Vec<Viewpoint> {
        let noise = standard_normal_values(rng, 3 * count);
        let full_turn = ranges.azimuth[1] - ranges.azimuth[0] >= 360.0;
        let clamp = |value: f32, [lo, hi]: [f32; 2]| value.clamp(lo, hi);
        noise
            .chunks_exact(3)
            .map(|z| {
                let azimuth = self.azimuth.0 + self.azimuth.1 * z[0];
                let azimuth = if full_turn {
                    ranges.azimuth[0] + (azimuth - ranges.azimuth[0]).rem_euclid(360.0)
                } else {
                    clamp(wrap_near(azimuth, ranges.azimuth), ranges.azimuth)
                };
                Viewpoint {
                    azimuth,
                    elevation: clamp(self.elevation.0 + self.elevation.1 * z[1], ranges.elevation),
                    radius: clamp(self.radius.0 + self.radius.1 * z[2], ranges.radius),
                }
            })
            .collect()
    }
}

/// An angle in degrees brought into `[-180, 180)`.
fn wrap_degrees(angle: f32) -> f32 {
    (angle + 180.0).rem_euclid(360.0) - 180.0
}

/// The turn of `azimuth` (± multiples of 360°) nearest the middle of a partial range.
fn wrap_near(azimuth: f32, [lo, hi]: [f32; 2]) -> f32 {
    let middle = 0.5 * (lo + hi);
    middle + wrap_degrees(azimuth - middle)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bowl-shaped score with its minimum at `goal` (angles in degrees, radius scaled to match).
    fn distance_to(goal: Viewpoint) -> impl Fn(&[Viewpoint]) -> Result<Vec<f32>> {
        move |candidates| {
            Ok(candidates
                .iter()
                .map(|v| {
                    let da = wrap_degrees(v.azimuth - goal.azimuth);
                    let de = v.elevation - goal.elevation;
                    let dr = 100.0 * (v.radius - goal.radius);
                    da * da + de * de + dr * dr
                })
                .collect())
        }
    }

    fn best(scored: &Scored) -> f32 {
        scored.efe.iter().copied().fold(f32::INFINITY, f32::min)
    }

    #[test]
    fn no_rounds_is_the_papers_uniform_draw() {
        let ranges = ViewpointRanges::default();
        let scored = cross_entropy(
            &ranges,
            7,
            500,
            0,
            &[],
            distance_to(Viewpoint::new(10.0, 20.0, 1.6).unwrap()),
        )
        .unwrap();
        let uniform = ViewpointSampler::new(ranges, 7).unwrap().sample_many(500);
        assert_eq!(scored.candidates, uniform);
        assert_eq!(scored.efe.len(), 500);
    }

    #[test]
    fn refinement_lands_far_closer_than_the_uniform_draw_of_the_same_budget() {
        // Goal near the wrap-around of azimuth, so the circular fit must hold there too.
        let ranges = ViewpointRanges::default();
        let goal = Viewpoint::new(178.0, 33.0, 1.62).unwrap();
        for seed in 0..5 {
            let uniform = cross_entropy(&ranges, seed, 1_000, 0, &[], distance_to(goal)).unwrap();
            let refined = cross_entropy(&ranges, seed, 1_000, 3, &[], distance_to(goal)).unwrap();
            assert_eq!(refined.candidates.len(), 1_000);
            assert_eq!(refined.efe.len(), 1_000);
            // Squared degrees: uniform gets to a few degrees, refinement well under one.
            assert!(
                best(&refined) < 0.1 * best(&uniform),
                "seed {seed}: refined {} vs uniform {}",
                best(&refined),
                best(&uniform)
            );
            assert!(refined.candidates.iter().all(|v| {
                (ranges.azimuth[0]..=ranges.azimuth[1]).contains(&v.azimuth)
                    && (ranges.elevation[0]..=ranges.elevation[1]).contains(&v.elevation)
                    && (ranges.radius[0]..=ranges.radius[1]).contains(&v.radius)
            }));
        }
    }

    #[test]
    fn seeds_are_scored_first_and_partial_ranges_are_respected() {
        let ranges = ViewpointRanges {
            azimuth: [-30.0, 30.0],
            elevation: [0.0, 40.0],
            radius: [1.6, 1.6],
        };
        let stay = Viewpoint::new(-29.0, 39.0, 1.6).unwrap();
        let goal = Viewpoint::new(-30.0, 40.0, 1.6).unwrap();
        let scored = cross_entropy(&ranges, 3, 400, 2, &[stay], distance_to(goal)).unwrap();
        assert_eq!(scored.candidates[0], stay);
        assert!(scored.candidates.iter().all(|v| {
            (-30.0..=30.0).contains(&v.azimuth)
                && (0.0..=40.0).contains(&v.elevation)
                && v.radius == 1.6
        }));
        // The goal sits in the corner of the ranges; refinement piles candidates up against it.
        assert!(best(&scored) < 0.5, "{}", best(&scored));
    }

    #[test]
    fn small_budgets_and_nan_scores_do_not_break_the_search() {
        let ranges = ViewpointRanges::default();
        // Too small to refine: one uniform round.
        let scored = cross_entropy(&ranges, 1, 20, 3, &[], |c| Ok(vec![1.0; c.len()])).unwrap();
        assert_eq!(scored.candidates.len(), 20);
        // Every score NaN: the rounds still run and every candidate is in range.
        let scored =
            cross_entropy(&ranges, 1, 200, 3, &[], |c| Ok(vec![f32::NAN; c.len()])).unwrap();
        assert_eq!(scored.efe.len(), 200);
        assert!(scored.candidates.iter().all(|v| v.azimuth.is_finite()));
    }
}
