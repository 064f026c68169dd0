//! Training data straight from the renderer, no dataset on disk.
//!
//! Each sample is a training instance, a viewpoint, a next viewpoint, the action between them and
//! the two rendered views (for the VAEsp, a second instance rendered at the same two viewpoints).
//! What a step's batch holds depends only on the run's seed and the step number ([`plan_batch`]),
//! so a resumed run sees exactly the batches the uninterrupted run would have. A [`Prefetcher`]
//! renders batches on its own thread, ahead of the optimiser.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{POSE_LEN, Viewpoint, ViewpointRanges, ViewpointSampler};
use crate::mesh::library::{MeshLibrary, Split};
use crate::model::{ModelKind, Observations};
use crate::render::{GpuContext, GpuMesh, RenderError, RenderSettings, Renderer, VIEW_LEN, View};

/// One planned training sample: which instances, seen from where.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplePlan {
    /// Instance id of the object.
    pub instance: u64,
    /// For the VAEsp: a different instance seen from the same two viewpoints.
    pub partner: Option<u64>,
    /// The current viewpoint.
    pub first: Viewpoint,
    /// The next viewpoint.
    pub next: Viewpoint,
}

/// Which instances and viewpoints a run draws its samples from.
#[derive(Debug, Clone)]
pub struct DataSource {
    /// The run's objects.
    pub objects: Arc<MeshLibrary>,
    /// Which of their splits samples are drawn from (training, or test for held-out batches).
    pub split: Split,
    /// Viewpoint ranges.
    pub ranges: ViewpointRanges,
    /// Samples per batch.
    pub batch_size: usize,
    /// Whether samples carry a partner instance (VAEsp).
    pub with_partner: bool,
    /// Seed of the run.
    pub seed: u64,
    /// MSAA samples of the renders.
    pub msaa: u32,
}

impl DataSource {
    /// The training data of a run of `kind` with `config` and its `objects`: their training
    /// split, the viewpoint ranges, batch size, seed and MSAA.
    pub fn for_run(
        config: &crate::config::TrainConfig,
        kind: ModelKind,
        objects: Arc<MeshLibrary>,
    ) -> Self {
        Self {
            objects,
            split: Split::Train,
            ranges: config.data.viewpoint_ranges(),
            batch_size: config.train.batch_size,
            with_partner: kind.needs_partner(),
            seed: config.seed,
            msaa: config.data.msaa,
        }
    }
}

/// A renderer with `msaa` samples per pixel, on `gpu` (a device shared with burn) if given, else on
/// the preferred adapter.
pub fn open_renderer(msaa: u32, gpu: Option<GpuContext>) -> Result<Renderer, RenderError> {
    let settings = RenderSettings {
        msaa_samples: msaa,
        ..RenderSettings::default()
    };
    match gpu {
        Some(gpu) => Renderer::with_context(gpu, settings),
        None => Renderer::new(settings),
    }
}

/// The samples of batch `step`: a pure function of the source (seed included) and the step.
///
/// Instances are uniform over the source's ids; the partner is a uniformly chosen *other* id;
/// both viewpoints are independent uniform draws from the ranges (the action between them is
/// whatever it takes, as in the paper's random actions).
pub fn plan_batch(source: &DataSource, step: u64) -> Vec<SamplePlan> {
    let mut rng = ChaCha8Rng::seed_from_u64(source.seed ^ 0x6461_7461_0000_0000);
    rng.set_stream(step);
    let [lo, hi] = source.objects.ids(source.split);
    let mut viewpoints = ViewpointSampler::new(source.ranges, rng.random())
        .expect("ranges are validated with the config");
    (0..source.batch_size)
        .map(|_| {
            let instance = rng.random_range(lo..hi);
            let partner = (source.with_partner && hi - lo > 1).then(|| {
                let other = rng.random_range(lo..hi - 1);
                if other >= instance { other + 1 } else { other }
            });
            SamplePlan {
                instance,
                partner: partner.or(source.with_partner.then_some(instance)),
                first: viewpoints.sample(),
                next: viewpoints.sample(),
            }
        })
        .collect()
}

