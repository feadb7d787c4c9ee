use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};
use cvp_client::{
    actions_csv, contact_sheet, image_observation, proto as pb, Client, ClientOptions, Command,
    Executor, ExecutorOptions, PlanUpdate, TlsOptions,
};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser)]
#[command(
    name = "cvp-client",
    version,
    about = "Client for the cvp planning service"
)]
struct Cli {
    #[command(flatten)]
    conn: Conn,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Args)]
struct Conn {
    /// Server URL; repeat for several replicas (balanced over every address a name resolves to,
    /// re-resolved every 30 s; UNAVAILABLE retried).
    #[arg(
        long = "server",
        global = true,
        default_value = "http://127.0.0.1:50051",
        env = "CVP_SERVER"
    )]
    servers: Vec<String>,
    /// Bearer token sent as `authorization: Bearer …`.
    #[arg(long, global = true, env = "CVP_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// CA certificate (PEM) to verify an https:// server.
    #[arg(long, global = true)]
    tls_ca: Option<PathBuf>,
    /// Client certificate (PEM) for mutual TLS.
    #[arg(long, global = true, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// Client key (PEM) for mutual TLS.
    #[arg(long, global = true)]
    tls_key: Option<PathBuf>,
    /// Server name to verify in its certificate (default: the URL's host).
    #[arg(long, global = true)]
    tls_domain: Option<String>,
    /// Per-plan deadline in seconds, retries included.
    #[arg(long, global = true, default_value_t = 600.0)]
    deadline_s: f64,
}

#[derive(Clone, Copy, ValueEnum)]
enum MethodArg {
    Compositional,
    Diffcollage,
    Unguided,
}

#[derive(Clone, Copy, ValueEnum)]
enum PassingArg {
    SyncAsync,
    Sync,
    Async,
}

#[derive(Args, Clone)]
struct PlanOpts {
    #[arg(long, value_enum, default_value = "compositional")]
    method: MethodArg,
    #[arg(long, value_enum, default_value = "sync-async")]
    message_passing: PassingArg,
    /// Number of chained clips n (server default when unset).
    #[arg(long)]
    factors: Option<u32>,
    /// DDIM sampling steps (bundle default when unset).
    #[arg(long)]
    steps: Option<u32>,
    /// Guidance weight g_r in [0, 1].
    #[arg(long)]
    guidance_weight: Option<f32>,
    /// Discount gamma in (0, 1].
    #[arg(long)]
    discount: Option<f32>,
    #[arg(long)]
    seed: Option<u64>,
    /// Ask for a preview of the merged Tweedie estimate every K steps.
    #[arg(long, default_value_t = 0)]
    preview_every: u32,
    /// Ask for a Progress event after every K-th step (and the last); 0: none (server default: 1).
    #[arg(long)]
    progress_every: Option<u32>,
    /// The server's safety profile to gate the plan by (GetModelInfo lists them; server default
    /// when unset).
    #[arg(long)]
    server_safety_profile: Option<String>,
    /// The end-effector pose now, in the bundle's action layout (comma-separated, e.g.
    /// x,y,z,qx,qy,qz,qw,gripper): the first action is gated as one step from it.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    current_pose: Option<Vec<f32>>,
}

