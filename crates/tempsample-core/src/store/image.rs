//! Encoded image features: the declaration, header checks, decoding and encoding.
//!
//! Pure Rust: zune-jpeg and zune-png decode, jpeg-encoder and png encode, so the core builds
//! from crates.io with no system library. Every function reports failure as a message; the
//! callers wrap it into a [`StoreError`](super::StoreError) naming the feature, episode and
//! frame.

use std::fmt;

use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

/// How the frames of an image feature are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ImageEncoding {
    Jpeg,
    Png,
}

impl ImageEncoding {
    /// Parses the manifest spelling (`"jpeg"`, `"png"`).
    pub fn from_name(name: &str) -> Option<ImageEncoding> {
        match name {
            "jpeg" => Some(ImageEncoding::Jpeg),
            "png" => Some(ImageEncoding::Png),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ImageEncoding::Jpeg => "jpeg",
            ImageEncoding::Png => "png",
        }
    }

    /// The format the bytes start with, from their magic number.
    pub fn sniff(bytes: &[u8]) -> Option<ImageEncoding> {
        if bytes.starts_with(&[0xff, 0xd8, 0xff]) {
            Some(ImageEncoding::Jpeg)
        } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(ImageEncoding::Png)
        } else {
            None
        }
    }
}

impl fmt::Display for ImageEncoding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An image feature's declaration: every frame is one encoded image of exactly this shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ImageSpec {
    pub encoding: ImageEncoding,
    pub height: u32,
    pub width: u32,
    /// 1 (grayscale) or 3 (RGB).
    pub channels: u8,
}

/// The largest side we accept (JPEG's own limit).
pub const MAX_IMAGE_SIDE: u64 = 65_535;

/// What an encoded image's header says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageHeader {
    pub encoding: ImageEncoding,
    pub height: u32,
    pub width: u32,
    pub channels: u8,
}

impl ImageSpec {
    /// Validates `[H, W, C]` and the encoding name of a declaration.
    pub fn new(encoding: &str, shape: &[u64]) -> Result<ImageSpec, String> {
        let encoding = ImageEncoding::from_name(encoding).ok_or_else(|| {
            format!("encoding {encoding:?} is not supported for images; use \"jpeg\" or \"png\"")
        })?;
        let [h, w, c] = shape[..] else {
            return Err(format!(
                "an image feature has shape [H, W, C], got {shape:?}"
            ));
        };
        if !(1..=MAX_IMAGE_SIDE).contains(&h) || !(1..=MAX_IMAGE_SIDE).contains(&w) {
            return Err(format!(
                "image shape {shape:?}: height and width must be 1..={MAX_IMAGE_SIDE}"
            ));
        }
        if c != 1 && c != 3 {
            return Err(format!(
                "image shape {shape:?}: channels must be 1 (grayscale) or 3 (RGB), got {c}"
            ));
        }
        Ok(ImageSpec {
            encoding,
            height: h as u32,
            width: w as u32,
            channels: c as u8,
        })
    }

    /// Bytes of one decoded frame (`H * W * C`).
    pub fn pixel_bytes(&self) -> usize {
        self.height as usize * self.width as usize * usize::from(self.channels)
    }

    fn describe(&self) -> String {
        format!("{}x{}x{}", self.height, self.width, self.channels)
    }

    /// Reads the header of `bytes` and checks format, height, width and channels against the
    /// declaration. Only the header is parsed; the image data is not decoded.
    pub fn check_header(&self, bytes: &[u8]) -> Result<ImageHeader, String> {
        let header = read_header(bytes)?;
        if header.encoding != self.encoding {
            return Err(format!(
                "holds a {} image, the feature is declared {}",
                header.encoding.name().to_uppercase(),
                self.encoding
            ));
        }
        if (header.height, header.width, header.channels)
            != (self.height, self.width, self.channels)
        {
            return Err(format!(
                "image is {}x{}x{} (H x W x C), the feature is declared {}",
                header.height,
                header.width,
                header.channels,
                self.describe()
            ));
        }
        Ok(header)
    }

