//! Times the decode and resize of extreme-aspect images (docs/operations.md, "Security"):
//! `cargo run --release -p cvp-planner --example decode_timing`.
use cvp_planner::observation::{decode_image, to_pixels, ImageLimits};
use std::time::Instant;
fn main() {
    for (w, h) in [(16_777_216, 1), (1, 16_777_216), (4096, 4096)] {
        time(w, h);
    }
}
fn time(w: u32, h: u32) {
    let img = image::GrayImage::new(w, h);
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let limits = ImageLimits {
        max_pixels: 16_777_216,
        max_bytes: 16 << 20,
    };
    let t0 = Instant::now();
    let rgb = decode_image(&png, limits).unwrap();
    let t1 = Instant::now();
    let _ = to_pixels(&rgb, 64, 64);
    let t2 = Instant::now();
    println!(
        "{w}x{h} ({} bytes): decode {:?}, resize to 64x64 {:?}",
        png.len(),
        t1 - t0,
        t2 - t1
    );
}
