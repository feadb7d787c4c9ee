//! Start/goal observations: image decoding (with decompression-bomb limits), resizing to the
//! tokenizer's input size, and PNG encoding of decoded plan frames.

use std::io::Cursor;

use image::{imageops::FilterType, ImageReader, RgbImage};
use tch::{Kind, Tensor};

use crate::error::{PlannerError, Result};

/// An observation in the form the sampler consumes.
#[derive(Debug, Clone, PartialEq)]
pub enum Observation {
    /// `[3, H, W]` float pixels in [-1, 1] at the tokenizer's input size (row-major).
    Pixels {
        height: u32,
        width: u32,
        chw: Vec<f32>,
    },
    /// One latent frame of the bundle's `latent_shape`, already scaled (diffusion space).
    Latent(Vec<f32>),
}

#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    pub max_pixels: u64,
    pub max_bytes: u64,
}

/// Why an image was refused; the caller names the field it came in.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    #[error("encoded image is {bytes} bytes, limit {limit}")]
    TooManyBytes { bytes: u64, limit: u64 },
    #[error("cannot read image: {0}")]
    Unreadable(String),
    #[error("not a PNG or JPEG image")]
    NotPngOrJpeg,
    #[error("corrupt image header: {0}")]
    CorruptHeader(String),
    #[error("image is {width}x{height} = {pixels} pixels, must be 1..={limit}")]
    Pixels {
        width: u32,
        height: u32,
        pixels: u64,
        limit: u64,
    },
    #[error("raw image has {bytes} bytes, expected width*height*3 = {expected}")]
    RawLength { bytes: usize, expected: usize },
    #[error("corrupt image: {0}")]
    Corrupt(String),
}

/// Decodes PNG/JPEG bytes into RGB8, refusing images over the pixel limit before allocating them.
pub fn decode_image(bytes: &[u8], limits: ImageLimits) -> Result<RgbImage, ImageError> {
    if bytes.len() as u64 > limits.max_bytes {
        return Err(ImageError::TooManyBytes {
            bytes: bytes.len() as u64,
            limit: limits.max_bytes,
        });
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ImageError::Unreadable(e.to_string()))?;
    if !matches!(
        reader.format(),
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg)
    ) {
        return Err(ImageError::NotPngOrJpeg);
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| ImageError::CorruptHeader(e.to_string()))?;
    check_pixels(w, h, limits)?;
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .expect("cursor read cannot fail");
    let mut lim = image::Limits::default();
    lim.max_image_width = Some(w);
    lim.max_image_height = Some(h);
    lim.max_alloc = Some(limits.max_pixels.saturating_mul(8).max(1 << 20));
    reader.limits(lim);
    let img = reader
        .decode()
        .map_err(|e| ImageError::Corrupt(e.to_string()))?;
    Ok(img.to_rgb8())
}

pub fn check_pixels(width: u32, height: u32, limits: ImageLimits) -> Result<(), ImageError> {
    let pixels = width as u64 * height as u64;
    if width == 0 || height == 0 || pixels > limits.max_pixels {
        return Err(ImageError::Pixels {
            width,
            height,
            pixels,
            limit: limits.max_pixels,
        });
    }
    Ok(())
}

/// Wraps raw interleaved RGB8 pixels, checking that the buffer matches width*height*3.
pub fn raw_image(
    width: u32,
    height: u32,
    rgb8: Vec<u8>,
    limits: ImageLimits,
) -> Result<RgbImage, ImageError> {
    check_pixels(width, height, limits)?;
    let expected = width as usize * height as usize * 3;
    if rgb8.len() != expected {
        return Err(ImageError::RawLength {
            bytes: rgb8.len(),
            expected,
        });
    }
    Ok(RgbImage::from_raw(width, height, rgb8).expect("length checked"))
}