impl PlanOpts {
    fn to_proto(&self, return_frames: bool) -> pb::PlanOptions {
        pb::PlanOptions {
            method: match self.method {
                MethodArg::Compositional => pb::Method::Compositional,
                MethodArg::Diffcollage => pb::Method::Diffcollage,
                MethodArg::Unguided => pb::Method::Unguided,
            } as i32,
            message_passing: match self.message_passing {
                PassingArg::SyncAsync => pb::MessagePassing::SyncAsync,
                PassingArg::Sync => pb::MessagePassing::Sync,
                PassingArg::Async => pb::MessagePassing::Async,
            } as i32,
            factors: self.factors,
            sampling_steps: self.steps,
            guidance_weight: self.guidance_weight,
            discount: self.discount,
            seed: self.seed,
            preview_every: self.preview_every,
            progress_every: self.progress_every,
            safety_profile: self.server_safety_profile.clone().unwrap_or_default(),
            return_frames,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Plan from a start and a goal image; writes actions (JSON, optional CSV) and frames.
    Plan(PlanCmd),
    /// Show the loaded bundle, shapes, limits and option defaults.
    Info,
    /// gRPC health of every --server; exit 0 only when all are SERVING.
    Health,
    /// Load test: concurrent plans from one start/goal, latency percentiles and throughput.
    Bench(BenchCmd),
    /// A closed-loop session (the client library's Executor) at the bundle's control rate, on a
    /// recorded observation stream: one command per tick to CSV, the executor's stats as JSON.
    Session(SessionCmd),
}

/// The start/goal images and plan options every planning subcommand takes.
#[derive(Args)]
struct Task {
    /// Start observation: a PNG/JPEG image, or a latent as JSON ({"shape": [C,h,w], "data": [...]}).
    #[arg(long)]
    start: PathBuf,
    /// Goal observation, as --start.
    #[arg(long)]
    goal: PathBuf,
    #[command(flatten)]
    opts: PlanOpts,
}

#[derive(Args)]
struct PlanCmd {
    #[command(flatten)]
    task: Task,
    /// Output JSON with actions, stats and the request's resolved options.
    #[arg(long, default_value = "plan.json")]
    out: PathBuf,
    /// Also write the actions as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Directory for decoded frames (frame_000.png …) and contact_sheet.png; none: no frames.
    #[arg(long)]
    frames_dir: Option<PathBuf>,
    /// Frames per contact-sheet row.
    #[arg(long, default_value_t = 8)]
    sheet_columns: u32,
    /// Local safety profile (TOML; docs/operations.md, "Action safety gate"): the plan is
    /// checked here too, whatever the server did, and no actions are written if it breaks a
    /// limit (policy reject; exit code 3, the violations printed).
    #[arg(long)]
    safety_profile: Option<PathBuf>,
}

#[derive(Args)]
struct BenchCmd {
    #[command(flatten)]
    task: Task,
    #[arg(long, default_value_t = 4)]
    concurrency: usize,
    #[arg(long, default_value_t = 16)]
    requests: usize,
    /// Cycle the methods compositional, diffcollage, unguided across requests.
    #[arg(long)]
    mix_methods: bool,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args)]
struct SessionCmd {
    /// Goal observation (image, or latent JSON).
    #[arg(long)]
    goal: PathBuf,
    /// The recorded observation stream: a directory of images (or latent JSON files), one per
    /// control tick, in name order; the last one stands for every tick after it.
    #[arg(long)]
    observations: PathBuf,
    /// Observed end-effector poses, one comma-separated row per tick (the bundle's layout; the
    /// last row repeats). Without it the robot is taken to reach every commanded pose.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// Control ticks to run.
    #[arg(long, default_value_t = 60)]
    ticks: u32,
    /// Replan after this many actions of the current plan.
    #[arg(long, default_value_t = 4)]
    replan_every: usize,
    /// Also replan when the observed position is this far (m) from the last command.
    #[arg(long, default_value_t = 0.05)]
    deviation_m: f64,
    /// Hold and plan cold from where the robot is when it is this far (m) from the last command.
    #[arg(long, default_value_t = 0.10)]
    reanchor_m: f64,
    /// Refuse an arriving warm replan whose hand-over (its first new action) steps farther than
    /// this (m) from the action before it.
    #[arg(long, default_value_t = 0.10)]
    max_handover_step_m: f64,
    /// Warm start level t*/(N-1) of replans (server default 0.3; 1: cold replans).
    #[arg(long)]
    warm_start_level: Option<f32>,
    /// Cold plans ask for this many samples at once and take the first the safety gate lets out.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=8))]
    cold_candidates: u64,
    /// Sampling steps of the cold plans after the first (re-anchor, plan ran out).
    #[arg(long)]
    cold_sampling_steps: Option<u32>,
    /// Take the next due replan cold when the commands have held still (within 4 cm of the first
    /// of them, the gripper within 0.5) for this many ticks.
    #[arg(long)]
    stall_ticks: Option<usize>,
    /// When the robot is pushed off its plan, hold its position this far (m) beyond the safety
    /// profile's keep-out clearance and workspace (moved at most one step).
    #[arg(long)]
    hold_margin_m: Option<f64>,
    /// One row per tick: tick, time_ns, command (move/hold), index or hold reason, values.
    #[arg(long, default_value = "session.csv")]
    out: PathBuf,
    #[command(flatten)]
    opts: PlanOpts,
}

fn client(conn: &Conn) -> anyhow::Result<Client> {
    let read = |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    let tls = if conn.tls_ca.is_some()
        || conn.tls_cert.is_some()
        || conn.servers.iter().any(|s| s.starts_with("https"))
    {
        Some(TlsOptions {
            ca_pem: conn.tls_ca.as_ref().map(read).transpose()?,
            identity_pem: match (&conn.tls_cert, &conn.tls_key) {
                (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
                _ => None,
            },
            domain: conn.tls_domain.clone(),
        })
    } else {
        None
    };
    Client::new(
        &conn.servers,
        ClientOptions {
            tls,
            bearer_token: conn.token.clone(),
            deadline: Duration::from_secs_f64(conn.deadline_s),
            ..Default::default()
        },
    )
}

/// An observation file: a PNG/JPEG image, or a latent as JSON (`{"shape": [C, h, w], "data":
/// [...]}`, as examples/start_latent.json).
fn observation_file(path: &PathBuf) -> anyhow::Result<pb::Observation> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    if path.extension().is_some_and(|e| e == "json") {
        #[derive(serde::Deserialize)]
        struct Latent {
            shape: Vec<i64>,
            data: Vec<f32>,
        }
        let l: Latent = serde_json::from_slice(&bytes).with_context(|| {
            format!(
                "{}: a latent {{\"shape\": [...], \"data\": [...]}}",
                path.display()
            )
        })?;
        return Ok(pb::Observation {
            kind: Some(pb::observation::Kind::Latent(pb::Tensor {
                shape: l.shape,
                data: l.data,
            })),
        });
    }
    Ok(image_observation(bytes))
}

fn plan_request(
    start: &PathBuf,
    goal: &PathBuf,
    opts: &PlanOpts,
    return_frames: bool,
) -> anyhow::Result<pb::PlanRequest> {
    Ok(pb::PlanRequest {
        start: Some(observation_file(start)?),
        goal: Some(observation_file(goal)?),
        options: Some(opts.to_proto(return_frames)),
        request_id: String::new(),
        current_pose: opts.current_pose.clone().unwrap_or_default(),
        replan: None,
        clock: None,
    })
}

fn result_json(result: &pb::PlanResult, accepted: Option<&pb::Accepted>) -> serde_json::Value {
    let stats = result.stats.unwrap_or_default();
    serde_json::json!({
        "request_id": result.request_id,
        "bundle_hash": result.bundle_hash,
        "action_layout": result.action_layout,
        "actions": result.actions.iter().map(|a| serde_json::json!({"time_s": a.time_s, "values": a.values, "clipped": a.clipped})).collect::<Vec<_>>(),
        "safety": result.safety.as_ref().map(verdict_json),
        "merged_frames": result.latent_plan.as_ref().map(|t| t.shape.first().copied().unwrap_or(0)).unwrap_or(0),
        "options": accepted.and_then(|a| a.options.as_ref()).map(|o| serde_json::json!({
            "method": pb::Method::try_from(o.method).map(|m| m.as_str_name()).unwrap_or("?"),
            "message_passing": pb::MessagePassing::try_from(o.message_passing).map(|m| m.as_str_name()).unwrap_or("?"),
            "factors": o.factors, "sampling_steps": o.sampling_steps,
            "guidance_weight": o.guidance_weight, "discount": o.discount, "seed": o.seed,
        })),
        "stats": {
            "queue_seconds": stats.queue_seconds, "encode_seconds": stats.encode_seconds,
            "sampling_seconds": stats.sampling_seconds, "decode_seconds": stats.decode_seconds,
            "inverse_dynamics_seconds": stats.inverse_dynamics_seconds, "total_seconds": stats.total_seconds,
            "boundary_residual": stats.boundary_residual, "start_residual": stats.start_residual,
            "goal_residual": stats.goal_residual, "seed": stats.seed,
        },
    })
}

fn verdict_json(v: &pb::SafetyVerdict) -> serde_json::Value {
    let name = |k: i32| {
        pb::ViolationKind::try_from(k)
            .map(|k| k.as_str_name())
            .unwrap_or("?")
    };
    serde_json::json!({
        "profile": v.profile,
        "policy": pb::SafetyPolicy::try_from(v.policy).map(|p| p.as_str_name()).unwrap_or("?"),
        "outcome": pb::SafetyOutcome::try_from(v.outcome).map(|o| o.as_str_name()).unwrap_or("?"),
        "violations": v.violations.iter().map(|x| serde_json::json!({
            "action_index": x.action_index, "kind": name(x.kind), "component": x.component,
            "value": x.value, "limit": x.limit,
        })).collect::<Vec<_>>(),
        "clipped_actions": v.clipped_actions,
    })
}

/// Exit code of a plan the safety gate (client's or server's) rejected.
const EXIT_UNSAFE: i32 = 3;

async fn run_plan(client: &Client, cmd: PlanCmd) -> anyhow::Result<()> {
    let PlanCmd {
        task: Task { start, goal, opts },
        out,
        csv,
        frames_dir,
        sheet_columns,
        safety_profile,
    } = cmd;
    let client = match &safety_profile {
        Some(path) => client
            .clone()
            .with_safety(client.local_profile(path).await?),
        None => client.clone(),
    };
    let request = plan_request(&start, &goal, &opts, frames_dir.is_some())?;
    let bar = ProgressBar::new(0);
    bar.set_style(ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} steps {msg}",
    )?);
    let mut accepted = None;
    let result = client
        .plan(request, |u| match u {
            PlanUpdate::Accepted(a) => {
                bar.set_length(
                    a.options
                        .as_ref()
                        .map(|o| o.sampling_steps as u64)
                        .unwrap_or(0),
                );
                bar.set_message(format!("request {}", a.request_id));
                accepted = Some(a.clone());
            }
            PlanUpdate::Progress(p) => {
                bar.set_position(p.step as u64);
                bar.set_message(format!(
                    "t={} residual={:.4} loss={:.3}",
                    p.timestep, p.boundary_residual, p.loss
                ));
            }
            PlanUpdate::Preview(p) => bar.println(format!("preview at step {}", p.step)),
            PlanUpdate::Retrying { endpoint, status } => bar.println(format!(
                "{endpoint}: {} — retrying on another replica",
                status.message()
            )),
        })
        .await;
    bar.finish_and_clear();
    if let Err(s) = &result {
        if let Some(verdict) = cvp_safety::verdict_of(s) {
            eprintln!("{}", s.message());
            eprintln!("{}", serde_json::to_string_pretty(&verdict_json(&verdict))?);
            eprintln!("no actions written");
            std::process::exit(EXIT_UNSAFE);
        }
    }
    let result =
        result.map_err(|s| anyhow::anyhow!("plan failed: {:?}: {}", s.code(), s.message()))?;
    std::fs::write(
        &out,
        serde_json::to_vec_pretty(&result_json(&result, accepted.as_ref()))?,
    )?;
    if let Some(csv) = csv {
        std::fs::write(&csv, actions_csv(&result))?;
    }
    if let Some(dir) = frames_dir {
        std::fs::create_dir_all(&dir)?;
        for (i, png) in result.frames_png.iter().enumerate() {
            std::fs::write(dir.join(format!("frame_{i:03}.png")), png)?;
        }
        if !result.frames_png.is_empty() {
            contact_sheet(&result.frames_png, sheet_columns)?
                .save(dir.join("contact_sheet.png"))?;
        }
    }
    let s = result.stats.unwrap_or_default();
    println!(
        "plan {}: {} actions, {} frames, boundary residual {:.4}, {:.2}s total ({:.2}s sampling) -> {}",
        result.request_id, result.actions.len(), result.frames_png.len(), s.boundary_residual, s.total_seconds, s.sampling_seconds, out.display()
    );
    Ok(())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let idx = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[idx.min(sorted.len() - 1)]
}

