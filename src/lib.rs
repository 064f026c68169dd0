//! shapepose: renders 3D objects headlessly on the GPU, trains object-centric deep active inference
//! models on those renders, and serves them, reproducing Ferraro et al., "Disentangling Shape and
//! Pose for Object-Centric Deep Active Inference Models".
//!
//! The stages follow docs/design.md, data flowing one way:
//! [`mesh`] → [`render`] (with the conventions of [`camera`]) → [`model`] → [`data`] →
//! [`checkpoint`] → [`train`] → [`agent`] → [`eval`] → [`serve`], each importing only what lies
//! before it; [`config`] (a run's configuration) and [`telemetry`] (the Prometheus exposition the
//! trainer and the server share) sit below the stages that use them, [`plot`] (charts) below
//! the trainer, and [`progress`] (log lines with rate and ETA) below every stage. [`jobs`] holds
//! the command-line jobs built on them and [`bench`](mod@bench) their benchmarks.
//!
//! ```no_run
//! use shapepose::camera::{ViewpointRanges, ViewpointSampler, Viewpoint};
//! use shapepose::mesh::procedural::{instance, Category};
//! use shapepose::render::{RenderSettings, Renderer};
//!
//! let renderer = Renderer::new(RenderSettings::default())?;
//! let can = renderer.upload(&instance(Category::Can, 0))?;
//! let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), 42)?;
//! let poses: Vec<_> = sampler.sample_many(64).iter().map(Viewpoint::pose).collect();
//! let batch = renderer.render_poses(&can, &poses)?; // [64, 3, 120, 120] f32 in [0, 1]
//! assert_eq!(batch.as_slice().len(), 64 * 3 * 120 * 120);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

pub mod agent;
pub mod bench;
pub mod camera;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod data;
pub mod eval;
pub mod jobs;
pub mod mesh;
pub mod model;
pub mod plot;
pub mod progress;
pub mod render;
pub mod serve;
pub mod telemetry;
pub mod train;
