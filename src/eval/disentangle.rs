//! The disentanglement score: how much of each latent dimension's variation is due to the pose
//! of the view and how much to the shape of the object.

use serde::{Deserialize, Serialize};

use crate::model::LatentLayout;

/// Per latent dimension: its variance when only the pose varies and when only the shape varies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DimensionShare {
    /// Mean variance of the dimension over views of one fixed shape from many poses.
    pub pose_variance: f64,
    /// Mean variance of the dimension over many shapes seen from one fixed pose.
    pub shape_variance: f64,
    /// `pose_variance / (pose_variance + shape_variance)` (0.5 for a dimension that never varies).
    pub pose_share: f64,
}

/// A model's disentanglement of shape and pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Disentanglement {
    /// `Σ_d w_d · |2·pose_share_d − 1|` with weights `w_d` proportional to the dimension's total
    /// variance `pose_variance + shape_variance`: 1 when every dimension varies with the pose
    /// alone or with the shape alone, 0 when every dimension varies equally with both. It needs no
    /// assignment of dimensions to factors, so it compares the VAE and GQN with the VAEsp.
    pub score: f64,
    /// For a VAEsp, the same weighted mean of how well each dimension serves its *own* slot
    /// (pose share in the pose columns, shape share in the shape columns), mapped to `[-1, 1]`:
    /// 1 when the pose columns carry only pose and the shape columns only shape, −1 when swapped.
    pub slot_score: Option<f64>,
    /// The per-dimension variances and shares.
    pub dimensions: Vec<DimensionShare>,
}

fn variances(set: &[Vec<f32>], dim: usize) -> Vec<f64> {
    let n = set.len().max(1) as f64;
    (0..dim)
        .map(|d| {
            let mean = set.iter().map(|v| f64::from(v[d])).sum::<f64>() / n;
            set.iter()
                .map(|v| (f64::from(v[d]) - mean).powi(2))
                .sum::<f64>()
                / n
        })
        .collect()
}

/// The disentanglement of latent means: `fixed_shape` holds sets of encodings of one shape each
/// from many poses, `fixed_pose` sets of encodings of many shapes each from one pose.
pub fn disentanglement(
    fixed_shape: &[Vec<Vec<f32>>],
    fixed_pose: &[Vec<Vec<f32>>],
    layout: LatentLayout,
) -> Disentanglement {
    let dim = layout.dim();
    let mean_variance = |sets: &[Vec<Vec<f32>>]| -> Vec<f64> {
        let mut sum = vec![0.0; dim];
        for set in sets {
            for (s, v) in sum.iter_mut().zip(variances(set, dim)) {
                *s += v;
            }
        }
        sum.iter().map(|s| s / sets.len().max(1) as f64).collect()
    };
    let (pose, shape) = (mean_variance(fixed_shape), mean_variance(fixed_pose));
    let dimensions: Vec<DimensionShare> = pose
        .iter()
        .zip(&shape)
        .map(|(&p, &s)| DimensionShare {
            pose_variance: p,
            shape_variance: s,
            pose_share: if p + s > 0.0 { p / (p + s) } else { 0.5 },
        })
        .collect();
    let total: f64 = dimensions
        .iter()
        .map(|d| d.pose_variance + d.shape_variance)
        .sum();
    let weighted = |f: &dyn Fn(usize, &DimensionShare) -> f64| -> f64 {
        if total <= 0.0 {
            return 0.0;
        }
        dimensions
            .iter()
            .enumerate()
            .map(|(i, d)| (d.pose_variance + d.shape_variance) / total * f(i, d))
            .sum()
    };
    let score = weighted(&|_, d| (2.0 * d.pose_share - 1.0).abs());
    let slot_score = layout.shape_columns().map(|shape_columns| {
        weighted(&|i, d| {
            let own = if shape_columns.contains(&i) {
                1.0 - d.pose_share
            } else {
                d.pose_share
            };
            2.0 * own - 1.0
        })
    });
    Disentanglement {
        score,
        slot_score,
        dimensions,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sets of latent means: one `Vec<f32>` per view, one set per anchor.
    type Sets = Vec<Vec<Vec<f32>>>;

    /// An encoder of (pose, shape) pairs: `f(pose, shape)` per latent dimension.
    fn encode_sets(f: &dyn Fn(f32, f32) -> Vec<f32>) -> (Sets, Sets) {
        let values: Vec<f32> = (0..50).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
        let fixed_shape = (0..3)
            .map(|s| values.iter().map(|&p| f(p, s as f32)).collect())
            .collect();
        let fixed_pose = (0..3)
            .map(|p| values.iter().map(|&s| f(p as f32, s)).collect())
            .collect();
        (fixed_shape, fixed_pose)
    }

    #[test]
    fn a_perfectly_disentangled_encoder_scores_one_and_an_entangled_one_zero() {
        let layout = LatentLayout::ShapePose { shape: 2, pose: 2 };
        // Shape columns first, as the VAEsp's latent is laid out.
        let (shape_sets, pose_sets) = encode_sets(&|p, s| vec![s, -2.0 * s, p, 3.0 * p]);
        let clean = disentanglement(&shape_sets, &pose_sets, layout);
        assert!((clean.score - 1.0).abs() < 1e-9, "{clean:?}");
        assert!((clean.slot_score.unwrap() - 1.0).abs() < 1e-9);
        // The same encoder with the slots exchanged is as disentangled, but in the wrong slots.
        let (shape_sets, pose_sets) = encode_sets(&|p, s| vec![p, 3.0 * p, s, -2.0 * s]);
        let swapped = disentanglement(&shape_sets, &pose_sets, layout);
        assert!((swapped.score - 1.0).abs() < 1e-9);
        assert!((swapped.slot_score.unwrap() + 1.0).abs() < 1e-9);
        // Every dimension mixes pose and shape equally.
        let (shape_sets, pose_sets) =
            encode_sets(&|p, s| vec![p + s, p - s, 2.0 * (p + s), -(p + s)]);
        let entangled = disentanglement(&shape_sets, &pose_sets, layout);
        assert!(entangled.score.abs() < 1e-9, "{entangled:?}");
        assert!(entangled.slot_score.unwrap().abs() < 1e-9);
        // Two pure dimensions (variance V each) and two mixed ones (2V each): 2V of 6V is pure,
        // so the score is 1/3; a single latent has no slot score.
        let (shape_sets, pose_sets) = encode_sets(&|p, s| vec![s, p, p + s, p + s]);
        let part = disentanglement(&shape_sets, &pose_sets, LatentLayout::Single { dim: 4 });
        assert!((part.score - 1.0 / 3.0).abs() < 1e-9, "{part:?}");
        assert!(part.slot_score.is_none());
    }
}
