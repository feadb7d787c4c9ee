//! In-process measurements for docs/benchmarks.md (scripts/benchmarks.sh runs it):
//! - the sampler's time for one request vs the "model floor": the same batched EMA forward
//!   (with autograd), online forward (overlapped as the sampler runs it) and backward calls,
//!   timed alone, one floor step after each of the sampler's steps (the reported ratio is the
//!   median over plans of the sampler's steps over their floor steps);
//! - the in-process plan time of a request, the reference point for gRPC overhead;
//! - with `--grpc URL`, (c) and (d) at concurrency 1 from interleaved rounds: each round runs one
//!   in-process plan, two plans through the server over gRPC (a tonic client on loopback TCP,
//!   reading every streamed event: with the default Progress after every step, and with
//!   `progress_every = 0`) and, with `--reference`, one plan of the Python reference sampler (a
//!   child process in `--serve` mode), so that the machine's drift (seconds apart) cancels in each
//!   round's ratios. Each plan starts 50 ms after the previous one ended, when that process's
//!   OpenMP threads have stopped spinning (libgomp's idle threads spin a few ms), and
//!   round r runs the sides in the r-th of all their orders, so that each side follows each other
//!   one equally often.
//!
//! - with `--compare-busy`, the plan idle and beside 1 and 2 other processes that each spin on
//!   a core (children of this binary, `--busy-loop`), in interleaved rounds of one process, so
//!   that neither the host's drift nor a process's own speed (memory layout, placement) lands on
//!   one side of a ratio only (scripts/bench-contention.sh).
//!
//! Prints one JSON object.

use std::time::Instant;

use clap::Parser;
use cvp_planner::observation::{decode_image, to_pixels, ImageLimits, Observation};
use cvp_planner::{Bundle, Execution, MessagePassing, Method, PlanSpec, Sampler};
use cvp_proto as pb;
use cvp_server::engine::configure_threads;
use itertools::Itertools;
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
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    repeats: u64,
    #[arg(long)]
    threads: Option<i32>,
    /// As the server's `--overlap-max-factors`.
    #[arg(long)]
    overlap_max_factors: Option<usize>,
    /// Also time this many identical requests stepped together in one batch.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Start and goal images (PNG/JPEG): the in-process plan then decodes and encodes them, as
    /// the server does for an image request. Without them, constant latents are used.
    #[arg(long, requires = "goal")]
    start: Option<std::path::PathBuf>,
    #[arg(long, requires = "start")]
    goal: Option<std::path::PathBuf>,
    /// A running cvp-server (same bundle): time `repeats` interleaved rounds of in-process,
    /// gRPC and (with `--reference`) Python plans, and nothing else. Needs --start/--goal.
    #[arg(long, requires_all = ["start", "goal"])]
    grpc: Option<String>,
    /// The Python reference's command line (whitespace-separated; `--serve` is appended): it
    /// must print `ready`, then one plan's seconds for each line it reads.
    #[arg(long, requires = "grpc")]
    reference: Option<String>,
    /// With `--reference`, also this many interleaved rounds of `burst` gRPC plans at once
    /// (the default request) vs as many Python plans back to back: throughput side by side.
    #[arg(long, default_value_t = 0, requires = "reference")]
    burst_rounds: usize,
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..))]
    burst: u64,
    /// Time `repeats` interleaved rounds of one request and of `batch` requests, each with the
    /// denoisers overlapped whatever the factors and one after the other (`--overlap-max-factors`
    /// huge / 0), and nothing else.
    #[arg(long, conflicts_with = "grpc")]
    compare_overlap: bool,
    /// As the server's `--execution`.
    #[arg(long, default_value = "replay-exact")]
    execution: Execution,
    /// As the server's `--replay-block-factors`.
    #[arg(long, default_value_t = cvp_server::config::DEFAULT_REPLAY_BLOCK_FACTORS)]
    replay_block_factors: usize,
    /// Time `repeats` interleaved rounds of one request and of `batch` requests in replay-exact
    /// and in fast execution, and report both executions' alone-vs-batched relative difference.
    #[arg(long, conflicts_with_all = ["grpc", "compare_overlap"])]
    compare_execution: bool,
    /// Time `repeats` interleaved rounds of `batch` requests (in `--execution`) idle and beside
    /// 1 and 2 busy processes, and nothing else.
    #[arg(long, conflicts_with_all = ["grpc", "compare_overlap", "compare_execution"])]
    compare_busy: bool,
    /// Spin on a core until killed (the busy processes of `--compare-busy`).
    #[arg(long, hide = true)]
    busy_loop: bool,
}