    /// Decodes `bytes` into `out` (`H * W * C` bytes, row-major HWC). Fails on anything
    /// that is not a complete image of exactly the declared format and shape; `out` may then
    /// hold partial pixels.
    pub fn decode_into(&self, bytes: &[u8], out: &mut [u8]) -> Result<(), String> {
        if out.len() != self.pixel_bytes() {
            return Err(format!(
                "output holds {} bytes, a {} image needs {}",
                out.len(),
                self.describe(),
                self.pixel_bytes()
            ));
        }
        self.check_header(bytes)?;
        match self.encoding {
            ImageEncoding::Jpeg => {
                let mut d =
                    zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), self.options());
                d.decode_into(out)
                    .map_err(|e| format!("JPEG data: {e:?}"))?;
                // zune-jpeg accepts a stream that stops after its last complete MCU; a file
                // cut there (its end-of-image marker lost) is truncated all the same.
                if !jpeg_ends_with_eoi(bytes) {
                    return Err(format!(
                        "JPEG of {} bytes has no end-of-image marker after its last scan \
                         (truncated)",
                        bytes.len()
                    ));
                }
                // A header that passed the check and data that decoded must also fill the
                // declared shape exactly (e.g. a DNL marker could change the height).
                match d.output_buffer_size() {
                    Some(n) if n == out.len() => Ok(()),
                    other => Err(format!(
                        "JPEG decoded to {other:?} bytes, the feature is declared {} ({} bytes)",
                        self.describe(),
                        out.len()
                    )),
                }
            }
            ImageEncoding::Png => {
                let mut d =
                    zune_png::PngDecoder::new_with_options(ZCursor::new(bytes), self.options());
                d.decode_into(out).map_err(|e| format!("PNG data: {e:?}"))?;
                Ok(())
            }
        }
    }

    /// Decoder options: strict (a truncated JPEG is an error, not grey padding), checksums
    /// on (PNG CRC and zlib Adler), sides capped at the declaration so a hostile header
    /// cannot make the decoder allocate more than one declared frame.
    fn options(&self) -> DecoderOptions {
        let out = if self.channels == 1 {
            ColorSpace::Luma
        } else {
            ColorSpace::RGB
        };
        DecoderOptions::new_safe()
            .set_strict_mode(true)
            .set_max_width(self.width as usize)
            .set_max_height(self.height as usize)
            .jpeg_set_out_colorspace(out)
            .png_set_confirm_crc(true)
            .inflate_set_confirm_adler(true)
            .png_set_strip_to_8bit(false)
            .png_set_add_alpha_channel(false)
    }

    /// Encodes one `H * W * C` frame. `quality` (1..=100) applies to JPEG; PNG is lossless.
    pub fn encode(&self, pixels: &[u8], quality: u8) -> Result<Vec<u8>, String> {
        if pixels.len() != self.pixel_bytes() {
            return Err(format!(
                "frame holds {} bytes, a {} image needs {}",
                pixels.len(),
                self.describe(),
                self.pixel_bytes()
            ));
        }
        match self.encoding {
            ImageEncoding::Jpeg => {
                let mut out = Vec::with_capacity(self.pixel_bytes() / 4 + 1024);
                let color = if self.channels == 1 {
                    jpeg_encoder::ColorType::Luma
                } else {
                    jpeg_encoder::ColorType::Rgb
                };
                // jpeg-encoder keeps full-resolution chroma (4:4:4) at quality >= 90 and
                // subsamples 4:2:0 below, as libjpeg's users usually choose.
                jpeg_encoder::Encoder::new(&mut out, quality)
                    .encode(pixels, self.width as u16, self.height as u16, color)
                    .map_err(|e| format!("JPEG encoder: {e}"))?;
                Ok(out)
            }
            ImageEncoding::Png => {
                let mut out = Vec::with_capacity(self.pixel_bytes() / 2 + 1024);
                let mut enc = png::Encoder::new(&mut out, self.width, self.height);
                enc.set_color(if self.channels == 1 {
                    png::ColorType::Grayscale
                } else {
                    png::ColorType::Rgb
                });
                enc.set_depth(png::BitDepth::Eight);
                enc.set_compression(png::Compression::Fast);
                let mut w = enc
                    .write_header()
                    .map_err(|e| format!("PNG encoder: {e}"))?;
                w.write_image_data(pixels)
                    .map_err(|e| format!("PNG encoder: {e}"))?;
                w.finish().map_err(|e| format!("PNG encoder: {e}"))?;
                Ok(out)
            }
        }
    }
}