/// `image::imageops::resize` filters columns first, into a `w_in x h_out` buffer of RGBA float
/// pixels (16 bytes each): for a very wide image (16777216 x 1, 49 kB as a PNG) that is 17 GB.
/// Past this size the image is resized transposed instead (the same separable filter, its two
/// passes in the other order, `h_in x w_out`), so that memory stays within the decoded image's
/// own size plus this.
const MAX_RESIZE_BUFFER_BYTES: u64 = 64 << 20;

/// Past this downscale on an axis the triangle filter's support (twice the factor, per output
/// pixel) makes the resize's work grow with it: the axis is first averaged over boxes of whole
/// pixels down to this factor. No camera image comes near it (64 x 256 = 16384 pixels a side for
/// a 64-pixel tokenizer input), so ordinary images take the library's path unchanged.
const MAX_FILTER_DOWNSCALE: u32 = 256;

/// Triangle-filter resize to `width x height`, bounded in memory (`MAX_RESIZE_BUFFER_BYTES`) and
/// in work (`MAX_FILTER_DOWNSCALE`).
pub fn resize(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let box_of = |from: u32, to: u32| (from / to.max(1) / MAX_FILTER_DOWNSCALE).max(1);
    let (kx, ky) = (box_of(img.width(), width), box_of(img.height(), height));
    let shrunk;
    let img = if kx > 1 || ky > 1 {
        shrunk = box_shrink(img, kx, ky);
        &shrunk
    } else {
        img
    };
    let columns_first = img.width() as u64 * height as u64 * 16;
    let rows_first = img.height() as u64 * width as u64 * 16;
    if columns_first <= MAX_RESIZE_BUFFER_BYTES || columns_first <= rows_first {
        return image::imageops::resize(img, width, height, FilterType::Triangle);
    }
    let transposed = image::imageops::rotate90(img);
    let resized = image::imageops::resize(&transposed, height, width, FilterType::Triangle);
    image::imageops::rotate270(&resized)
}

/// The mean of each `kx x ky` box of pixels (the last ones on an edge partial), rounded.
fn box_shrink(img: &RgbImage, kx: u32, ky: u32) -> RgbImage {
    let (w, h) = (img.width().div_ceil(kx), img.height().div_ceil(ky));
    let mut sums = vec![[0u64; 4]; w as usize]; // three channels and the count, one output row
    let mut out = RgbImage::new(w, h);
    let row_bytes = 3 * img.width() as usize;
    for oy in 0..h {
        sums.iter_mut().for_each(|s| *s = [0; 4]);
        for y in oy * ky..((oy + 1) * ky).min(img.height()) {
            let row = &img.as_raw()[y as usize * row_bytes..(y as usize + 1) * row_bytes];
            for (x, p) in row.chunks_exact(3).enumerate() {
                let s = &mut sums[x / kx as usize];
                for c in 0..3 {
                    s[c] += p[c] as u64;
                }
                s[3] += 1;
            }
        }
        for (ox, s) in sums.iter().enumerate() {
            let mean = |c: usize| ((s[c] + s[3] / 2) / s[3]) as u8;
            out.put_pixel(ox as u32, oy, image::Rgb([mean(0), mean(1), mean(2)]));
        }
    }
    out
}

/// Resizes to the tokenizer's input size and maps uint8 to [-1, 1] (`2x/255 - 1`), CHW order.
pub fn to_pixels(img: &RgbImage, height: u32, width: u32) -> Observation {
    let resized;
    let img = if img.width() == width && img.height() == height {
        img
    } else {
        resized = resize(img, width, height);
        &resized
    };
    let plane = (width * height) as usize;
    let mut chw = vec![0f32; 3 * plane];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            chw[c * plane + i] = p.0[c] as f32 / 255.0 * 2.0 - 1.0;
        }
    }
    Observation::Pixels { height, width, chw }
}

