use super::*;
use crate::camera::ViewpointSampler;
use crate::mesh::procedural::Category;
use crate::model::Noise;

fn random_views(n: usize, seed: u64, device: &Device) -> ImageBatch {
    let values = burn::tensor::activation::sigmoid(
        Noise::for_step(seed, 0, device).standard_normal(n, VIEW_LEN),
    );
    ImageBatch::from_planar(host(values).unwrap()).unwrap()
}

fn agent(kind: ModelKind) -> Agent {
    Agent::untrained(
        kind,
        TrainConfig::for_category(Category::Can),
        3,
        &Device::flex(),
    )
}

fn gaussian(mean: Vec<f32>, log_var: Vec<f32>, rows: usize) -> Gaussian {
    let device = Device::flex();
    let dim = mean.len() / rows;
    Gaussian {
        mean: Tensor::from_data(TensorData::new(mean, [rows, dim]), &device),
        log_var: Tensor::from_data(TensorData::new(log_var, [rows, dim]), &device),
    }
}

#[test]
fn the_candidate_whose_predicted_pose_is_the_preferred_one_has_the_lowest_efe() {
    // A hand-built VAEsp case (2 shape + 2 pose columns): the preferred pose is (1, −1). Candidate
    // 0 lands on it with a wrong shape; candidate 1 has the right shape but a pose one standard
    // deviation off; candidate 2 is off in both. Only the pose columns count, so 0 wins. The
    // predictions are certain (variance e^-30), so the expectation is the density at their means.
    let layout = LatentLayout::ShapePose { shape: 2, pose: 2 };
    let goal = gaussian(vec![0.5, 0.5, 1.0, -1.0], vec![0.0; 4], 1);
    let predicted = gaussian(
        vec![
            9.0, -9.0, 1.0, -1.0, //
            0.5, 0.5, 2.0, -1.0, //
            3.0, 3.0, 0.0, 0.0,
        ],
        vec![-30.0; 12],
        3,
    );
    let efe = latent_efe_of(&goal, &predicted, layout).unwrap();
    let floor = (2.0 * std::f32::consts::PI).ln(); // ½·2·ln 2π at the mean, unit variance
    assert!((efe[0] - floor).abs() < 1e-5, "{efe:?}");
    assert!((efe[1] - (floor + 0.5)).abs() < 1e-5, "{efe:?}");
    assert!(efe[2] > efe[1], "{efe:?}");
    // Over a single latent (VAE), the shape columns count too: candidate 1 then wins.
    let single = latent_efe_of(&goal, &predicted, LatentLayout::Single { dim: 4 }).unwrap();
    assert!(single[1] < single[0], "{single:?}");
}

#[test]
fn planning_over_ten_thousand_candidates_scores_every_one_and_picks_the_lowest() {
    for kind in [ModelKind::Vae, ModelKind::Vaesp] {
        let agent = agent(kind);
        let device = agent.device().clone();
        let views = random_views(2, 11, &device);
        let (observation, preferred) = (
            ImageBatch::from_planar(views.view(0).to_vec()).unwrap(),
            ImageBatch::from_planar(views.view(1).to_vec()).unwrap(),
        );
        let current = Viewpoint::new(30.0, 10.0, 1.6).unwrap().pose();
        let options = PlanOptions {
            candidates: 10_000,
            seed: 5,
            refine_rounds: CEM_ROUNDS,
            ..PlanOptions::default()
        };
        let plan = agent
            .plan(&observation, &current, &preferred, &options)
            .unwrap();
        assert_eq!(plan.efe.len(), 10_000);
        assert!(plan.efe.iter().all(|e| e.is_finite()));
        let (argmin, min) = plan
            .efe
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        assert_eq!(plan.chosen.index, argmin, "{kind}");
        assert_eq!(plan.chosen.efe, *min);
        assert!(plan.best.windows(2).all(|w| w[0].efe <= w[1].efe));
        // The first round is the paper's seeded uniform draw; the refinement rounds after it
        // score the rest of the budget.
        let uniform_round = 10_000 - CEM_ROUNDS * (10_000 / (CEM_ROUNDS + 1));
        let uniform = ViewpointSampler::new(agent.config().data.viewpoint_ranges(), 5)
            .unwrap()
            .sample_many(uniform_round);
        assert_eq!(&plan.candidates[..uniform_round], &uniform[..]);
        // Each batched score equals the candidate scored alone (anchored alike), from either
        // round, the last one included, and the action leads to the candidate's viewpoint.
        let candidates = &plan.candidates;
        let alone_options = PlanOptions {
            candidates: 1,
            refine_rounds: 0,
            ..options
        };
        for index in [0, 2_100, 4_321, 9_999] {
            let alone = agent
                .plan_seeded(
                    &observation,
                    &current,
                    &preferred,
                    &alone_options,
                    &candidates[index..=index],
                    &|| true,
                )
                .unwrap();
            let (batched, single) = (plan.efe[index], alone.chosen.efe);
            assert!(
                (batched - single).abs() <= 1e-4 * single.abs().max(1.0),
                "{kind} candidate {index}: {batched} batched, {single} alone"
            );
        }
        let reached = current.apply(&plan.chosen.action);
        assert!(reached.approx_eq(&plan.chosen.viewpoint.pose(), 1e-4));
        assert_eq!(plan.imagined.len(), 1);
    }
}

