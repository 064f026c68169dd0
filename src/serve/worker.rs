//! One thread per served model: it owns the [`Agent`], takes jobs from a bounded queue (a full
//! queue is the server's back-pressure: 503, not unbounded memory) and encodes the images of
//! concurrent `encode` requests as one batch, which amortises the per-call cost of the network.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError};

use anyhow::{Result, anyhow};
use tokio::sync::oneshot;

use super::error::ApiError;
use super::metrics::ServiceMetrics;
use crate::agent::{Agent, Belief, Plan, PlanOptions, Prediction, ReachStep, Scene};
use crate::camera::{Action, Pose, Viewpoint};
use crate::render::{GpuMesh, ImageBatch, Renderer};

/// How a worker runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WorkerSettings {
    /// Jobs that may wait for one model before requests are refused with 503.
    pub queue: usize,
    /// The most `encode` requests answered by one batch (1: no batching).
    pub max_batch: usize,
}

impl Default for WorkerSettings {
    fn default() -> Self {
        Self {
            queue: 256,
            max_batch: 32,
        }
    }
}

/// The environment of a reach job: the shared renderer and the object on it.
pub struct ReachScene {
    /// The server's renderer.
    pub renderer: Arc<Renderer>,
    /// The object.
    pub mesh: Arc<GpuMesh>,
}

/// The work a model does for one request, with the channel its answer goes back on.
pub enum Job {
    /// The posterior of one image.
    Encode {
        /// The observation.
        image: ImageBatch,
        /// The answer.
        reply: oneshot::Sender<Result<Belief>>,
    },
    /// A one-step prediction.
    Predict {
        /// The observation.
        image: ImageBatch,
        /// Where it was taken.
        current: Pose,
        /// The camera's move.
        action: Action,
        /// The answer.
        reply: oneshot::Sender<Result<Prediction>>,
    },
    /// One planning step.
    Plan {
        /// The observation.
        image: ImageBatch,
        /// The preferred view.
        preferred: ImageBatch,
        /// Where the observation was taken.
        current: Pose,
        /// Candidates and seed.
        options: PlanOptions,
        /// The answer.
        reply: oneshot::Sender<Result<Plan>>,
    },
    /// The view one latent draws.
    Decode {
        /// The latent (the layout's length).
        latent: Vec<f32>,
        /// The camera pose (the GQN's; the others ignore it).
        pose: Pose,
        /// The answer.
        reply: oneshot::Sender<Result<ImageBatch>>,
    },
    /// A closed-loop reach in the renderer.
    Reach {
        /// The object and renderer.
        scene: ReachScene,
        /// The first viewpoint.
        start: Viewpoint,
        /// The preferred view.
        preferred: ImageBatch,
        /// Steps of the loop.
        steps: usize,
        /// Candidates and seed of each plan.
        options: PlanOptions,
        /// The answer.
        reply: oneshot::Sender<Result<Vec<ReachStep>>>,
    },
}

/// The queue into one model's thread; the thread ends once every handle is dropped and its
/// queue is drained, so a replaced model finishes the requests it already took.
pub struct ModelWorker {
    sender: SyncSender<Job>,
}

impl ModelWorker {
    /// Starts the thread that owns `agent`, named after `name` (e.g. `can-vaesp`).
    pub fn spawn(
        agent: Agent,
        name: &str,
        settings: WorkerSettings,
        metrics: Arc<ServiceMetrics>,
    ) -> std::io::Result<Self> {
        let (sender, receiver) = std::sync::mpsc::sync_channel(settings.queue.max(1));
        let label = name.to_string();
        std::thread::Builder::new()
            .name(format!("model-{name}"))
            .spawn(move || serve_jobs(agent, receiver, settings, &metrics, &label))?;
        Ok(Self { sender })
    }

    /// Queues the job `make` builds around a reply channel and waits for its answer: 503
    /// `overloaded` when the queue is full, 500 when the model fails.
    pub async fn ask<T>(
        &self,
        make: impl FnOnce(oneshot::Sender<Result<T>>) -> Job,
    ) -> Result<T, ApiError> {
        let (reply, answer) = oneshot::channel();
        self.submit(make(reply))?;
        answer
            .await
            .map_err(|_| ApiError::internal("the model's worker dropped the request"))?
            .map_err(|e| ApiError::internal(format!("{e:#}")))
    }

