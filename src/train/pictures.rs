//! The pictures a run leaves for people: `recon.png` (test inputs, reconstructions, true next
//! views and one-step predictions) and `curves.png` (loss terms and multiplier over steps).

use anyhow::Result;
use burn::prelude::*;
use image::RgbImage;

use super::StepMetrics;
use crate::camera::{POSE_LEN, Viewpoint, ViewpointSampler};
use crate::config::TrainConfig;
use crate::data::open_renderer;
use crate::mesh::library::{MeshLibrary, Split};
use crate::model::GenerativeModel;
use crate::plot::{Chart, PALETTE, Series, chart_grid};
use crate::render::{GpuContext, ImageBatch, View, contact_sheet};

/// A sheet of `count` test samples, one per column: the input view, its reconstruction, the true
/// next view and the one-step prediction of it, row by row.
pub fn reconstruction_sheet<M: GenerativeModel>(
    model: &M,
    config: &TrainConfig,
    objects: &MeshLibrary,
    device: &Device,
    gpu: Option<GpuContext>,
    count: usize,
) -> Result<RgbImage> {
    let renderer = open_renderer(config.data.msaa, gpu)?;
    // Unseen validation objects; a run on meshes on disk has none, and shows training objects.
    let split = if objects.is_empty(Split::Validation) {
        Split::Train
    } else {
        Split::Validation
    };
    let [lo, hi] = objects.ids(split);
    let ids: Vec<u64> = (0..count as u64).map(|i| lo + i % (hi - lo)).collect();
    let meshes = ids
        .iter()
        .map(|&id| renderer.upload(&objects.mesh(split, id)))
        .collect::<Result<Vec<_>, _>>()?;
    // Fresh test poses, not the training stream.
    let mut sampler =
        ViewpointSampler::new(config.data.viewpoint_ranges(), config.seed ^ 0x7465_7374)?;
    let viewpoints: Vec<(Viewpoint, Viewpoint)> = (0..count)
        .map(|_| (sampler.sample(), sampler.sample()))
        .collect();
    let views: Vec<View<'_>> = [false, true]
        .iter()
        .flat_map(|&next| {
            meshes
                .iter()
                .zip(&viewpoints)
                .map(move |(mesh, (a, b))| View {
                    mesh,
                    pose: if next { b.pose() } else { a.pose() },
                })
        })
        .collect();
    let rendered = renderer.render(&views)?.into_vec();
    let half = rendered.len() / 2;
    let tensor = |data: &[f32]| {
        Tensor::<4>::from_data(TensorData::new(data.to_vec(), [count, 3, 120, 120]), device)
    };
    let vectors = |rows: Vec<[f32; POSE_LEN]>| {
        Tensor::<2>::from_data(TensorData::new(rows.concat(), [count, POSE_LEN]), device)
    };
    let first = tensor(&rendered[..half]);
    let first_poses = vectors(
        viewpoints
            .iter()
            .map(|(a, _)| a.pose().to_array())
            .collect(),
    );
    let next_poses = vectors(
        viewpoints
            .iter()
            .map(|(_, b)| b.pose().to_array())
            .collect(),
    );
    let actions = vectors(
        viewpoints
            .iter()
            .map(|(a, b)| a.pose().action_to(&b.pose()).to_array())
            .collect(),
    );
    let reconstructed = model.reconstruct(first.clone(), first_poses);
    let predicted = model.predict(first, actions, next_poses);
    let to_batch = |t: Tensor<4>| -> Result<ImageBatch> {
        let values: Vec<f32> = t
            .into_data()
            .try_into_vec()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        Ok(ImageBatch::from_planar(values)?)
    };
    let rows = [
        ImageBatch::from_planar(rendered[..half].to_vec())?,
        to_batch(reconstructed)?,
        ImageBatch::from_planar(rendered[half..].to_vec())?,
        to_batch(predicted)?,
    ];
    let tiles: Vec<RgbImage> = rows
        .iter()
        .flat_map(|batch| (0..count).map(|i| batch.to_image(i)))
        .collect();
    Ok(contact_sheet(&tiles, count))
}

/// Panels over steps: loss, pixel MSE (reconstruction, prediction and, where evaluated, the
/// held-out batch's), KL terms, multiplier and, when it changes, the learning rate.
pub fn curves_chart(records: &[StepMetrics]) -> RgbImage {
    let optional = |label: &str, color: usize, value: fn(&StepMetrics) -> Option<f64>| Series {
        label: label.into(),
        color: PALETTE[color],
        points: records
            .iter()
            .filter_map(|m| value(m).map(|v| (m.step as f64, v)))
            .collect(),
    };
    let series = |label: &str, color: usize, value: fn(&StepMetrics) -> f64| Series {
        label: label.into(),
        color: PALETTE[color],
        points: records.iter().map(|m| (m.step as f64, value(m))).collect(),
    };
    let mut mse = vec![
        series("recon", 0, |m| m.recon_mse),
        series("pred", 1, |m| m.pred_mse),
    ];
    let held_out = optional("held-out", 2, |m| m.held_out_mse);
    if !held_out.points.is_empty() {
        mse.push(held_out);
    }
    let mut charts = vec![
        Chart {
            title: "loss".into(),
            series: vec![series("loss", 0, |m| m.loss)],
            log_y: false,
        },
        Chart {
            title: "pixel mse".into(),
            series: mse,
            log_y: true,
        },
        Chart {
            title: "kl".into(),
            series: vec![
                series("prior", 0, |m| m.kl_prior),
                series("transition", 1, |m| m.kl_transition),
            ],
            log_y: false,
        },
        Chart {
            title: "lambda".into(),
            series: vec![series("lambda", 2, |m| m.lambda)],
            log_y: true,
        },
    ];
    // A constant rate says nothing a panel would show; a schedule does.
    let rate = optional("learning rate", 3, |m| m.learning_rate);
    if rate.points.windows(2).any(|w| w[0].1 != w[1].1) {
        charts.push(Chart {
            title: "learning rate".into(),
            series: vec![rate],
            log_y: false,
        });
    }
    chart_grid(&charts, 2)
}
