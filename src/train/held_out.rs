//! The held-out error of a run: a fixed batch of samples of the *validation* instances (never
//! trained on, and not the test instances, which only the evaluation touches), scored every
//! `train.held_out_every` steps, so that a run shows how it generalises while it trains and keeps
//! its best checkpoint by that error (`best.ckpt`) beside the latest.

use std::sync::Arc;

use anyhow::Result;
use burn::prelude::*;

use super::ObjectiveValues;
use crate::config::TrainConfig;
use crate::data::{BatchRenderer, DataSource, plan_batch};
use crate::mesh::library::{MeshLibrary, Split};
use crate::model::{GenerativeModel, ImageError, ModelKind, Noise, Observations};
use crate::render::{GpuContext, VIEW_LEN, colourless_sse};

/// Mixed into the run's seed for the held-out batch's viewpoints and noise, so they are not the
/// training stream's.
const HELD_OUT_STREAM: u64 = 0x6865_6c64_6f75_7400;

/// What the held-out batch draws from: the validation split, its own seed, its own size.
fn held_out_source(config: &TrainConfig, kind: ModelKind, objects: Arc<MeshLibrary>) -> DataSource {
    DataSource {
        split: Split::Validation,
        batch_size: config.train.held_out_samples,
        seed: config.seed ^ HELD_OUT_STREAM,
        ..DataSource::for_run(config, kind, objects)
    }
}

/// One held-out evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldOutScore {
    /// Pixel MSE of the reconstructions and one-step predictions (their mean).
    pub mse: f64,
    /// Total KL (prior and transition terms).
    pub kl: f64,
}

/// The fixed held-out batch of a run, rendered once, as tensors on the evaluation device.
pub struct HeldOutBatch {
    observations: Observations,
    seed: u64,
    device: Device,
    colourless_sse: f64,
}

impl HeldOutBatch {
    /// Renders `config.train.held_out_samples` samples of the validation split of `objects` (for a
    /// model of `kind`: VAEsp samples carry their partner) onto `device` (a device without
    /// autodiff).
    pub fn render(
        config: &TrainConfig,
        kind: ModelKind,
        objects: Arc<MeshLibrary>,
        gpu: Option<GpuContext>,
        device: &Device,
    ) -> Result<Self> {
        let source = held_out_source(config, kind, objects);
        let batch = BatchRenderer::new(&source, gpu)?.render(0, plan_batch(&source, 0))?;
        let views = batch.first.chunks(VIEW_LEN);
        let colourless_sse = views.clone().map(colourless_sse).sum::<f64>() / views.len() as f64;
        Ok(Self {
            observations: batch.into_observations(device),
            seed: source.seed,
            device: device.clone(),
            colourless_sse,
        })
    }

    /// The mean error of the first views' closest colourless images
    /// ([`colourless_sse`]): a GECO tolerance at or above it can be met without drawing colour.
    pub fn colourless_sse(&self) -> f64 {
        self.colourless_sse
    }

    /// Scores `model` (its weights without autodiff) on the batch, with the same latent noise
    /// every time, so that two evaluations differ only by the weights; by the plain squared error
    /// whatever the run's chroma weight, so that runs compare.
    pub fn evaluate<M: GenerativeModel>(&self, model: &M) -> Result<HeldOutScore> {
        let mut noise = Noise::for_step(self.seed, 0, &self.device);
        let terms = ObjectiveValues::read(&model.objective(
            &self.observations,
            &mut noise,
            ImageError::PLAIN,
        ))?;
        Ok(HeldOutScore {
            mse: terms.mean_sse() / VIEW_LEN as f64,
            kl: terms.kl(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::plan_batch;
    use crate::mesh::procedural::Category;

    #[test]
    fn the_held_out_batch_never_touches_the_test_instances() {
        // Only the evaluation may see the test split: the held-out curve and best.ckpt draw from
        // the validation instances, partners included.
        let mut config = TrainConfig::for_category(Category::Mug);
        config.train.held_out_samples = 512;
        let objects = Arc::new(MeshLibrary::open(config.mesh_selection()).unwrap());
        let source = held_out_source(&config, ModelKind::Vaesp, objects);
        let [lo, hi] = config.data.validation_instances;
        let [test_lo, test_hi] = config.data.test_instances;
        for plan in plan_batch(&source, 0) {
            for id in [plan.instance, plan.partner.unwrap()] {
                assert!((lo..hi).contains(&id), "instance {id}");
                assert!(!(test_lo..test_hi).contains(&id), "test instance {id}");
            }
        }
    }

    /// The generalising recipe must make colour pay in every category: its GECO tolerance lies
    /// below the error of the validation views' closest colourless images, which the paper
    /// protocol's tolerances exceed (the first generalising runs, trained at those, drew grey, and
    /// what colour they had faded as GECO's multiplier fell).
    #[test]
    fn the_generalising_tolerances_lie_below_a_colourless_image_s_error() {
        for category in Category::ALL {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join(format!("config/general/{category}.toml"));
            let config = TrainConfig::load(&path).unwrap();
            let objects = Arc::new(MeshLibrary::open(config.mesh_selection()).unwrap());
            let device = Device::flex();
            let batch =
                HeldOutBatch::render(&config, ModelKind::Vae, objects, None, &device).unwrap();
            // A colourless image's error is all chroma: the objective counts it chroma_weight
            // times, and the generalising recipe weights chroma.
            assert!(config.geco.chroma_weight > 1.0, "{category}");
            let floor = batch.colourless_sse();
            let weighted = config.geco.chroma_weight * floor;
            assert!(
                config.geco.tolerance < 0.7 * weighted,
                "{category}: tolerance {} against a colourless image's {weighted:.0}",
                config.geco.tolerance
            );
            // The paper protocol's tolerance (config/<category>.toml), on the plain error, is
            // above it.
            let paper = TrainConfig::for_category(category).geco.tolerance;
            assert!(
                paper > floor,
                "{category}: paper protocol {paper} against {floor:.0}"
            );
        }
    }
}