    /// Queues `job`; a full queue is 503 `overloaded`.
    fn submit(&self, job: Job) -> Result<(), ApiError> {
        self.sender.try_send(job).map_err(|e| match e {
            TrySendError::Full(_) => {
                ApiError::overloaded("this model's queue is full; retry shortly")
            }
            TrySendError::Disconnected(_) => ApiError::internal("this model's worker has stopped"),
        })
    }
}

fn serve_jobs(
    agent: Agent,
    receiver: Receiver<Job>,
    settings: WorkerSettings,
    metrics: &ServiceMetrics,
    name: &str,
) {
    let mut next: Option<Job> = None;
    loop {
        let job = match next.take() {
            Some(job) => job,
            None => match receiver.recv() {
                Ok(job) => job,
                Err(_) => return,
            },
        };
        match job {
            Job::Encode { image, reply } => {
                let mut batch = vec![(image, reply)];
                while batch.len() < settings.max_batch {
                    match receiver.try_recv() {
                        Ok(Job::Encode { image, reply }) => batch.push((image, reply)),
                        Ok(other) => {
                            next = Some(other);
                            break;
                        }
                        Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
                    }
                }
                // Requests whose clients gave up (timeout, disconnect) are not computed.
                batch.retain(|(_, reply)| !reply.is_closed());
                if batch.is_empty() {
                    continue;
                }
                metrics.observe_batch(name, batch.len());
                encode_batch(&agent, batch);
            }
            Job::Predict {
                image,
                current,
                action,
                reply,
            } => answer(reply, |_| agent.predict(&image, &current, &action)),
            Job::Decode {
                latent,
                pose,
                reply,
            } => answer(reply, |_| agent.decode(&[latent], &[pose])),
            Job::Plan {
                image,
                preferred,
                current,
                options,
                reply,
            } => answer(reply, |reply| {
                // Checked between batches of the GQN's image-space scoring: a plan whose client
                // gave up stops early instead of keeping the model busy.
                agent.plan_while(&image, &current, &preferred, &options, &|| {
                    !reply.is_closed()
                })
            }),
            Job::Reach {
                scene,
                start,
                preferred,
                steps,
                options,
                reply,
            } => {
                let scene = Scene {
                    renderer: &scene.renderer,
                    mesh: &scene.mesh,
                };
                // Checked between steps too: a client that gave up stops the reach early.
                answer(reply, |reply| {
                    agent.reach_while(&scene, start, &preferred, steps, &options, || {
                        !reply.is_closed()
                    })
                });
            }
        }
    }
}

/// Sends `work`'s result, unless the client is gone; a panic becomes an error answer. `work` gets
/// the reply channel to ask whether the client is still waiting.
fn answer<T>(
    reply: oneshot::Sender<Result<T>>,
    work: impl FnOnce(&oneshot::Sender<Result<T>>) -> Result<T>,
) {
    if reply.is_closed() {
        return;
    }
    let result = caught(|| work(&reply));
    let _ = reply.send(result);
}

fn caught<T>(work: impl FnOnce() -> Result<T>) -> Result<T> {
    std::panic::catch_unwind(AssertUnwindSafe(work))
        .unwrap_or_else(|_| Err(anyhow!("the model panicked on this request")))
}

/// Encodes the images of several requests as one batch and answers each.
fn encode_batch(agent: &Agent, batch: Vec<(ImageBatch, oneshot::Sender<Result<Belief>>)>) {
    let planar: Vec<f32> = batch
        .iter()
        .flat_map(|(image, _)| image.as_slice().iter().copied())
        .collect();
    let result = caught(|| {
        let images = ImageBatch::from_planar(planar)?;
        agent.encode(&images)
    });
    match result {
        Ok(beliefs) => {
            for ((_, reply), belief) in batch.into_iter().zip(beliefs) {
                let _ = reply.send(Ok(belief));
            }
        }
        Err(e) => {
            let message = format!("{e:#}");
            for (_, reply) in batch {
                let _ = reply.send(Err(anyhow!("{message}")));
            }
        }
    }
}