async fn run_bench(client: Client, cmd: BenchCmd) -> anyhow::Result<()> {
    let BenchCmd {
        task: Task { start, goal, opts },
        concurrency,
        requests,
        mix_methods: mix,
        json,
    } = cmd;
    let base = plan_request(&start, &goal, &opts, false)?;
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for _ in 0..concurrency.max(1) {
        let (client, base, next) = (client.clone(), base.clone(), next.clone());
        tasks.push(tokio::spawn(async move {
            let mut out = Vec::new();
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if i >= requests {
                    break;
                }
                let mut req = base.clone();
                if mix {
                    let methods = [
                        pb::Method::Compositional,
                        pb::Method::Diffcollage,
                        pb::Method::Unguided,
                    ];
                    req.options.as_mut().unwrap().method = methods[i % 3] as i32;
                }
                let started = Instant::now();
                let r = client.plan(req, |_| {}).await;
                let latency = started.elapsed().as_secs_f64();
                out.push(match r {
                    Ok(result) => Ok((latency, result.stats.unwrap_or_default())),
                    Err(s) => Err(format!("{:?}", s.code())),
                });
            }
            out
        }));
    }
    let mut samples = Vec::new(); // [latency, server total, server sampling] per plan
    let mut errors: std::collections::BTreeMap<String, usize> = Default::default();
    for t in tasks {
        for r in t.await? {
            match r {
                Ok((lat, stats)) => {
                    samples.push([lat, stats.total_seconds, stats.sampling_seconds])
                }
                Err(code) => *errors.entry(code).or_default() += 1,
            }
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let sorted = |k: usize| {
        let mut v: Vec<f64> = samples.iter().map(|s| s[k]).collect();
        v.sort_by(|a, b| a.total_cmp(b));
        v
    };
    let (latencies, server_total, server_sampling) = (sorted(0), sorted(1), sorted(2));
    let report = serde_json::json!({
        "concurrency": concurrency, "requests": requests, "ok": latencies.len(), "errors": errors,
        "wall_seconds": wall, "throughput_plans_per_s": latencies.len() as f64 / wall,
        "latency_seconds": {"p50": percentile(&latencies, 50.0), "p90": percentile(&latencies, 90.0),
                            "p99": percentile(&latencies, 99.0), "mean": latencies.iter().sum::<f64>() / latencies.len().max(1) as f64},
        // The server's own account (PlanStats), p50: accepted to result, and the steps alone.
        "server_seconds": {"total_p50": percentile(&server_total, 50.0), "sampling_p50": percentile(&server_sampling, 50.0)},
        "samples": {"columns": ["latency_seconds", "server_total_seconds", "server_sampling_seconds"], "rows": samples},
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    if let Some(p) = json {
        std::fs::write(p, serde_json::to_vec_pretty(&report)?)?;
    }
    Ok(())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let client = client(&cli.conn)?;
    match cli.command {
        Cmd::Plan(cmd) => run_plan(&client, cmd).await,
        Cmd::Info => {
            let info = client
                .model_info()
                .await
                .map_err(|s| anyhow::anyhow!("{:?}: {}", s.code(), s.message()))?;
            println!("{info:#?}");
            Ok(())
        }
        Cmd::Health => {
            let mut all = true;
            for (url, r) in client.health().await {
                match r {
                    Ok(true) => println!("{url}: SERVING"),
                    Ok(false) => {
                        all = false;
                        println!("{url}: NOT_SERVING")
                    }
                    Err(s) => {
                        all = false;
                        println!("{url}: {:?} {}", s.code(), s.message())
                    }
                }
            }
            if all {
                Ok(())
            } else {
                std::process::exit(1)
            }
        }
        Cmd::Bench(cmd) => run_bench(client, cmd).await,
        Cmd::Session(cmd) => run_session(client, cmd).await,
    }
}

async fn run_session(client: Client, cmd: SessionCmd) -> anyhow::Result<()> {
    let mut frames: Vec<PathBuf> = std::fs::read_dir(&cmd.observations)
        .with_context(|| format!("reading {}", cmd.observations.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .is_some_and(|e| ["png", "jpg", "jpeg", "json"].contains(&e.to_str().unwrap_or("")))
        })
        .collect();
    frames.sort();
    anyhow::ensure!(
        !frames.is_empty(),
        "{}: no observations (.png, .jpg, .json)",
        cmd.observations.display()
    );
    let poses: Vec<Vec<f32>> = match &cmd.poses {
        Some(p) => std::fs::read_to_string(p)
            .with_context(|| format!("reading {}", p.display()))?
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split(',').map(|v| v.trim().parse::<f32>()).collect())
            .collect::<Result<_, _>>()
            .with_context(|| format!("{}: one comma-separated pose per line", p.display()))?,
        None => vec![],
    };
    let observe = |tick: usize| observation_file(&frames[tick.min(frames.len() - 1)]);
    let pose_at = |tick: usize| poses.get(tick.min(poses.len().saturating_sub(1))).cloned();
    let epoch = Instant::now();
    let now_ns: cvp_client::executor::ControllerClock =
        Arc::new(move || epoch.elapsed().as_nanos() as i64);
    let options = ExecutorOptions {
        request: pb::PlanRequest {
            goal: Some(observation_file(&cmd.goal)?),
            options: Some(cmd.opts.to_proto(false)),
            ..Default::default()
        },
        replan_every: cmd.replan_every,
        deviation_m: cmd.deviation_m,
        reanchor_m: cmd.reanchor_m,
        max_handover_step_m: cmd.max_handover_step_m,
        warm_start_level: cmd.warm_start_level,
        cold_candidates: cmd.cold_candidates as usize,
        cold_sampling_steps: cmd.cold_sampling_steps,
        stall_ticks: cmd.stall_ticks,
        hold_margin_m: cmd.hold_margin_m,
        ..Default::default()
    };
    let rate = client.model_info().await?.control_rate_hz;
    let first_pose = pose_at(0)
        .or(cmd.opts.current_pose.clone())
        .unwrap_or_default();
    let mut executor =
        Executor::start(client, options, now_ns.clone(), observe(0)?, first_pose).await?;
    eprintln!(
        "session: clock offset {} ns, round trip {} ns; {} ticks at {rate} Hz",
        executor.clock().offset_ns,
        executor.clock().round_trip_ns,
        cmd.ticks
    );
    let mut out = String::from("tick,time_ns,command,index_or_reason,values\n");
    let mut interval = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last: Vec<f32> = vec![];
    for tick in 0..cmd.ticks as usize {
        interval.tick().await;
        // Without recorded poses the robot is where the last command sent it.
        let pose = pose_at(tick).unwrap_or_else(|| last.clone());
        let mut observation_error = None;
        let command = executor.tick(&pose, || {
            observe(tick).unwrap_or_else(|e| {
                observation_error = Some(e);
                observation_file(&frames[0]).unwrap_or_default()
            })
        });
        if let Some(e) = observation_error {
            return Err(e);
        }
        let (kind, what, values) = match &command {
            Command::Move { index, values, .. } => ("move", index.to_string(), values),
            Command::Hold { values, reason } => ("hold", format!("{reason:?}"), values),
        };
        let joined: Vec<String> = values.iter().map(|v| v.to_string()).collect();
        out += &format!("{tick},{},{kind},{what},{}\n", now_ns(), joined.join(" "));
        last = values.clone();
    }
    std::fs::write(&cmd.out, out).with_context(|| format!("writing {}", cmd.out.display()))?;
    let s = executor.stats();
    let pct = |q: f64| {
        let mut l = s.replan_latencies_s.clone();
        l.sort_by(f64::total_cmp);
        l.get(((l.len() as f64 - 1.0) * q).round() as usize)
            .copied()
    };
    let summary = serde_json::json!({
        "ticks": s.ticks, "moves": s.moves, "holds": s.holds,
        "replans": s.replans, "warm_replans": s.warm_replans, "cold_plans": s.cold_plans,
        "failed_replans": s.failed_replans, "deviation_replans": s.deviation_replans,
        "stale_plans": s.stale_plans, "overruns": s.overruns,
        "refused_handovers": s.refused_handovers, "reanchors": s.reanchors, "stalls": s.stalls,
        "replan_latency_p50_s": pct(0.5), "replan_latency_p95_s": pct(0.95),
        "denoising_steps": s.denoising_steps,
        "max_handover_jump_m": s.max_handover_jump_m(),
        "last_error": s.last_error,
        "commands_csv": cmd.out,
    });
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