/// `[3, H, W]` float in [-1, 1] -> PNG bytes.
pub fn frame_to_png(frame: &Tensor) -> Result<Vec<u8>> {
    let size = frame.size();
    let (h, w) = (size[1] as u32, size[2] as u32);
    let hwc = ((frame.clamp(-1.0, 1.0) + 1.0) * 127.5)
        .round()
        .to_kind(Kind::Uint8)
        .permute([1, 2, 0])
        .contiguous()
        .to_device(tch::Device::Cpu);
    let mut data = vec![0u8; hwc.numel()];
    hwc.copy_data(&mut data, hwc.numel());
    let img = RgbImage::from_raw(w, h, data).expect("shape checked");
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(PlannerError::PngEncoding)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_very_wide_image_resizes_transposed_to_the_same_pixels() {
        // Columns-first would need 1_048_576 x 64 x 16 bytes = 1 GiB of buffer, and each output
        // pixel a filter over 32768 inputs: boxes of 64 first, then the library's resize.
        let wide = RgbImage::from_fn(1 << 20, 1, |x, _| image::Rgb([(x >> 12) as u8, 7, 200]));
        let small = resize(&wide, 64, 64);
        assert_eq!(small.dimensions(), (64, 64));
        assert_eq!(small.get_pixel(0, 0).0[1..], [7, 200]);
        let boxes = box_shrink(
            &RgbImage::from_fn(5, 2, |x, y| image::Rgb([(x + 10 * y) as u8, 0, 0])),
            2,
            2,
        );
        assert_eq!(boxes.dimensions(), (3, 1));
        // (0+1+10+11)/4 = 5.5 -> 6, (2+3+12+13)/4 = 7.5 -> 8, (4+14)/2 = 9
        assert_eq!(
            boxes.pixels().map(|p| p.0[0]).collect::<Vec<_>>(),
            vec![6, 8, 9]
        );
        // The same filter in the other order: within one level of the columns-first result,
        // checked on a wide image small enough for both.
        let modest = RgbImage::from_fn(4096, 3, |x, y| {
            image::Rgb([(x % 251) as u8, (y * 90) as u8, 3])
        });
        let direct = image::imageops::resize(&modest, 64, 64, FilterType::Triangle);
        let transposed = image::imageops::rotate270(&image::imageops::resize(
            &image::imageops::rotate90(&modest),
            64,
            64,
            FilterType::Triangle,
        ));
        for (a, b) in direct.pixels().zip(transposed.pixels()) {
            for c in 0..3 {
                assert!((a.0[c] as i32 - b.0[c] as i32).abs() <= 1, "{a:?} vs {b:?}");
            }
        }
        // Ordinary images take the library's path unchanged.
        let photo = RgbImage::from_fn(640, 480, |x, y| image::Rgb([x as u8, y as u8, 9]));
        assert_eq!(
            resize(&photo, 64, 64),
            image::imageops::resize(&photo, 64, 64, FilterType::Triangle)
        );
    }

    const LIMITS: ImageLimits = ImageLimits {
        max_pixels: 64 * 64,
        max_bytes: 1 << 20,
    };

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn decodes_resizes_and_scales() {
        let img = decode_image(&png(40, 20), LIMITS).unwrap();
        let Observation::Pixels { chw, .. } = to_pixels(&img, 16, 16) else {
            panic!()
        };
        assert_eq!(chw.len(), 3 * 16 * 16);
        assert!(chw.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    #[test]
    fn rejects_corrupt_oversized_and_mismatched_images() {
        let mut bad = png(8, 8);
        bad.truncate(bad.len() / 2);
        assert!(matches!(
            decode_image(&bad, LIMITS),
            Err(ImageError::Corrupt(_))
        ));
        assert_eq!(
            decode_image(b"not an image", LIMITS),
            Err(ImageError::NotPngOrJpeg)
        );
        assert_eq!(
            decode_image(&png(100, 100), LIMITS),
            Err(ImageError::Pixels {
                width: 100,
                height: 100,
                pixels: 10_000,
                limit: 4096
            })
        );
        assert_eq!(
            raw_image(2, 2, vec![0; 11], LIMITS),
            Err(ImageError::RawLength {
                bytes: 11,
                expected: 12
            })
        );
        assert!(raw_image(2, 2, vec![0; 12], LIMITS).is_ok());
    }
}