/// `n` child processes of this binary that each spin on a core until dropped.
struct BusyProcesses(Vec<std::process::Child>);

impl BusyProcesses {
    fn start(n: usize) -> anyhow::Result<Self> {
        let exe = std::env::current_exe()?;
        let children = (0..n)
            .map(|_| std::process::Command::new(&exe).arg("--busy-loop").spawn())
            .collect::<std::io::Result<Vec<_>>>()?;
        // Until the scheduler has seen them run; with none (idle) too, so that every side of a
        // round starts its plan after the same wait.
        std::thread::sleep(std::time::Duration::from_millis(500));
        Ok(Self(children))
    }
}

impl Drop for BusyProcesses {
    fn drop(&mut self) {
        for child in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Rounds of `batch` requests idle and beside 1 and 2 busy processes, the three in the r-th of
/// their orders: each round's contended over idle seconds, and their medians.
fn compare_busy(sampler: &mut Sampler, w: Workload, a: &Args) -> anyhow::Result<serde_json::Value> {
    let plan = (a.overlap_max_factors, a.execution, a.replay_block_factors);
    let one = |busy: usize| -> anyhow::Result<f64> {
        let _busy = BusyProcesses::start(busy)?;
        timed_side(sampler, plan, w, a.batch)
    };
    let rounds = interleave(3, a.repeats as usize, one)?;
    let (col, ratio) = (column_median(&rounds), ratio_median(&rounds));
    Ok(serde_json::json!({
        "batch": a.batch, "execution": a.execution.label(),
        "threads": sampler.thread_plan().map(|p| p.threads),
        "rounds": rounds.iter().map(|t| serde_json::json!({
            "idle": t[0], "busy1": t[1], "busy2": t[2],
        })).collect::<Vec<_>>(),
        "idle_seconds": col(0), "busy1_seconds": col(1), "busy2_seconds": col(2),
        "busy1_over_idle": ratio(1, 0), "busy2_over_idle": ratio(2, 0),
    }))
}

/// The request that the comparisons time: its options and observations.
#[derive(Clone, Copy)]
struct Workload<'a> {
    spec: &'a PlanSpec,
    start: &'a Observation,
    goal: &'a Observation,
}

/// `n` requests (seeds 0..n) encoded, stepped together and finished: seconds and the plans.
fn batched_plans(
    sampler: &Sampler,
    w: Workload,
    n: usize,
) -> anyhow::Result<(f64, Vec<cvp_planner::FinishedPlan>)> {
    let t0 = Instant::now();
    let mut states = Vec::with_capacity(n);
    for i in 0..n {
        let mut latents = sampler.encode(&[w.start, w.goal])?.into_iter();
        let spec = PlanSpec {
            seed: i as u64,
            ..w.spec.clone()
        };
        states.push(sampler.start(spec, latents.next().unwrap(), latents.next().unwrap())?);
    }
    while !states[0].is_done() {
        let mut refs: Vec<_> = states.iter_mut().collect();
        for r in sampler.step(&mut refs)?.0 {
            r?;
        }
    }
    let finished = sampler.finish(&states.iter().collect::<Vec<_>>(), &vec![false; n])?;
    Ok((t0.elapsed().as_secs_f64(), finished))
}

/// One side of a comparison: hands `sampler` the thread plan (its thread count kept; the
/// overlap, execution and blocks given), warms its new threads with a 2-step plan of `n`
/// requests, waits for the last plan's spinning threads to stop, then times `n` requests.
fn timed_side(
    sampler: &mut Sampler,
    (overlap, execution, block): (Option<usize>, Execution, usize),
    w: Workload,
    n: usize,
) -> anyhow::Result<f64> {
    let threads = sampler.thread_plan().map(|p| p.threads);
    configure_threads(sampler, threads, overlap, execution, block);
    let short = PlanSpec {
        sampling_steps: 2,
        ..w.spec.clone()
    };
    batched_plans(sampler, Workload { spec: &short, ..w }, n)?;
    std::thread::sleep(std::time::Duration::from_millis(50));
    Ok(batched_plans(sampler, w, n)?.0)
}

/// Rounds of {one request, `batch` requests} x {overlapped, sequential denoisers}, the four in
/// the r-th of their orders; the medians of the rounds' overlapped / sequential ratios.
fn compare_overlap(
    sampler: &mut Sampler,
    w: Workload,
    a: &Args,
) -> anyhow::Result<serde_json::Value> {
    let sides = [(usize::MAX, 1), (0, 1), (usize::MAX, a.batch), (0, a.batch)];
    let one = |side: usize| -> anyhow::Result<f64> {
        let (overlap, n) = sides[side];
        let plan = (Some(overlap), Execution::Fast, 0);
        timed_side(sampler, plan, w, n)
    };
    let rounds = interleave(sides.len(), a.repeats as usize, one)?;
    let (col, ratio) = (column_median(&rounds), ratio_median(&rounds));
    Ok(serde_json::json!({
        "batch": a.batch,
        "rounds": rounds.iter().map(|t| serde_json::json!({
            "overlapped": t[0], "sequential": t[1], "overlapped_batch": t[2], "sequential_batch": t[3],
        })).collect::<Vec<_>>(),
        "overlapped_seconds": col(0), "sequential_seconds": col(1),
        "overlapped_batch_seconds": col(2), "sequential_batch_seconds": col(3),
        "overlapped_over_sequential": ratio(0, 1),
        "overlapped_over_sequential_batch": ratio(2, 3),
    }))
}

/// Relative difference `||x - y|| / ||x||` of two latent plans.
fn relative_difference(x: &Tensor, y: &Tensor) -> anyhow::Result<f64> {
    Ok(f64::try_from((x - y).norm())? / f64::try_from(x.norm())?.max(1e-12))
}

/// Rounds of {one request, `batch` requests} x {replay-exact, fast}, the four in the r-th of
/// their orders: the medians of the rounds' ratios, and in each execution the relative
/// difference of the seed-0 plan alone and beside `batch - 1` others.
fn compare_execution(
    sampler: &mut Sampler,
    w: Workload,
    a: &Args,
) -> anyhow::Result<serde_json::Value> {
    let threads = sampler.thread_plan().map(|p| p.threads);
    let executions = [Execution::ReplayExact, Execution::Fast];
    let sides = [(0, 1), (1, 1), (0, a.batch), (1, a.batch)];
    let mut difference = [f64::NAN; 2];
    let mut checks = [false; 2];
    for (i, &execution) in executions.iter().enumerate() {
        configure_threads(
            sampler,
            threads,
            a.overlap_max_factors,
            execution,
            a.replay_block_factors,
        );
        checks[i] = sampler.denoiser_is_batch_invariant(a.batch * w.spec.factors)?;
        let alone = batched_plans(sampler, w, 1)?.1;
        let beside = batched_plans(sampler, w, a.batch)?.1;
        difference[i] = relative_difference(&alone[0].latent_plan, &beside[0].latent_plan)?;
    }
    let one = |side: usize| -> anyhow::Result<f64> {
        let (execution, n) = sides[side];
        let plan = (
            a.overlap_max_factors,
            executions[execution],
            a.replay_block_factors,
        );
        timed_side(sampler, plan, w, n)
    };
    let rounds = interleave(sides.len(), a.repeats as usize, one)?;
    let (col, ratio) = (column_median(&rounds), ratio_median(&rounds));
    Ok(serde_json::json!({
        "batch": a.batch, "threads": threads,
        "rounds": rounds.iter().map(|t| serde_json::json!({
            "replay_exact": t[0], "fast": t[1], "replay_exact_batch": t[2], "fast_batch": t[3],
        })).collect::<Vec<_>>(),
        "replay_exact_seconds": col(0), "fast_seconds": col(1),
        "replay_exact_batch_seconds": col(2), "fast_batch_seconds": col(3),
        "replay_exact_over_fast_latency": ratio(0, 1),
        "replay_exact_over_fast_throughput": ratio(3, 2),
        "replay_exact_alone_vs_batched": difference[0], "fast_alone_vs_batched": difference[1],
        "replay_exact_check": checks[0], "fast_check": checks[1],
    }))
}

/// `repeats` rounds of `sides` (at most 4) measurements, round r in the r-th of their orders
/// (so that each side follows each other one equally often); unused slots are NaN.
fn interleave(
    sides: usize,
    repeats: usize,
    mut one: impl FnMut(usize) -> anyhow::Result<f64>,
) -> anyhow::Result<Vec<[f64; 4]>> {
    let orders: Vec<Vec<usize>> = (0..sides).permutations(sides).collect();
    let mut rounds = Vec::with_capacity(repeats);
    for r in 0..repeats {
        let mut t = [f64::NAN; 4];
        for &side in &orders[r % orders.len()] {
            t[side] = one(side)?;
        }
        rounds.push(t);
    }
    Ok(rounds)
}

/// The median of side i over the rounds.
fn column_median(rounds: &[[f64; 4]]) -> impl Fn(usize) -> f64 + '_ {
    |i| median(rounds.iter().map(|t| t[i]).collect())
}

