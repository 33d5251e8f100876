//! Photos in and pictures out: decoding with size limits (a 12000x12000 upload is refused
//! before any pixel buffer is allocated), conversion of any depth/colour type to RGB f32, and
//! PNG encoding of renders.

use std::io::Cursor;

use image::{DynamicImage, ImageReader, Limits};

use crate::error::{Result, SmirkError};

/// Largest side accepted, and largest pixel count (about 40 megapixels).
pub const MAX_SIDE: u32 = 8192;
pub const MAX_PIXELS: u64 = 40_000_000;

/// An RGB photo, row-major HWC, values in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// `(v.clamp(0, 1) · 255).round() as u8` for every `v`, without `roundf`: a libm call per value
/// on x86_64's baseline and in wasm, most of the time of converting a photo (which every
/// `reconstruct` does once). The clamped value is ≥ 0, so rounding half away from zero is its
/// truncation plus one where the (exact) fraction is ≥ ½.
pub(crate) fn to_byte(v: f32) -> u8 {
    let x = v.clamp(0.0, 1.0) * 255.0;
    let t = x as u8;
    t + u8::from(x - t as f32 >= 0.5)
}

fn check_size(width: u64, height: u64) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(SmirkError::Invalid(format!(
            "image is empty ({width}x{height})"
        )));
    }
    if width > MAX_SIDE as u64 || height > MAX_SIDE as u64 || width * height > MAX_PIXELS {
        return Err(SmirkError::Invalid(format!(
            "image is {width}x{height}; the limit is {MAX_SIDE} pixels a side and {MAX_PIXELS} pixels in all — downscale it first"
        )));
    }
    Ok(())
}

/// Decode PNG, JPEG, WebP or BMP bytes with the size limits.
fn decode_dynamic(bytes: &[u8]) -> Result<DynamicImage> {
    if bytes.is_empty() {
        return Err(SmirkError::format("image", "no bytes"));
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| SmirkError::format("image", e.to_string()))?;
    if reader.format().is_none() {
        return Err(SmirkError::format(
            "image",
            "not an image (PNG, JPEG, WebP or BMP expected)",
        ));
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| SmirkError::format("image", format!("unreadable header: {e}")))?;
    check_size(w as u64, h as u64)?;
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| SmirkError::format("image", e.to_string()))?;
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    limits.max_alloc = Some(MAX_PIXELS * 16);
    reader.limits(limits);
    let img = reader
        .decode()
        .map_err(|e| SmirkError::format("image", e.to_string()))?;
    Ok(img)
}

/// Decode to opaque interleaved RGBA bytes, width and height: what
/// `RgbImage::decode(bytes)?.to_rgba8()` gives, without the photo as floats between where
/// it is 8-bit already.
pub fn decode_rgba8(bytes: &[u8]) -> Result<(Vec<u8>, usize, usize)> {
    let img = decode_dynamic(bytes)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let opaque = |src: &[u8], stride: usize| {
        let mut out = vec![255u8; w * h * 4];
        for (o, p) in out.chunks_exact_mut(4).zip(src.chunks_exact(stride)) {
            (o[0], o[1], o[2]) = (p[0], p[1], p[2]);
        }
        out
    };
    let out = match &img {
        DynamicImage::ImageRgb8(b) => opaque(b.as_raw(), 3),
        DynamicImage::ImageRgba8(b) => opaque(b.as_raw(), 4),
        DynamicImage::ImageLuma8(_) | DynamicImage::ImageLumaA8(_) => {
            opaque(img.to_rgb8().as_raw(), 3)
        }
        _ => RgbImage::from_dynamic(&img).to_rgba8(),
    };
    Ok((out, w, h))
}

impl RgbImage {
    /// Decode PNG, JPEG, WebP or BMP bytes. Grayscale is expanded to RGB, alpha is dropped,
    /// 16-bit and float images are scaled to [0, 1].
    pub fn decode(bytes: &[u8]) -> Result<Self> {
        Ok(Self::from_dynamic(&decode_dynamic(bytes)?))
    }

    fn from_dynamic(img: &DynamicImage) -> Self {
        let rgb = img.to_rgb32f();
        RgbImage {
            width: rgb.width() as usize,
            height: rgb.height() as usize,
            data: rgb.into_raw(),
        }
    }

    /// From interleaved RGBA8 (canvas `ImageData`) or RGB8 pixels.
    pub fn from_u8(data: &[u8], width: usize, height: usize, channels: usize) -> Result<Self> {
        Ok(Pixels::with_channels(data, width, height, channels)?.to_rgb_image())
    }

    /// From interleaved RGBA8 or RGB8 pixels, the channel count told by the length (what a
    /// caller with `{data, width, height}` has); any other length is an error naming both.
    pub fn from_pixels(data: &[u8], width: usize, height: usize) -> Result<Self> {
        Ok(Pixels::new(data, width, height)?.to_rgb_image())
    }