#[test]
fn the_gqn_plans_in_image_space_over_every_candidate() {
    // The shipped, trained GQN: image-space scoring compares each candidate's decoded view with
    // the preferred image.
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper/can-gqn");
    let agent = Agent::load(&shipped, &Device::flex()).unwrap();
    let device = agent.device().clone();
    let views = random_views(2, 12, &device);
    let observation = ImageBatch::from_planar(views.view(0).to_vec()).unwrap();
    let current = Viewpoint::new(0.0, 20.0, 1.6).unwrap().pose();
    let candidates = ViewpointSampler::new(ViewpointRanges::default(), 1)
        .unwrap()
        .sample_many(130);
    // The preferred image is the GQN's own decoded view at candidate 97: that candidate's
    // image-space EFE is the constant alone, below every other.
    let latent = agent.encode(&observation).unwrap()[0].mean.clone();
    let preferred = agent.decode(&[latent], &[candidates[97].pose()]).unwrap();
    let plan = agent
        .plan_over(
            &observation,
            &current,
            &preferred,
            &candidates,
            3,
            agent.criterion(),
        )
        .unwrap();
    assert_eq!(plan.efe.len(), 130);
    assert_eq!(plan.chosen.index, 97, "{:?}", &plan.best);
    let constant = 0.5 * VIEW_LEN as f32 * (2.0 * std::f32::consts::PI).ln();
    assert!(
        (plan.chosen.efe - constant).abs() < 0.5,
        "{} vs {constant}",
        plan.chosen.efe
    );
    assert!(plan.best[1].efe > plan.chosen.efe);
}

#[test]
fn the_latent_models_plan_in_image_space_on_request() {
    // The shipped, trained VAE and VAEsp, scored by the GQN's criterion: the preferred image is
    // the view the model imagines after candidate 41's action, so that candidate's image-space
    // EFE is the constant alone, below every other; their own criterion is unchanged.
    for kind in ["vae", "vaesp"] {
        let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(format!("models/paper/can-{kind}"));
        let agent = Agent::load(&shipped, &Device::flex()).unwrap();
        assert_eq!(agent.criterion(), Criterion::Latent);
        let views = random_views(1, 14, agent.device());
        let current = Viewpoint::new(10.0, 20.0, 1.6).unwrap().pose();
        let candidates = ViewpointSampler::new(ViewpointRanges::default(), 2)
            .unwrap()
            .sample_many(90);
        let now = agent.posterior(agent.images(&views));
        let target = Candidate {
            index: 41,
            viewpoint: candidates[41],
            action: current.action_to(&candidates[41].pose()),
            efe: 0.0,
        };
        let preferred = agent.imagine(&now, &target).unwrap();
        let plan = agent
            .plan_over(
                &views,
                &current,
                &preferred,
                &candidates,
                2,
                Criterion::Image,
            )
            .unwrap();
        assert_eq!(plan.chosen.index, 41, "{kind}: {:?}", &plan.best);
        let constant = 0.5 * VIEW_LEN as f32 * (2.0 * std::f32::consts::PI).ln();
        assert!(
            (plan.chosen.efe - constant).abs() < 0.5,
            "{kind}: {}",
            plan.chosen.efe
        );
        assert!(
            plan.best[1].efe > plan.chosen.efe + 1.0,
            "{kind}: {:?}",
            &plan.best
        );
    }
    let gqn = agent(ModelKind::Gqn);
    let views = random_views(2, 15, gqn.device());
    let one = ImageBatch::from_planar(views.view(0).to_vec()).unwrap();
    let pose = Viewpoint::new(0.0, 0.0, 1.6).unwrap().pose();
    let candidates = [Viewpoint::new(30.0, 0.0, 1.6).unwrap()];
    let error = gqn
        .plan_over(&one, &pose, &one, &candidates, 1, Criterion::Latent)
        .unwrap_err()
        .to_string();
    assert!(error.contains("image space"), "{error}");
}