/// The median of the rounds' ratios of side i over side j.
fn ratio_median(rounds: &[[f64; 4]]) -> impl Fn(usize, usize) -> f64 + '_ {
    |i, j| median(rounds.iter().map(|t| t[i] / t[j]).collect())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    (v[(n - 1) / 2] + v[n / 2]) / 2.0
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    if a.busy_loop {
        // Integer work (not a pause loop), as a busy neighbour process does.
        let mut x = 1u64;
        loop {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
    }
    cvp_planner::configure_reproducibility();
    cvp_planner::configure_thread(a.threads.unwrap_or_else(tch::get_num_threads));
    let device = cvp_planner::parse_device(&a.device)?;
    let mut sampler = Sampler::new(Bundle::load(&a.bundle, device)?);
    let thread_plan = configure_threads(
        &mut sampler,
        a.threads,
        a.overlap_max_factors,
        a.execution,
        a.replay_block_factors,
    );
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
            let img = decode_image(bytes, limits).map_err(|e| anyhow::anyhow!("--{field}: {e}"))?;
            Ok(to_pixels(&img, tok.input_height, tok.input_width))
        };
        Ok((pixels("start", s)?, pixels("goal", g)?))
    };
    let (start, goal) = observe()?;
    let spec = PlanSpec {
        method: Method::Compositional(MessagePassing::SyncAsync),
        factors: a.factors,
        sampling_steps: a.steps,
        // As the server resolves a request's float32 options (0.6 is the paper's value).
        guidance_weight: 0.6f32 as f64,
        discount: 0.6f32 as f64,
        seed: 1,
        warm: None,
    };
    sampler.plan(spec.clone(), &start, &goal, false)?; // warm-up
    let workload = Workload {
        spec: &spec,
        start: &start,
        goal: &goal,
    };

    if a.compare_execution {
        let rounds = compare_execution(&mut sampler, workload, &a)?;
        println!("{}", serde_json::to_string(&rounds)?);
        return Ok(());
    }

    if a.compare_busy {
        let rounds = compare_busy(&mut sampler, workload, &a)?;
        println!("{}", serde_json::to_string(&rounds)?);
        return Ok(());
    }

    if a.compare_overlap {
        let rounds = compare_overlap(&mut sampler, workload, &a)?;
        println!("{}", serde_json::to_string(&rounds)?);
        return Ok(());
    }

    if let Some(url) = &a.grpc {
        // In-process plans as the server runs them: image decode, encode, steps, inverse dynamics.
        let timed_plan = || -> anyhow::Result<f64> {
            let t0 = Instant::now();
            let (start, goal) = observe()?;
            sampler.plan(spec.clone(), &start, &goal, false)?;
            Ok(t0.elapsed().as_secs_f64())
        };
        let (s, g) = images.clone().expect("--grpc requires --start/--goal");
        let request = pb::PlanRequest {
            start: Some(encoded(s)),
            goal: Some(encoded(g)),
            options: Some(pb::PlanOptions {
                method: pb::Method::Compositional as i32,
                message_passing: pb::MessagePassing::SyncAsync as i32,
                factors: Some(spec.factors as u32),
                sampling_steps: Some(spec.sampling_steps as u32),
                guidance_weight: Some(spec.guidance_weight as f32),
                discount: Some(spec.discount as f32),
                seed: Some(spec.seed),
                ..Default::default()
            }),
            request_id: String::new(),
            current_pose: vec![],
            replan: None,
            clock: None,
        };
        let mut quiet = request.clone();
        quiet.options.as_mut().unwrap().progress_every = Some(0);
        let rounds = interleaved_rounds(
            url,
            [request, quiet],
            &sampler.bundle.hash,
            a.reference.as_deref(),
            a.repeats as usize,
            (a.burst as usize, a.burst_rounds),
            timed_plan,
        )?;
        println!("{}", serde_json::to_string(&rounds)?);
        return Ok(());
    }

    // Model floor: the same batched calls with nothing around them.
    let t = sampler.bundle.clip_frames() as i64;
    let x = Tensor::randn(
        [a.factors as i64, t, shape[0], shape[1], shape[2]],
        (Kind::Float, device),
    );
    let floor_t = Tensor::full([a.factors as i64], 250i64, (Kind::Int64, device));
    let floor_step = || -> anyhow::Result<std::time::Duration> {
        let t0 = Instant::now();
        let xi = x.detach().set_requires_grad(true);
        let (x0, _) = sampler.denoise(&xi, &floor_t, &mut Default::default())?;
        let g = Tensor::run_backward(&[&x0.sum(Kind::Float)], &[&xi], false, false);
        let _ = g[0].sum(Kind::Float).double_value(&[]); // sync, as the sampler does per step
        sampler.release(vec![x0, xi], a.factors); // the graph freed as the sampler frees it
        Ok(t0.elapsed())
    };

    // Full sampler (encode + steps + inverse dynamics), the in-process plan time. Each of its
    // steps is followed by one floor step, so that the floor is timed a few milliseconds from the
    // step it is compared with (the machine drifts within a run); the floor is left out of the
    // plan's times.
    let (mut plan_s, mut steps_s, mut floor_s, mut ratios) = (vec![], vec![], vec![], vec![]);
    let mut alone = None;
    let mut outside_model_s = vec![];
    // Per step: EMA forward, online forward, backward, and the model calls' wall time.
    let mut parts_s: [Vec<f64>; 4] = Default::default();
    for _ in 0..a.repeats {
        let t0 = Instant::now();
        let (start, goal) = observe()?;
        let mut latents = sampler.encode(&[&start, &goal])?.into_iter();
        let mut state = sampler.start(
            spec.clone(),
            latents.next().unwrap(),
            latents.next().unwrap(),
        )?;
        let encode = t0.elapsed();
        let (mut steps, mut floor) = (std::time::Duration::ZERO, std::time::Duration::ZERO);
        let mut parts = [std::time::Duration::ZERO; 4]; // summed over the steps
        while !state.is_done() {
            let step_start = Instant::now();
            let (mut reports, t) = sampler.step(&mut [&mut state])?;
            reports.pop().unwrap()?;
            steps += step_start.elapsed();
            floor += floor_step()?;
            for (p, d) in
                (parts.iter_mut()).zip([t.ema_forward, t.online_forward, t.backward, t.model_calls])
            {
                *p += d;
            }
        }
        let per_step = |d: std::time::Duration| d.as_secs_f64() / a.steps as f64;
        for (v, p) in parts_s.iter_mut().zip(parts) {
            v.push(per_step(p));
        }
        outside_model_s.push(per_step(steps) - per_step(parts[3]));
        let finish_start = Instant::now();
        alone = sampler.finish(&[&state], &[false])?.pop();
        plan_s.push((encode + steps + finish_start.elapsed()).as_secs_f64());
        steps_s.push(steps.as_secs_f64());
        floor_s.push(floor.as_secs_f64());
        ratios.push(steps.as_secs_f64() / floor.as_secs_f64());
    }

    // Batched: `batch` requests stepped together (different seeds), in-process.
    let (batched, finished) = batched_plans(&sampler, workload, a.batch)?;
    // Batch invariance: the request with the alone run's seed, planned beside the others.
    let invariance = match (alone, finished.get(spec.seed as usize)) {
        (Some(alone), Some(beside)) => {
            relative_difference(&alone.latent_plan, &beside.latent_plan)?
        }
        _ => f64::NAN,
    };

    let (plan, steps, floor) = (median(plan_s), median(steps_s), median(floor_s));
    let ratio = median(ratios.clone());
    let outside_model = median(outside_model_s);
    let [ema_forward, online_forward, backward, model_calls] = parts_s.map(median);
    println!(
        "{}",
        serde_json::json!({
            "bundle": a.bundle.display().to_string(), "device": a.device, "factors": a.factors, "steps": a.steps,
            "repeats": a.repeats, "in_process_plan_seconds": plan, "sampler_steps_seconds": steps,
            "model_floor_seconds": floor, "sampler_over_floor": ratio, "sampler_over_floor_per_plan": ratios,
            "batch": a.batch, "batched_plans_seconds": batched, "batched_speedup": plan * a.batch as f64 / batched,
            "batch_invariance_relative_difference": invariance,
            "sampler_outside_model_seconds_per_step": outside_model,
            "step_seconds": { "ema_forward": ema_forward, "online_forward": online_forward,
                "backward": backward, "model_calls": model_calls },
            "threads": thread_plan.threads, "overlap_max_factors": thread_plan.overlap_max_factors,
            "execution": thread_plan.execution.label(), "replay_block_factors": thread_plan.replay_block_factors,
        })
    );
    Ok(())
}