/// A rendered batch in host memory, ready to become tensors.
#[derive(Debug, Clone)]
pub struct HostBatch {
    /// The step this batch belongs to.
    pub step: u64,
    /// Its plan.
    pub plans: Vec<SamplePlan>,
    /// Views at the first viewpoints, planar `[B, 3, 120, 120]`.
    pub first: Vec<f32>,
    /// Views at the next viewpoints.
    pub next: Vec<f32>,
    /// Partner views at the first and next viewpoints (VAEsp).
    pub partner: Option<(Vec<f32>, Vec<f32>)>,
    /// Seconds the renderer spent on this batch.
    pub render_seconds: f64,
}

impl HostBatch {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.plans.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.plans.is_empty()
    }

    /// Poses of the first viewpoints, next viewpoints and the actions between them, `[B, 7]` each.
    pub fn poses_and_actions(&self) -> [Vec<f32>; 3] {
        let mut out = [Vec::new(), Vec::new(), Vec::new()];
        for plan in &self.plans {
            let (first, next) = (plan.first.pose(), plan.next.pose());
            out[0].extend(first.to_array());
            out[1].extend(next.to_array());
            out[2].extend(first.action_to(&next).to_array());
        }
        out
    }

    /// The batch as tensors on `device`, moving its images into them (no copy on the CPU).
    pub fn into_observations(self, device: &Device) -> Observations {
        let b = self.len();
        let images = |data: Vec<f32>| {
            Tensor::<4>::from_data(TensorData::new(data, [b, 3, 120, 120]), device)
        };
        let vectors =
            |data: Vec<f32>| Tensor::<2>::from_data(TensorData::new(data, [b, POSE_LEN]), device);
        let [first_pose, next_pose, action] = self.poses_and_actions();
        Observations {
            first: images(self.first),
            next: images(self.next),
            first_pose: vectors(first_pose),
            next_pose: vectors(next_pose),
            action: vectors(action),
            partner: self.partner.map(|(f, n)| (images(f), images(n))),
        }
    }

    /// The batch as tensors on `device`, keeping it (a copy of its images).
    pub fn to_observations(&self, device: &Device) -> Observations {
        self.clone().into_observations(device)
    }
}

/// The renderer with every instance of a source uploaded once.
pub struct BatchRenderer {
    renderer: Renderer,
    first_id: u64,
    meshes: Vec<GpuMesh>,
}

impl BatchRenderer {
    /// Opens a renderer (on `gpu` if given, else the preferred adapter) and uploads the source's
    /// instances.
    pub fn new(source: &DataSource, gpu: Option<GpuContext>) -> Result<Self, RenderError> {
        let renderer = open_renderer(source.msaa, gpu)?;
        let [lo, hi] = source.objects.ids(source.split);
        let meshes = (lo..hi)
            .map(|id| renderer.upload(&source.objects.mesh(source.split, id)))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            renderer,
            first_id: lo,
            meshes,
        })
    }

    fn mesh(&self, id: u64) -> &GpuMesh {
        &self.meshes[(id - self.first_id) as usize]
    }

    /// Renders the views of `plans` (one render call for the whole batch).
    pub fn render(&self, step: u64, plans: Vec<SamplePlan>) -> Result<HostBatch, RenderError> {
        let start = Instant::now();
        let with_partner = plans.iter().any(|p| p.partner.is_some());
        type Pick = fn(&SamplePlan) -> u64;
        type At = fn(&SamplePlan) -> Viewpoint;
        let own: Pick = |p| p.instance;
        let partner: Pick = |p| p.partner.unwrap_or(p.instance);
        let (first, next): (At, At) = (|p| p.first, |p| p.next);
        let mut parts = vec![(own, first), (own, next)];
        if with_partner {
            parts.extend([(partner, first), (partner, next)]);
        }
        let views: Vec<View<'_>> = parts
            .iter()
            .flat_map(|(pick, at)| {
                plans.iter().map(|plan| View {
                    mesh: self.mesh(pick(plan)),
                    pose: at(plan).pose(),
                })
            })
            .collect();
        let images = self.renderer.render(&views)?.into_vec();
        let b = plans.len() * VIEW_LEN;
        let part = |i: usize| images[i * b..(i + 1) * b].to_vec();
        Ok(HostBatch {
            step,
            first: part(0),
            next: part(1),
            partner: with_partner.then(|| (part(2), part(3))),
            plans,
            render_seconds: start.elapsed().as_secs_f64(),
        })
    }
}