#[test]
fn bad_plans_are_errors() {
    let agent = agent(ModelKind::Vae);
    let device = agent.device().clone();
    let two = random_views(2, 13, &device);
    let one = ImageBatch::from_planar(two.view(0).to_vec()).unwrap();
    let pose = Viewpoint::new(0.0, 0.0, 1.6).unwrap().pose();
    let zero = PlanOptions {
        candidates: 0,
        ..PlanOptions::default()
    };
    let err = agent
        .plan(&one, &pose, &one, &zero)
        .unwrap_err()
        .to_string();
    assert!(err.contains("candidates must be between 1"), "{err}");
    let err = agent
        .plan(&two, &pose, &one, &PlanOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("holds 2 views; expected one"), "{err}");
    for (options, expected) in [
        (
            PlanOptions {
                refine_rounds: 99,
                ..PlanOptions::default()
            },
            "refine rounds must be at most 16, got 99",
        ),
        (
            PlanOptions {
                samples: 1_000,
                ..PlanOptions::default()
            },
            "samples must be at most 256 per candidate, got 1000",
        ),
        (
            PlanOptions {
                anchor_width_deg: f32::NAN,
                ..PlanOptions::default()
            },
            "the anchor width must be between 0 and 180 degrees, got NaN",
        ),
    ] {
        let err = agent
            .plan(&one, &pose, &one, &options)
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{err}");
    }
}

#[test]
fn vaesp_prediction_keeps_the_shape_belief_and_moves_the_pose() {
    let agent = agent(ModelKind::Vaesp);
    let device = agent.device().clone();
    let view = random_views(1, 14, &device);
    let current = Viewpoint::new(10.0, 5.0, 1.6).unwrap().pose();
    let action = current.action_to(&Viewpoint::new(100.0, 40.0, 1.6).unwrap().pose());
    let posterior = agent.encode(&view).unwrap().remove(0);
    let prediction = agent.predict(&view, &current, &action).unwrap();
    let layout = agent.layout();
    let shape = layout.shape_columns().unwrap();
    assert_eq!(prediction.belief.part(shape.clone()), posterior.part(shape));
    let pose = layout.pose_columns();
    assert_ne!(prediction.belief.part(pose.clone()), posterior.part(pose));
    assert_eq!(prediction.image.len(), 1);
}

#[test]
fn sampled_efe_converges_to_the_closed_form_expectation() {
    // Two candidates over 2 shape + 2 pose columns: one confident, one unsure, at the same mean.
    // The closed form charges the unsure one ½ Σ σ̂²/σ² more; Monte Carlo with many latents agrees.
    let layout = LatentLayout::ShapePose { shape: 2, pose: 2 };
    let goal = gaussian(vec![0.0, 0.0, 1.0, -1.0], vec![0.0, 0.0, 0.5, -0.5], 1);
    let predicted = gaussian(
        vec![
            5.0, 5.0, 1.5, -0.5, //
            5.0, 5.0, 1.5, -0.5,
        ],
        vec![
            0.0, 0.0, -9.0, -9.0, //
            0.0, 0.0, 0.3, 0.7,
        ],
        2,
    );
    let closed = latent_efe_of(&goal, &predicted, layout).unwrap();
    let spread = 0.5 * ((0.3f32 - 0.5).exp() + (0.7f32 + 0.5).exp());
    assert!(
        (closed[1] - closed[0] - spread).abs() < 1e-3,
        "{closed:?}, expected a gap of {spread}"
    );
    let noise = Noise::for_step(7, 0, &Device::flex());
    let sampled = sampled_latent_efe_of(&goal, &predicted, layout, 256, noise).unwrap();
    for (s, c) in sampled.iter().zip(&closed) {
        assert!(
            (s - c).abs() < 0.1 * c.abs().max(1.0),
            "{sampled:?} vs {closed:?}"
        );
    }
    // An agent's plan draws its samples from the seed: the same options give the same EFE.
    let agent = agent(ModelKind::Vaesp);
    let views = random_views(2, 15, agent.device());
    let one = |i: usize| ImageBatch::from_planar(views.view(i).to_vec()).unwrap();
    let current = Viewpoint::new(0.0, 10.0, 1.6).unwrap().pose();
    let options = PlanOptions {
        candidates: 200,
        samples: 8,
        ..PlanOptions::default()
    };
    let a = agent.plan(&one(0), &current, &one(1), &options).unwrap();
    let b = agent.plan(&one(0), &current, &one(1), &options).unwrap();
    assert_eq!(a.efe, b.efe);
    let closed = agent
        .plan(
            &one(0),
            &current,
            &one(1),
            &PlanOptions {
                samples: 0,
                ..options
            },
        )
        .unwrap();
    assert_ne!(a.efe, closed.efe);
}

