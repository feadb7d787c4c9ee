//! In-process measurements for docs/benchmarks.md (scripts/benchmarks.sh runs it):
//! - the sampler's time for one request vs the "model floor": the same batched EMA forward
//!   (with autograd), online forward and backward calls, timed alone, each sampler run followed
//!   by a floor run (the reported ratio is the median of the pairs' ratios);
//! - the in-process plan time of a request, the reference point for gRPC overhead (alone with
//!   `--plans-only`, for rounds interleaved with gRPC and Python runs).
//! Prints one JSON object.

use std::time::Instant;

use clap::Parser;
use cvp_planner::observation::{decode_image, to_pixels, ImageLimits, Observation};
use cvp_planner::{Bundle, MessagePassing, Method, PlanSpec, Sampler};
use tch::{Kind, Tensor};

#[derive(Parser)]
struct Args {
    #[arg(long, default_value_os_t = cvp_server::config::default_bundle())]
    bundle: std::path::PathBuf,
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value_t = 5)]
    factors: usize,
    #[arg(long, default_value_t = 50)]
    steps: usize,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    #[arg(long)]
    threads: Option<i32>,
    /// Also time this many identical requests stepped together in one batch.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Start and goal images (PNG/JPEG): the in-process plan then decodes and encodes them, as
    /// the server does for an image request. Without them, constant latents are used.
    #[arg(long, requires = "goal")]
    start: Option<std::path::PathBuf>,
    #[arg(long, requires = "start")]
    goal: Option<std::path::PathBuf>,
    /// Only time `repeats` in-process plans (no floor, batch or invariance runs).
    #[arg(long)]
    plans_only: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    cvp_planner::configure_cpu_reproducibility();
    let a = Args::parse();
    if let Some(n) = a.threads {
        tch::set_num_threads(n);
    }
    let device = cvp_planner::parse_device(&a.device)?;
    let sampler = Sampler::new(Bundle::load(&a.bundle, device)?);
    let shape = sampler.bundle.latent_shape();
    let numel: i64 = shape.iter().product();
    let images = match (&a.start, &a.goal) {
        (Some(s), Some(g)) => Some((std::fs::read(s)?, std::fs::read(g)?)),
        _ => None,
    };
    // The request's observations, decoded from the image bytes each time (part of a plan).
    let observe = || -> anyhow::Result<(Observation, Observation)> {
        let Some((s, g)) = &images else {
            return Ok((
                Observation::Latent(vec![-0.5; numel as usize]),
                Observation::Latent(vec![0.5; numel as usize]),
            ));
        };
        let tok = sampler
            .bundle
            .tokenizer
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("--start/--goal need a bundle with a tokenizer"))?;
        let limits = ImageLimits {
            max_pixels: u64::MAX,
            max_bytes: u64::MAX,
        };
        let pixels = |field, bytes: &[u8]| -> anyhow::Result<Observation> {
            let img = decode_image(field, bytes, limits)?;
            Ok(to_pixels(&img, tok.input_height, tok.input_width))
        };
        Ok((pixels("start", s)?, pixels("goal", g)?))
    };
    let (start, goal) = observe()?;
    let spec = PlanSpec {
        method: Method::Compositional(MessagePassing::SyncAsync),
        factors: a.factors,
        sampling_steps: a.steps,
        guidance_weight: 0.6,
        discount: 0.6,
        seed: 1,
    };
    sampler.plan(spec.clone(), &start, &goal, false)?; // warm-up
    if a.plans_only {
        // In-process plans as the server runs them: image decode, encode, steps, inverse dynamics.
        let timed_plan = || -> anyhow::Result<f64> {
            let t0 = Instant::now();
            let (start, goal) = observe()?;
            sampler.plan(spec.clone(), &start, &goal, false)?;
            Ok(t0.elapsed().as_secs_f64())
        };
        let times = (0..a.repeats)
            .map(|_| timed_plan())
            .collect::<anyhow::Result<Vec<_>>>()?;
        println!(
            "{}",
            serde_json::json!({"repeats": a.repeats, "in_process_plan_seconds": median(times)})
        );
        return Ok(());
    }

    // Model floor: the same batched calls with nothing around them.
    let t = sampler.bundle.clip_frames() as i64;
    let x = Tensor::randn(
        [a.factors as i64, t, shape[0], shape[1], shape[2]],
        (Kind::Float, device),
    );
    let ts = Tensor::full([a.factors as i64], 250i64, (Kind::Int64, device));
    let floor_run = || -> anyhow::Result<f64> {
        let t0 = Instant::now();
        for _ in 0..a.steps {
            let xi = x.detach().set_requires_grad(true);
            let x0 = sampler.bundle.ema.run(&[&xi, &ts])?;
            if let Some(online) = &sampler.bundle.online {
                let _ = tch::no_grad(|| online.run(&[&xi, &ts]))?;
            }
            let g = Tensor::run_backward(&[&x0.sum(Kind::Float)], &[&xi], false, false);
            let _ = g[0].sum(Kind::Float).double_value(&[]); // sync, as the sampler does per step
        }
        Ok(t0.elapsed().as_secs_f64())
    };

    // Full sampler (encode + steps + inverse dynamics), the in-process plan time, each repeat
    // followed by a floor run so that every ratio compares neighbours in time.
    let (mut plan_s, mut steps_s, mut floor_s, mut ratios) = (vec![], vec![], vec![], vec![]);
    let mut alone = None;
    let mut outside_model_s = vec![];
    for _ in 0..a.repeats {
        let t0 = Instant::now();
        let (start, goal) = observe()?;
        let mut latents = sampler.encode(&[&start, &goal])?.into_iter();
        let mut state = sampler.start(
            spec.clone(),
            latents.next().unwrap(),
            latents.next().unwrap(),
        );
        let ts = Instant::now();
        let mut model = 0.0;
        while !state.is_done() {
            let (mut reports, t) = sampler.step(&mut [&mut state])?;
            reports.pop().unwrap()?;
            model += (t.ema_forward + t.online_forward + t.backward).as_secs_f64();
        }
        let steps = ts.elapsed().as_secs_f64();
        outside_model_s.push((steps - model) / a.steps as f64);
        alone = sampler.finish(&[&state], &[false])?.pop();
        plan_s.push(t0.elapsed().as_secs_f64());
        let floor = floor_run()?;
        steps_s.push(steps);
        floor_s.push(floor);
        ratios.push(steps / floor);
    }

    // Batched: `batch` requests stepped together (different seeds), in-process.
    let t0 = Instant::now();
    let mut states: Vec<_> = (0..a.batch)
        .map(|i| {
            let mut latents = sampler.encode(&[&start, &goal]).unwrap().into_iter();
            let spec = PlanSpec {
                seed: i as u64,
                ..spec.clone()
            };
            sampler.start(spec, latents.next().unwrap(), latents.next().unwrap())
        })
        .collect();
    while !states[0].is_done() {
        let mut refs: Vec<_> = states.iter_mut().collect();
        for r in sampler.step(&mut refs)?.0 {
            r?;
        }
    }
    let finished = sampler.finish(&states.iter().collect::<Vec<_>>(), &vec![false; a.batch])?;
    let batched = t0.elapsed().as_secs_f64();
    // Batch invariance: the request with the alone run's seed, planned beside the others.
    let invariance = match (alone, finished.get(spec.seed as usize)) {
        (Some(alone), Some(beside)) => {
            let (x, y) = (&alone.latent_plan, &beside.latent_plan);
            f64::try_from((x - y).norm())? / f64::try_from(x.norm())?.max(1e-12)
        }
        _ => f64::NAN,
    };

    let (plan, steps, floor) = (median(plan_s), median(steps_s), median(floor_s));
    let ratio = median(ratios);
    let outside_model = median(outside_model_s);
    println!(
        "{}",
        serde_json::json!({
            "bundle": a.bundle.display().to_string(), "device": a.device, "factors": a.factors, "steps": a.steps,
            "repeats": a.repeats, "in_process_plan_seconds": plan, "sampler_steps_seconds": steps,
            "model_floor_seconds": floor, "sampler_over_floor": ratio,
            "batch": a.batch, "batched_plans_seconds": batched, "batched_speedup": plan * a.batch as f64 / batched,
            "batch_invariance_relative_difference": invariance,
            "sampler_outside_model_seconds_per_step": outside_model,
        })
    );
    Ok(())
}