/// Renders batches `start, start + 1, …` on a background thread, a few ahead of the optimiser.
pub struct Prefetcher {
    receiver: Receiver<Result<HostBatch, RenderError>>,
    stop: Arc<AtomicBool>,
    worker: Option<JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts rendering batch `start` onwards, keeping at most `depth` finished batches queued.
    pub fn start(source: DataSource, gpu: Option<GpuContext>, start: u64, depth: usize) -> Self {
        let (sender, receiver) = sync_channel(depth.max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let worker_stop = stop.clone();
        let worker = std::thread::Builder::new()
            .name("shapepose-render".into())
            .spawn(move || produce(source, gpu, start, sender, worker_stop))
            .expect("spawning the render thread");
        Self {
            receiver,
            stop,
            worker: Some(worker),
        }
    }

    /// The next batch, and how long the caller waited for it.
    pub fn next_batch(&mut self) -> Result<(HostBatch, Duration), RenderError> {
        let start = Instant::now();
        let batch = self
            .receiver
            .recv()
            .map_err(|_| RenderError::Gpu("the render thread stopped".into()))??;
        Ok((batch, start.elapsed()))
    }
}

fn produce(
    source: DataSource,
    gpu: Option<GpuContext>,
    start: u64,
    sender: SyncSender<Result<HostBatch, RenderError>>,
    stop: Arc<AtomicBool>,
) {
    let renderer = match BatchRenderer::new(&source, gpu) {
        Ok(renderer) => renderer,
        Err(e) => {
            let _ = sender.send(Err(e));
            return;
        }
    };
    for step in start.. {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let batch = renderer.render(step, plan_batch(&source, step));
        let failed = batch.is_err();
        if sender.send(batch).is_err() || failed {
            return;
        }
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Keep draining the queue so a producer blocked on it sees the stop flag, until it ends.
        if let Some(worker) = self.worker.take() {
            while !worker.is_finished() {
                while self.receiver.try_recv().is_ok() {}
                std::thread::sleep(Duration::from_millis(1));
            }
            let _ = worker.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source(with_partner: bool) -> DataSource {
        DataSource {
            objects: Arc::new(MeshLibrary::procedural(
                crate::mesh::procedural::Category::Can,
                [0, 15],
                [2000, 2032],
                [1000, 1050],
            )),
            split: Split::Train,
            ranges: ViewpointRanges::default(),
            batch_size: 64,
            with_partner,
            seed: 5,
            msaa: 1,
        }
    }

    #[test]
    fn plans_depend_only_on_seed_and_step() {
        let s = source(true);
        assert_eq!(plan_batch(&s, 3), plan_batch(&s, 3));
        assert_ne!(plan_batch(&s, 3), plan_batch(&s, 4));
        let other = DataSource {
            seed: 6,
            ..s.clone()
        };
        assert_ne!(plan_batch(&s, 3), plan_batch(&other, 3));
    }

    #[test]
    fn plans_stay_in_the_split_and_partners_differ() {
        let s = source(true);
        for step in 0..20 {
            for plan in plan_batch(&s, step) {
                assert!((0..15).contains(&plan.instance));
                let partner = plan.partner.unwrap();
                assert!((0..15).contains(&partner));
                assert_ne!(partner, plan.instance);
                for v in [plan.first, plan.next] {
                    assert!((-15.0..=75.0).contains(&v.elevation));
                    assert!((1.5..=1.7).contains(&v.radius));
                }
            }
        }
        assert!(
            plan_batch(&source(false), 0)
                .iter()
                .all(|p| p.partner.is_none())
        );
    }
}