    /// As 8-bit RGB (rounded, clamped).
    pub fn to_u8(&self) -> Vec<u8> {
        self.data.iter().map(|&v| to_byte(v)).collect()
    }

    /// As interleaved 8-bit RGBA, opaque (what a canvas `ImageData` holds).
    pub fn to_rgba8(&self) -> Vec<u8> {
        let mut out = vec![255u8; self.data.len() / 3 * 4];
        for (o, p) in out.chunks_exact_mut(4).zip(self.data.chunks_exact(3)) {
            for (o, &v) in o.iter_mut().zip(p) {
                *o = to_byte(v);
            }
        }
        out
    }

    /// From a planar CHW RGB buffer (renders, network outputs).
    pub fn from_chw(chw: &[f32], width: usize, height: usize) -> Result<Self> {
        let n = width * height;
        if chw.len() != 3 * n {
            return Err(SmirkError::shape(
                "CHW image",
                format!("3x{height}x{width}"),
                format!("{} values", chw.len()),
            ));
        }
        let data = (0..n)
            .flat_map(|i| [chw[i], chw[n + i], chw[2 * n + i]])
            .collect();
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Planar CHW copy (the networks' layout).
    pub fn to_chw(&self) -> Vec<f32> {
        let n = self.width * self.height;
        let mut out = vec![0.0; 3 * n];
        for (i, p) in self.data.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * n + i] = p[c];
            }
        }
        out
    }

    /// Encode as PNG.
    pub fn to_png(&self) -> Result<Vec<u8>> {
        rgb8_png(self.to_u8(), self.width, self.height)
    }
}

/// Interleaved 8-bit RGB or RGBA pixels of a photo (a canvas's `ImageData`), size checked;
/// alpha is ignored. Read as `byte / 255`, the values [`RgbImage::from_u8`] makes of them.
#[derive(Clone, Copy)]
pub struct Pixels<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    channels: usize,
}

/// Its size, not its millions of bytes.
impl std::fmt::Debug for Pixels<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Pixels({}x{}x{})",
            self.width, self.height, self.channels
        )
    }
}

impl<'a> Pixels<'a> {
    /// RGBA8 or RGB8, the channel count told by the length; any other length is an error
    /// naming both.
    pub fn new(data: &'a [u8], width: usize, height: usize) -> Result<Self> {
        let n = width.saturating_mul(height);
        let channels = if n > 0 && data.len() == n.saturating_mul(3) {
            3
        } else {
            4
        };
        Self::with_channels(data, width, height, channels)
    }

    /// `channels` (3 or 4) bytes a pixel.
    pub fn with_channels(
        data: &'a [u8],
        width: usize,
        height: usize,
        channels: usize,
    ) -> Result<Self> {
        check_size(width as u64, height as u64)?;
        if !(channels == 3 || channels == 4) || data.len() != width * height * channels {
            return Err(SmirkError::shape(
                "image pixels",
                format!("{width}x{height}x3 or x4 bytes"),
                format!("{} bytes", data.len()),
            ));
        }
        Ok(Pixels {
            data,
            width,
            height,
            channels,
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Bytes a pixel: 3 or 4.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// The interleaved bytes.
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// As an [`RgbImage`] (the whole photo widened to f32).
    pub fn to_rgb_image(&self) -> RgbImage {
        // Filled in place: a flat_map's collect cannot size its buffer and regrows it.
        let mut out = vec![0.0f32; self.width * self.height * 3];
        for (o, p) in out
            .chunks_exact_mut(3)
            .zip(self.data.chunks_exact(self.channels))
        {
            for (o, &c) in o.iter_mut().zip(p) {
                *o = byte_value(c);
            }
        }
        RgbImage {
            width: self.width,
            height: self.height,
            data: out,
        }
    }
}

/// Encode interleaved RGB bytes as PNG.
fn rgb8_png(rgb: Vec<u8>, width: usize, height: usize) -> Result<Vec<u8>> {
    let buf = image::RgbImage::from_raw(width as u32, height as u32, rgb)
        .ok_or_else(|| SmirkError::Invalid("image buffer size".into()))?;
    let mut out = Vec::new();
    buf.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| SmirkError::format("png", e.to_string()))?;
    Ok(out)
}

/// Encode interleaved RGBA bytes as an RGB PNG (alpha dropped): what [`RgbImage::to_png`]
/// writes of the same picture.
pub fn rgba8_to_rgb_png(rgba: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
    Pixels::with_channels(rgba, width, height, 4)?;
    let rgb = rgba.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]);
    rgb8_png(rgb.collect(), width, height)
}

/// A byte's value in [0, 1], as every conversion from bytes makes it.
pub(crate) fn byte_value(c: u8) -> f32 {
    c as f32 / 255.0
}