/// The widest vector instructions the decoders pick on this CPU (runtime detection):
/// zune-jpeg's IDCT and colour conversion use AVX2 when present, zune-png's filters SSE4.1;
/// below that both run their scalar / SSE2 code.
pub fn vector_path() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            "avx2 (zune-jpeg IDCT + colour conversion), sse4.1 (zune-png filters)"
        } else if std::arch::is_x86_feature_detected!("sse4.1") {
            "sse4.1 (zune-png filters), scalar JPEG IDCT"
        } else {
            "sse2 / scalar"
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        "neon (zune-jpeg)"
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        "scalar"
    }
}

/// Whether the JPEG's last end-of-image marker (`ff d9`) follows its last start-of-scan
/// (`ff da`). Inside entropy-coded data `ff` is always followed by `00` or a restart marker,
/// so `ff d9` there is the real end; an earlier one (an EXIF thumbnail's) precedes the main
/// scan. Scans backwards: a complete file is answered within its last few bytes.
fn jpeg_ends_with_eoi(bytes: &[u8]) -> bool {
    let Some(eoi) = bytes.windows(2).rposition(|w| w == [0xff, 0xd9]) else {
        return false;
    };
    !bytes[eoi..].windows(2).any(|w| w == [0xff, 0xda])
}

/// Parses the header of an encoded image (format from the magic number).
pub fn read_header(bytes: &[u8]) -> Result<ImageHeader, String> {
    let Some(encoding) = ImageEncoding::sniff(bytes) else {
        let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
        return Err(format!(
            "{} bytes starting {} are neither JPEG (ff d8 ff) nor PNG (89 50 4e 47 ...)",
            bytes.len(),
            if head.is_empty() {
                "with nothing".to_string()
            } else {
                head.join(" ")
            }
        ));
    };
    // Headers only: nothing is allocated by the image's size, so the limits can be the
    // format's own and a wrong size is reported as such.
    let opts = DecoderOptions::new_safe()
        .set_max_width(MAX_IMAGE_SIDE as usize)
        .set_max_height(MAX_IMAGE_SIDE as usize);
    match encoding {
        ImageEncoding::Jpeg => {
            let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), opts);
            d.decode_headers()
                .map_err(|e| format!("JPEG header: {e:?}"))?;
            let info = d.info().ok_or("JPEG header: no frame header")?;
            Ok(ImageHeader {
                encoding,
                height: u32::from(info.height),
                width: u32::from(info.width),
                channels: info.components,
            })
        }
        ImageEncoding::Png => {
            let mut d = zune_png::PngDecoder::new_with_options(ZCursor::new(bytes), opts);
            d.decode_headers()
                .map_err(|e| format!("PNG header: {e:?}"))?;
            let (w, h) = d.dimensions().ok_or("PNG header: no IHDR")?;
            let depth = d.depth().ok_or("PNG header: no bit depth")?;
            if depth != zune_core::bit_depth::BitDepth::Eight {
                return Err(format!(
                    "PNG has bit depth {depth:?}; image features hold 8-bit images"
                ));
            }
            let colors = d.colorspace().ok_or("PNG header: no colour type")?;
            let channels = match colors {
                ColorSpace::Luma => 1,
                ColorSpace::RGB => 3,
                other => {
                    return Err(format!(
                        "PNG colour type is {other:?}; image features hold grayscale or RGB \
                         (no alpha)"
                    ))
                }
            };
            Ok(ImageHeader {
                encoding,
                height: h as u32,
                width: w as u32,
                channels,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(spec: &ImageSpec) -> Vec<u8> {
        let (h, w, c) = (
            spec.height as usize,
            spec.width as usize,
            spec.channels as usize,
        );
        let mut v = vec![0u8; h * w * c];
        for y in 0..h {
            for x in 0..w {
                for k in 0..c {
                    v[(y * w + x) * c + k] = ((x * 3 + y * 5 + k * 40) % 256) as u8;
                }
            }
        }
        v
    }

    fn psnr(a: &[u8], b: &[u8]) -> f64 {
        let mse: f64 = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
    }

    #[test]
    fn png_round_trip_is_exact() {
        for c in [1u64, 3] {
            let spec = ImageSpec::new("png", &[17, 23, c]).unwrap();
            let px = pattern(&spec);
            let enc = spec.encode(&px, 95).unwrap();
            assert_eq!(ImageEncoding::sniff(&enc), Some(ImageEncoding::Png));
            let mut out = vec![0u8; spec.pixel_bytes()];
            spec.decode_into(&enc, &mut out).unwrap();
            assert_eq!(out, px);
        }
    }

    #[test]
    fn jpeg_round_trip_is_close() {
        for c in [1u64, 3] {
            let spec = ImageSpec::new("jpeg", &[48, 64, c]).unwrap();
            let px = pattern(&spec);
            let enc = spec.encode(&px, 95).unwrap();
            let mut out = vec![0u8; spec.pixel_bytes()];
            spec.decode_into(&enc, &mut out).unwrap();
            let p = psnr(&px, &out);
            assert!(p >= 35.0, "channels {c}: PSNR {p:.1} dB");
        }
    }

    #[test]
    fn header_mismatches_are_named() {
        let spec = ImageSpec::new("jpeg", &[48, 64, 3]).unwrap();
        let enc = spec.encode(&pattern(&spec), 90).unwrap();
        let other = ImageSpec::new("jpeg", &[64, 48, 3]).unwrap();
        let err = other.check_header(&enc).unwrap_err();
        assert!(err.contains("48x64x3") && err.contains("64x48x3"), "{err}");
        let gray = ImageSpec::new("jpeg", &[48, 64, 1]).unwrap();
        assert!(gray.check_header(&enc).unwrap_err().contains("x3"));
        let png = ImageSpec::new("png", &[48, 64, 3]).unwrap();
        assert!(png.check_header(&enc).unwrap_err().contains("JPEG"));
        assert!(spec.check_header(b"hello").unwrap_err().contains("neither"));
        assert!(spec.check_header(b"").unwrap_err().contains("nothing"));
        // A header declaring a bigger image than the feature fails the check, not an allocation.
        let mut out = vec![0u8; other.pixel_bytes()];
        assert!(other.decode_into(&enc, &mut out).is_err());
    }

    #[test]
    fn corrupt_images_fail_to_decode() {
        for enc_name in ["jpeg", "png"] {
            let spec = ImageSpec::new(enc_name, &[40, 56, 3]).unwrap();
            let enc = spec.encode(&pattern(&spec), 95).unwrap();
            let mut out = vec![0u8; spec.pixel_bytes()];
            for cut in [1, 10, enc.len() / 2, enc.len() - 3] {
                assert!(
                    spec.decode_into(&enc[..cut], &mut out).is_err(),
                    "{enc_name} truncated to {cut} of {} bytes decoded",
                    enc.len()
                );
            }
            if enc_name == "png" {
                // Every data bit is under the CRC and the Adler checksum.
                let mut flipped = enc.clone();
                let at = flipped.len() / 2;
                flipped[at] ^= 0x10;
                assert!(spec.decode_into(&flipped, &mut out).is_err());
            }
        }
    }

    #[test]
    fn declarations_are_validated() {
        assert!(ImageSpec::new("webp", &[2, 2, 3]).is_err());
        assert!(ImageSpec::new("png", &[2, 2]).is_err());
        assert!(ImageSpec::new("png", &[2, 2, 4]).is_err());
        assert!(ImageSpec::new("png", &[70_000, 2, 3]).is_err());
        assert_eq!(ImageSpec::new("png", &[2, 5, 3]).unwrap().pixel_bytes(), 30);
    }
}
