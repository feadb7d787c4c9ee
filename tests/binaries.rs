//! The shipped binaries: what they link, SIGTERM drain of the real process, start-up errors,
//! and the multi-replica client surviving a replica going away.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cvp_integration_tests::*;

fn needed(path: &PathBuf) -> Vec<String> {
    let out = Command::new("readelf")
        .arg("-d")
        .arg(path)
        .output()
        .expect("readelf (binutils)");
    assert!(out.status.success());
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.contains("(NEEDED)"))
        .filter_map(|l| {
            l.split('[')
                .nth(1)
                .map(|s| s.trim_end_matches(']').to_string())
        })
        .collect()
}

fn torch_lib_dir() -> PathBuf {
    let venv = std::env::var_os("CVP_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venv"));
    let lib = venv.join("lib");
    let py = std::fs::read_dir(&lib)
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().starts_with("python"))
        .unwrap();
    py.path().join("site-packages/torch/lib")
}

#[test]
fn server_links_libtorch_cuda_when_the_wheel_has_it_and_client_links_no_libtorch() {
    let server = needed(&binary("cvp-server"));
    assert!(server.iter().any(|l| l == "libtorch_cpu.so"), "{server:?}");
    if torch_lib_dir().join("libtorch_cuda.so").exists() {
        assert!(
            server.iter().any(|l| l == "libtorch_cuda.so"),
            "cvp-server must keep libtorch_cuda in NEEDED: {server:?}"
        );
    }
    let client = needed(&binary("cvp-client"));
    assert!(
        !client
            .iter()
            .any(|l| l.contains("torch") || l.contains("c10")),
        "cvp-client must not link libtorch: {client:?}"
    );
    // And no tch/torch-sys in its dependency tree.
    let tree = Command::new(env!("CARGO"))
        .args([
            "tree",
            "-p",
            "cvp-client",
            "-e",
            "normal",
            "--prefix",
            "none",
        ])
        .current_dir(repo_root())
        .output()
        .unwrap();
    let tree = String::from_utf8_lossy(&tree.stdout);
    assert!(
        tree.lines().count() > 10,
        "cargo tree printed too little: {tree}"
    );
    assert!(
        !tree
            .lines()
            .any(|l| l.starts_with("tch ") || l.starts_with("torch-sys ")),
        "{tree}"
    );
}

#[test]
fn cuda_device_on_a_machine_without_one_fails_at_start_up_with_a_clear_message() {
    if tch_cuda_available() {
        return; // exercised by scripts/gpu-check.sh on GPU machines
    }
    let bundle = random_bundle("cosmos");
    let err = start_error(&bundle, &["--device", "cuda:0"]);
    assert!(err.contains("cuda:0") && err.contains("CUDA"), "{err}");
}