fn encoded(bytes: Vec<u8>) -> pb::Observation {
    pb::Observation {
        kind: Some(pb::observation::Kind::EncodedImage(bytes)),
    }
}

/// The Python reference sampler as a child process: one plan per line written to it.
struct Reference {
    child: std::process::Child,
    lines: std::io::Lines<std::io::BufReader<std::process::ChildStdout>>,
}

impl Reference {
    fn spawn(command: &str) -> anyhow::Result<Self> {
        use std::io::BufRead;
        let mut words = command.split_whitespace();
        let program = words
            .next()
            .ok_or_else(|| anyhow::anyhow!("--reference is empty"))?;
        let mut child = std::process::Command::new(program)
            .args(words)
            .arg("--serve")
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()?;
        let stdout = child.stdout.take().expect("piped stdout");
        let mut me = Self {
            child,
            lines: std::io::BufReader::new(stdout).lines(),
        };
        anyhow::ensure!(
            me.next_line()? == "ready",
            "the reference did not print `ready`"
        );
        Ok(me)
    }

    fn next_line(&mut self) -> anyhow::Result<String> {
        Ok(self
            .lines
            .next()
            .ok_or_else(|| anyhow::anyhow!("the reference exited"))??)
    }

    fn plan(&mut self) -> anyhow::Result<f64> {
        use std::io::Write;
        let stdin = self.child.stdin.as_mut().expect("piped stdin");
        writeln!(stdin, "plan")?;
        stdin.flush()?;
        Ok(self.next_line()?.trim().parse()?)
    }
}