#[test]
fn a_gqn_plan_stops_between_batches_once_its_client_gives_up() {
    let agent = agent(ModelKind::Gqn);
    let device = Device::flex();
    let (one, preferred) = (random_views(1, 1, &device), random_views(1, 2, &device));
    let pose = Viewpoint::new(0.0, 30.0, 1.6).unwrap().pose();
    let options = PlanOptions::uniform(10 * GQN_PLAN_CHUNK, 0);
    let asked = std::cell::Cell::new(0);
    // The client is gone after the third batch: the plan ends there, with an error, not after
    // all ten.
    let err = agent
        .plan_while(&one, &pose, &preferred, &options, &|| {
            asked.set(asked.get() + 1);
            asked.get() <= 3
        })
        .unwrap_err()
        .to_string();
    assert_eq!(asked.get(), 4);
    assert!(
        err.contains(&format!("cancelled after {} of", 3 * GQN_PLAN_CHUNK)),
        "{err}"
    );
    // A client that waits gets the whole plan.
    let plan = agent
        .plan_while(&one, &pose, &preferred, &options, &|| true)
        .unwrap();
    assert_eq!(plan.efe.len(), 10 * GQN_PLAN_CHUNK);
}

#[test]
fn the_anchor_scores_staying_put_by_the_posterior_and_leaves_far_moves_as_predicted() {
    // An untrained VAEsp's transition is far off: its prediction for staying put is not the
    // observation's posterior. With the anchor, staying put is scored at the posterior's mean
    // (with the predicted width); the move to the opposite side (180°, weight e^-51.8) as the
    // transition predicts it; without the anchor both as predicted.
    let agent = agent(ModelKind::Vaesp);
    let views = random_views(2, 17, agent.device());
    let one = |i: usize| ImageBatch::from_planar(views.view(i).to_vec()).unwrap();
    let here = Viewpoint::new(20.0, 10.0, 1.6).unwrap();
    let opposite = Viewpoint::new(-160.0, -10.0, 1.6).unwrap();
    let plan = |anchor_width_deg: f32| {
        let options = PlanOptions {
            candidates: 2,
            anchor_width_deg,
            ..PlanOptions::default()
        };
        let seeds = [here, opposite];
        agent
            .plan_seeded(&one(0), &here.pose(), &one(1), &options, &seeds, &|| true)
            .unwrap()
    };
    let (anchored, plain) = (plan(DEFAULT_ANCHOR_WIDTH_DEG), plan(0.0));
    assert_eq!(anchored.candidates, [here, opposite]);

    let (now, goal) = agent.now_and_goal(&one(0), &one(1)).unwrap();
    let still = here.pose().action_to(&here.pose()).to_array();
    let staying = with_model!(agent, m => m.predict_belief(&now, agent.rows7(&[still]))).unwrap();
    let at_posterior = Gaussian {
        mean: now.mean.clone(),
        log_var: staying.log_var.clone(),
    };
    let expected = |belief: &Gaussian| latent_efe_of(&goal, belief, agent.layout()).unwrap()[0];
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-4 * a.abs().max(1.0);
    assert!(
        close(anchored.efe[0], expected(&at_posterior)),
        "{} vs {}",
        anchored.efe[0],
        expected(&at_posterior)
    );
    assert!(close(plain.efe[0], expected(&staying)));
    assert!(!close(anchored.efe[0], plain.efe[0]), "{:?}", plain.efe);
    assert!(close(anchored.efe[1], plain.efe[1]));
}

#[test]
fn anchor_weights_fall_with_the_angle_from_the_camera() {
    let here = Viewpoint::new(0.0, 0.0, 1.5).unwrap();
    let at = |azimuth: f32, radius: f32| Viewpoint::new(azimuth, 0.0, radius).unwrap();
    let poses = [at(0.0, 1.7), at(25.0, 1.6), at(90.0, 1.6)].map(|v| v.pose());
    let weights = Anchor::around(&here.pose(), &poses, 25.0).unwrap().weights;
    // The same direction farther away is still "here"; one width away weighs e^-1.
    assert!((weights[0] - 1.0).abs() < 1e-5, "{weights:?}");
    assert!((weights[1] - (-1.0f32).exp()).abs() < 1e-3, "{weights:?}");
    assert!(weights[2] < 1e-5, "{weights:?}");
    assert!(Anchor::around(&here.pose(), &[at(0.0, 1.6).pose()], 0.0).is_none());
}