fn tch_cuda_available() -> bool {
    Command::new("nvidia-smi")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

#[test]
fn broken_bundles_fail_at_start_up_naming_the_file() {
    let good = random_bundle("cosmos");
    let dir = std::env::temp_dir().join(format!("cvp-broken-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    copy_dir(&good, &dir);
    // Missing file.
    std::fs::remove_file(dir.join("idm.jit")).unwrap();
    let err = start_error(&dir, &[]);
    assert!(
        err.contains("idm.jit") && err.contains("not found"),
        "{err}"
    );
    // Wrong interface: the decoder where the inverse-dynamics model belongs.
    std::fs::copy(dir.join("tokenizer/decoder.jit"), dir.join("idm.jit")).unwrap();
    let err = start_error(&dir, &[]);
    assert!(
        err.contains("idm.jit") && err.contains("inverse dynamics"),
        "{err}"
    );
    // Wrong shape in the manifest.
    std::fs::copy(good.join("idm.jit"), dir.join("idm.jit")).unwrap();
    let manifest = std::fs::read_to_string(good.join("bundle.toml"))
        .unwrap()
        .replace("latent_shape = [4, 4, 4]", "latent_shape = [8, 4, 4]");
    std::fs::write(dir.join("bundle.toml"), manifest).unwrap();
    let err = start_error(&dir, &[]);
    assert!(
        err.contains("encoder.jit") && err.contains("expected [1, 8, 4, 4]"),
        "{err}"
    );
}

fn copy_dir(from: &PathBuf, to: &PathBuf) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// The processes whose command line is `.../cvp-bench --busy-loop`.
fn busy_processes() -> usize {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return 0;
    };
    dir.filter_map(|e| std::fs::read(e.ok()?.path().join("cmdline")).ok())
        .filter(|c| {
            let args: Vec<&[u8]> = c.split(|&b| b == 0).collect();
            args.len() >= 2 && args[0].ends_with(b"cvp-bench") && args[1] == b"--busy-loop"
        })
        .count()
}

#[test]
fn bench_compare_busy_times_each_load_in_every_round_and_leaves_no_busy_process() {
    let bench = binary("cvp-bench");
    let bundle = random_bundle("cosmos");
    let out = Command::new(&bench)
        .args([
            "--bundle",
            bundle.to_str().unwrap(),
            "--factors",
            "2",
            "--steps",
            "2",
        ])
        .args([
            "--threads",
            "2",
            "--batch",
            "1",
            "--repeats",
            "3",
            "--compare-busy",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rounds = v["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 3);
    for r in rounds {
        for side in ["idle", "busy1", "busy2"] {
            assert!(r[side].as_f64().unwrap() > 0.0, "{v}");
        }
    }
    assert!(v["busy2_over_idle"].as_f64().unwrap() > 0.0);
    assert_eq!(v["execution"], "replay-exact");
    assert_eq!(busy_processes(), 0, "a busy process outlived cvp-bench");
}

/// Runs cvp-server with `bundle` and `extra` flags, expects a start-up failure, returns stderr.
fn start_error(bundle: &std::path::Path, extra: &[&str]) -> String {
    let out = Command::new(binary("cvp-server"))
        .args([
            "--bundle",
            bundle.to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
            "--metrics-listen",
            "off",
        ])
        .args(extra)
        .output()
        .unwrap();
    assert!(!out.status.success(), "cvp-server must fail to start");
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[tokio::test]
async fn sigterm_finishes_the_in_flight_plan_then_exits_zero() {
    let port = free_port();
    let mut child = Command::new(binary("cvp-server"))
        .args([
            "--bundle",
            random_bundle("cosmos").to_str().unwrap(),
            "--listen",
            &format!("127.0.0.1:{port}"),
            "--metrics-listen",
            "off",
            "--threads",
            "1",
            "--drain-grace-seconds",
            "60",
        ])
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let url = format!("http://127.0.0.1:{port}");
    let client = cvp_client::Client::new(&[url], Default::default()).unwrap();
    let t0 = Instant::now();
    while !matches!(client.health().await.pop().unwrap().1, Ok(true)) {
        assert!(t0.elapsed() < Duration::from_secs(60), "server not serving");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (accepted_tx, accepted_rx) = tokio::sync::oneshot::channel();
    let c = client.clone();
    let plan = tokio::spawn(async move {
        let mut tx = Some(accepted_tx);
        c.plan(image_request(options(4, 300, 1)), move |u| {
            if let cvp_client::PlanUpdate::Progress(_) = u {
                if let Some(tx) = tx.take() {
                    let _ = tx.send(());
                }
            }
        })
        .await
    });
    if accepted_rx.await.is_err() {
        panic!(
            "plan ended before its first progress: {:?}",
            plan.await.unwrap().map(|r| r.actions.len())
        );
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let result = plan
        .await
        .unwrap()
        .expect("in-flight plan completes during the drain");
    assert_eq!(result.actions.len(), 12);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "server did not exit after the drain"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(status.success(), "exit status {status:?}");
}

#[tokio::test]
async fn multi_replica_client_survives_a_replica_going_away() {
    let (a, b, client) = two_replicas(cvp_client::ClientOptions {
        deadline: Duration::from_secs(60),
        ..Default::default()
    })
    .await;
    let mut tasks = Vec::new();
    for i in 0..12u64 {
        let c = client.clone();
        tasks.push(tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(30 * i)).await;
            c.plan(image_request(options(2, 150, i)), |_| {}).await
        }));
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    a.task.abort(); // replica A dies mid-run: listener and connections dropped
    let mut ok = 0;
    for t in tasks {
        let r = tokio::time::timeout(Duration::from_secs(90), t)
            .await
            .expect("no plan hangs")
            .unwrap();
        match r {
            Ok(r) => {
                assert_eq!(r.actions.len(), 6);
                ok += 1;
            }
            Err(s) => panic!("plan failed instead of moving to the surviving replica: {s:?}"),
        }
    }
    assert_eq!(ok, 12);
    // Invalid requests are not retried: the error comes straight back.
    let t0 = Instant::now();
    let err = client
        .plan(image_request(options(0, 5, 0)), |_| {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(t0.elapsed() < Duration::from_secs(5));
    b.stop().await.unwrap();
}

#[tokio::test]
async fn a_name_resolving_to_several_addresses_is_balanced_over_all_of_them() {
    let srv = TestServer::start(&random_bundle("cosmos"), &[]).await;
    let url = format!("http://localhost:{}", srv.addr.port());
    let client = cvp_client::Client::new(&[url], Default::default()).unwrap();
    let resolved = std::net::ToSocketAddrs::to_socket_addrs(&("localhost", srv.addr.port()))
        .unwrap()
        .count();
    if resolved > 1 {
        // e.g. 127.0.0.1 and ::1; the server listens on 127.0.0.1 only, so every plan sent to
        // ::1 is refused (UNAVAILABLE) and retried on the other address.
        assert_eq!(
            client.endpoints().len(),
            resolved,
            "{:?}",
            client.endpoints()
        );
    }
    for seed in 0..4 {
        let r = client
            .plan(image_request(options(1, 3, seed)), |_| {})
            .await
            .unwrap();
        assert_eq!(r.actions.len(), 3);
    }
    srv.stop().await.unwrap();
}