/// A photo as the pipeline reads it: an [`RgbImage`]'s floats, or the bytes a caller has,
/// read where they are sampled — widening a 2048² photo to floats, and the overlay back to
/// bytes, cost more than a whole `reconstruct` in wasm, and 50 MB of a heap that never shrinks.
/// The two give the same results for the same photo (`to_byte(byte_value(c)) == c`).
#[derive(Debug, Clone, Copy)]
pub enum Photo<'a> {
    Float(&'a RgbImage),
    Bytes(Pixels<'a>),
}

impl Photo<'_> {
    pub fn width(&self) -> usize {
        match self {
            Photo::Float(i) => i.width,
            Photo::Bytes(p) => p.width,
        }
    }

    pub fn height(&self) -> usize {
        match self {
            Photo::Float(i) => i.height,
            Photo::Bytes(p) => p.height,
        }
    }
}

impl<'a> From<&'a RgbImage> for Photo<'a> {
    fn from(image: &'a RgbImage) -> Self {
        Photo::Float(image)
    }
}

impl<'a> From<Pixels<'a>> for Photo<'a> {
    fn from(pixels: Pixels<'a>) -> Self {
        Photo::Bytes(pixels)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn to_byte_rounds_as_roundf() {
        let by_libm = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        // Every 2^-24 step of [0, 1], and every float within 64 ulps of each half-way point.
        let steps = (0..=1u32 << 24).map(|i| i as f32 / (1u32 << 24) as f32);
        let halves = (0..255).flat_map(|k| {
            let h = (k as f32 + 0.5) / 255.0;
            (-64..=64).map(move |d| f32::from_bits((h.to_bits() as i32 + d) as u32))
        });
        let odd = [
            -1.0,
            -0.0,
            1.0,
            1.5,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            1e-45,
        ];
        for v in steps.chain(halves).chain(odd) {
            assert_eq!(to_byte(v), by_libm(v), "{v:e}");
        }
    }

    fn png(img: DynamicImage) -> Vec<u8> {
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn grayscale_16bit_and_alpha_become_rgb() {
        let g = png(DynamicImage::ImageLuma16(image::ImageBuffer::from_pixel(
            4,
            3,
            image::Luma([65535u16]),
        )));
        let img = RgbImage::decode(&g).unwrap();
        assert_eq!((img.width, img.height, img.data.len()), (4, 3, 36));
        assert!(img.data.iter().all(|&v| (v - 1.0).abs() < 1e-6));
        let a = png(DynamicImage::ImageRgba8(image::ImageBuffer::from_pixel(
            2,
            2,
            image::Rgba([255u8, 0, 0, 7]),
        )));
        let img = RgbImage::decode(&a).unwrap();
        assert_eq!(&img.data[..3], &[1.0, 0.0, 0.0]);
    }

    #[test]
    fn not_images_and_huge_images_are_refused() {
        assert!(RgbImage::decode(b"").is_err());
        assert!(RgbImage::decode(b"hello, this is text").is_err());
        let big = png(DynamicImage::ImageLuma8(image::ImageBuffer::new(9000, 1)));
        let e = RgbImage::decode(&big).unwrap_err().to_string();
        assert!(e.contains("limit"), "{e}");
        let ok = png(DynamicImage::ImageLuma8(image::ImageBuffer::new(8, 8)));
        assert!(RgbImage::decode(&ok[..ok.len() / 2]).is_err());
    }

    /// A valid PNG header claiming `w x h` (the pixel data is never reached).
    fn png_header(w: u32, h: u32) -> Vec<u8> {
        fn crc32(bytes: &[u8]) -> u32 {
            let mut c = !0u32;
            for &b in bytes {
                c ^= b as u32;
                for _ in 0..8 {
                    c = if c & 1 != 0 {
                        0xEDB8_8320 ^ (c >> 1)
                    } else {
                        c >> 1
                    };
                }
            }
            !c
        }
        let chunk = |out: &mut Vec<u8>, kind: &[u8], data: &[u8]| {
            let body: Vec<u8> = kind.iter().chain(data).copied().collect();
            out.extend((data.len() as u32).to_be_bytes());
            out.extend(&body);
            out.extend(crc32(&body).to_be_bytes());
        };
        let mut ihdr = w.to_be_bytes().to_vec();
        ihdr.extend(h.to_be_bytes());
        ihdr.extend([8, 2, 0, 0, 0]);
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        chunk(&mut out, b"IHDR", &ihdr);
        chunk(&mut out, b"IDAT", &[]);
        chunk(&mut out, b"IEND", &[]);
        out
    }

    #[test]
    fn a_12000_square_photo_is_refused_from_its_header() {
        let e = RgbImage::decode(&png_header(12000, 12000))
            .unwrap_err()
            .to_string();
        assert!(e.contains("12000x12000") && e.contains("downscale"), "{e}");
        // The same header at a sane size gets past the size check (and fails on missing data).
        let e = RgbImage::decode(&png_header(64, 64))
            .unwrap_err()
            .to_string();
        assert!(!e.contains("limit"), "{e}");
    }

    #[test]
    fn pixels_are_rgb_or_rgba_by_length() {
        let rgb = RgbImage::from_pixels(&[255, 0, 0, 0, 255, 0], 2, 1).unwrap();
        let rgba = RgbImage::from_pixels(&[255, 0, 0, 9, 0, 255, 0, 9], 2, 1).unwrap();
        assert_eq!(rgb, rgba);
        let e = RgbImage::from_pixels(&[0; 99], 10, 10)
            .unwrap_err()
            .to_string();
        assert!(e.contains("10x10") && e.contains("99 bytes"), "{e}");
        assert!(RgbImage::from_pixels(&[], 0, 0).is_err());
        let px = Pixels::new(&[255, 0, 0, 9, 0, 255, 0, 9], 2, 1).unwrap();
        assert_eq!((px.width(), px.height(), px.channels()), (2, 1, 4));
        assert_eq!(format!("{px:?}"), "Pixels(2x1x4)");
        assert_eq!(px.to_rgb_image(), rgb);
        assert!(Pixels::new(&[0; 99], 10, 10).is_err());
        assert!(Pixels::with_channels(&[0; 8], 2, 1, 2).is_err());
    }

    #[test]
    fn decoding_to_bytes_is_decoding_to_floats_then_to_bytes() {
        use image::{ImageBuffer, Luma, LumaA, Rgb, Rgba};
        let (w, h) = (23u32, 11u32);
        let v = |x: u32, y: u32, c: u32| ((x * 37 + y * 101 + c * 53) % 256) as u8;
        let v16 = |x: u32, y: u32, c: u32| ((x * 3701 + y * 10103 + c * 5309) % 65536) as u16;
        let images = [
            DynamicImage::ImageLuma8(ImageBuffer::from_fn(w, h, |x, y| Luma([v(x, y, 0)]))),
            DynamicImage::ImageLumaA8(ImageBuffer::from_fn(w, h, |x, y| {
                LumaA([v(x, y, 0), v(x, y, 1)])
            })),
            DynamicImage::ImageRgb8(ImageBuffer::from_fn(w, h, |x, y| {
                Rgb([0, 1, 2].map(|c| v(x, y, c)))
            })),
            DynamicImage::ImageRgba8(ImageBuffer::from_fn(w, h, |x, y| {
                Rgba([0, 1, 2, 3].map(|c| v(x, y, c)))
            })),
            DynamicImage::ImageRgb16(ImageBuffer::from_fn(w, h, |x, y| {
                Rgb([0, 1, 2].map(|c| v16(x, y, c)))
            })),
            DynamicImage::ImageLumaA16(ImageBuffer::from_fn(w, h, |x, y| {
                LumaA([v16(x, y, 0), v16(x, y, 1)])
            })),
        ];
        for img in images {
            let bytes = png(img.clone());
            let want = RgbImage::decode(&bytes).unwrap().to_rgba8();
            let (got, gw, gh) = decode_rgba8(&bytes).unwrap();
            assert_eq!((gw, gh), (w as usize, h as usize));
            assert!(got == want, "{:?}", img.color());
        }
        assert!(decode_rgba8(b"not an image").is_err());
    }

    #[test]
    fn an_rgba_png_is_the_rgb_images_png() {
        let img = RgbImage {
            width: 3,
            height: 2,
            data: (0..18).map(|i| i as f32 / 17.0).collect(),
        };
        let png = rgba8_to_rgb_png(&img.to_rgba8(), 3, 2).unwrap();
        assert_eq!(png, img.to_png().unwrap());
        assert!(rgba8_to_rgb_png(&[0; 23], 3, 2).is_err());
    }

    #[test]
    fn rgba8_is_rounded_clamped_and_opaque() {
        let img = RgbImage {
            width: 2,
            height: 1,
            data: vec![0.0, 0.5, 1.0, -1.0, 2.0, 0.2],
        };
        assert_eq!(img.to_rgba8(), vec![0, 128, 255, 255, 0, 255, 51, 255]);
        let back = RgbImage::from_u8(&img.to_rgba8(), 2, 1, 4).unwrap();
        assert_eq!(back.to_u8(), img.to_u8());
    }

    #[test]
    fn chw_round_trip() {
        let img = RgbImage {
            width: 2,
            height: 1,
            data: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
        };
        let back = RgbImage::from_chw(&img.to_chw(), 2, 1).unwrap();
        assert_eq!(back, img);
    }
}
