//! Hostile inputs that cost little to send and much to serve. In a test binary of its own, so
//! that the process's peak RSS is this test's (the server runs in the test process).

use std::time::{Duration, Instant};

use cvp_integration_tests::*;
use tonic::Code;

/// `VmHWM` (peak resident set) of this process, in bytes.
fn peak_rss() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmHWM in /proc/self/status");
    kb * 1024
}

/// Resets `VmHWM` to the current RSS (Linux's clear_refs, value 5).
fn reset_peak_rss() {
    std::fs::write("/proc/self/clear_refs", "5").expect("write /proc/self/clear_refs");
}

/// A grey PNG of `width x height` pixels: a few kB of compressed zeros however many pixels.
fn flat_png(width: u32, height: u32) -> Vec<u8> {
    let img = image::GrayImage::new(width, height);
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// A 16777216 x 1 PNG (exactly the default pixel limit, ~49 kB with zeros) once took a 20 GB
/// peak and 54 s of resize: now the server's memory grows by well under 300 MB and the plan
/// comes within seconds, as for the tall image; the over-the-limit image is refused at once.
/// (Speed is measured in release builds, `cargo run --release -p cvp-planner --example
/// decode_timing`; the bound here only catches a return of the old cost in this build.)
#[tokio::test]
async fn extreme_aspect_images_cost_bounded_memory_and_time() {
    let srv = TestServer::start(&random_bundle("cosmos"), &[]).await;
    let mut client = srv.client().await;
    let normal = {
        let t0 = Instant::now();
        client
            .plan_once(image_request(options(2, 10, 1)))
            .await
            .unwrap();
        t0.elapsed()
    };
    for (width, height) in [(16_777_216, 1), (1, 16_777_216)] {
        let png = flat_png(width, height);
        if height == 1 {
            assert!(png.len() < 100_000, "{} bytes", png.len()); // a filter byte per row: 12.5 MB tall
        }
        let mut request = image_request(options(2, 10, 1));
        request.start = Some(image_obs(png));
        reset_peak_rss();
        let before = peak_rss();
        let t0 = Instant::now();
        let result = client.plan_once(request).await;
        let took = t0.elapsed();
        let grew = peak_rss().saturating_sub(before);
        let plan = result.unwrap_or_else(|s| panic!("{width}x{height}: {s:?}"));
        assert_eq!(plan.into_inner().actions.len(), 2 * 3);
        assert!(
            grew < 300 << 20,
            "{width}x{height}: peak RSS grew by {} MB",
            grew >> 20
        );
        assert!(
            took < normal + Duration::from_secs(15),
            "{width}x{height}: {took:?}, a normal plan {normal:?}"
        );
    }
    // One pixel over the limit: refused from the header, at once, naming the limit.
    let mut request = image_request(options(2, 10, 1));
    request.goal = Some(image_obs(flat_png(16_777_217, 1)));
    let t0 = Instant::now();
    let status = client.plan_once(request).await.unwrap_err();
    assert!(t0.elapsed() < Duration::from_secs(1));
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().contains("goal") && status.message().contains("16777216"),
        "{}",
        status.message()
    );
    srv.stop().await.unwrap();
}

/// A decode past its call's deadline: the call ends at the deadline and frees its admission
/// permit then (with `--max-queue 1` the next plan is admitted at once), while
/// the decode finishes on its decode slot.
#[tokio::test]
async fn a_decode_past_the_deadline_frees_the_admission_permit() {
    let srv = TestServer::start(&random_bundle("cosmos"), &["--max-queue", "1"]).await;
    let mut client = srv.client().await;
    // A 4096 x 4096 photo-like image: its decode takes a good part of a second.
    let mut img = image::RgbImage::new(4096, 4096);
    for (x, y, p) in img.enumerate_pixels_mut() {
        let v = (x.wrapping_mul(2_654_435_761) ^ y.wrapping_mul(40_503)) as u8;
        *p = image::Rgb([v, v.wrapping_add(85), v.wrapping_add(170)]);
    }
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let mut slow = tonic::Request::new(proto::PlanRequest {
        start: Some(image_obs(png)),
        ..image_request(options(2, 10, 1))
    });
    slow.set_timeout(Duration::from_millis(100));
    let t0 = Instant::now();
    let status = client.plan_once(slow).await.unwrap_err();
    // The server answers DEADLINE_EXCEEDED just before its reading of the deadline; the
    // client's own timer, started earlier, may fire first (CANCELLED "Timeout expired").
    assert!(
        matches!(status.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{status:?}"
    );
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    // The permit went with the call: the next plan is admitted, not RESOURCE_EXHAUSTED.
    let plan = client.plan_once(image_request(options(2, 10, 2))).await;
    assert!(plan.is_ok(), "{plan:?}");
    srv.stop().await.unwrap();
}