impl Drop for Reference {
    fn drop(&mut self) {
        drop(self.child.stdin.take()); // EOF: the reference exits
        for _ in 0..100 {
            if !matches!(self.child.try_wait(), Ok(None)) {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let _ = self.child.kill(); // still running after 10 s
        let _ = self.child.wait();
    }
}

/// One gRPC plan: from sending the request to the result, every streamed event read.
/// Fails if the server runs another bundle than `bundle_hash`, or takes over 10 minutes.
async fn grpc_plan(
    client: &mut pb::planner_client::PlannerClient<tonic::transport::Channel>,
    request: pb::PlanRequest,
    bundle_hash: &str,
) -> anyhow::Result<f64> {
    use pb::plan_event::Event;
    let plan = async {
        let t0 = Instant::now();
        let mut events = client.plan(request).await?.into_inner();
        while let Some(event) = events.message().await? {
            match event.event {
                Some(Event::Accepted(a)) if a.bundle_hash != bundle_hash => anyhow::bail!(
                    "the server runs bundle {}, the in-process side {bundle_hash}",
                    a.bundle_hash
                ),
                Some(Event::Result(_)) => return Ok(t0.elapsed().as_secs_f64()),
                _ => {}
            }
        }
        anyhow::bail!("the stream ended without a result")
    };
    tokio::time::timeout(std::time::Duration::from_secs(600), plan).await?
}

/// `n` copies of `request` sent at once on one connection: seconds until the last result.
async fn grpc_burst(
    client: &pb::planner_client::PlannerClient<tonic::transport::Channel>,
    request: &pb::PlanRequest,
    n: usize,
    bundle_hash: &str,
) -> anyhow::Result<f64> {
    let t0 = Instant::now();
    let plans = (0..n).map(|_| {
        let mut client = client.clone();
        async move { grpc_plan(&mut client, request.clone(), bundle_hash).await }
    });
    futures::future::try_join_all(plans).await?;
    Ok(t0.elapsed().as_secs_f64())
}

/// `repeats` rounds, each one in-process, one gRPC plan per request (with and without progress
/// events) and (optionally) one Python plan, round r in the r-th permutation of the sides;
/// then, with the reference, `burst.1` rounds of `burst.0` gRPC plans at once vs as many Python
/// plans back to back, in alternating order. Reports every round and the medians of the rounds'
/// ratios.
fn interleaved_rounds(
    url: &str,
    requests: [pb::PlanRequest; 2],
    bundle_hash: &str,
    reference: Option<&str>,
    repeats: usize,
    burst: (usize, usize),
    in_process: impl Fn() -> anyhow::Result<f64>,
) -> anyhow::Result<serde_json::Value> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let channel =
        runtime.block_on(tonic::transport::Endpoint::from_shared(url.to_string())?.connect())?;
    let mut client =
        pb::planner_client::PlannerClient::new(channel).max_decoding_message_size(64 << 20);
    let mut reference = reference.map(Reference::spawn).transpose()?;
    let sides = if reference.is_some() { 4 } else { 3 };
    let mut one = |side: usize| -> anyhow::Result<f64> {
        std::thread::sleep(std::time::Duration::from_millis(50)); // the last plan's spinning ends
        match side {
            0 => in_process(),
            1 | 2 => runtime.block_on(grpc_plan(
                &mut client,
                requests[side - 1].clone(),
                bundle_hash,
            )),
            _ => reference
                .as_mut()
                .expect("side 3 needs the reference")
                .plan(),
        }
    };
    for side in 0..sides {
        one(side)?; // warm-up: connection, caches
    }
    let rounds = interleave(sides, repeats, one)?;
    let (col, ratio) = (column_median(&rounds), ratio_median(&rounds));
    let python = sides == 4;
    let (burst_size, burst_rounds) = burst;
    let bursts = match reference.as_mut() {
        Some(reference) if burst_rounds > 0 => {
            let one = |side: usize| -> anyhow::Result<f64> {
                std::thread::sleep(std::time::Duration::from_millis(50));
                if side == 0 {
                    runtime.block_on(grpc_burst(&client, &requests[0], burst_size, bundle_hash))
                } else {
                    (0..burst_size).map(|_| reference.plan()).sum()
                }
            };
            let bursts = interleave(2, burst_rounds, one)?;
            let (col, ratio) = (column_median(&bursts), ratio_median(&bursts));
            Some(serde_json::json!({
                "plans": burst_size,
                "rounds": bursts.iter().map(|t| serde_json::json!({"grpc": t[0], "python": t[1]})).collect::<Vec<_>>(),
                "grpc_seconds": col(0), "python_seconds": col(1),
                "grpc_throughput_over_python": ratio(1, 0),
            }))
        }
        _ => None,
    };
    Ok(serde_json::json!({
        "rounds": rounds.iter().map(|t| serde_json::json!({
            "in_process": t[0], "grpc": t[1], "grpc_no_progress": t[2], "python": python.then_some(t[3]),
        })).collect::<Vec<_>>(),
        "in_process_plan_seconds": col(0), "grpc_plan_seconds": col(1),
        "grpc_no_progress_plan_seconds": col(2), "python_plan_seconds": python.then(|| col(3)),
        "grpc_over_in_process": ratio(1, 0), "grpc_no_progress_over_in_process": ratio(2, 0),
        "grpc_over_grpc_no_progress": ratio(1, 2),
        "grpc_over_python": python.then(|| ratio(1, 3)),
        "grpc_no_progress_over_python": python.then(|| ratio(2, 3)),
        "bursts": bursts,
    }))
}
