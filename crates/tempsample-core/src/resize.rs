//! Antialiased bilinear resizing of uint8 images, as Pillow's `Image.resize(size, BILINEAR)`.
//!
//! The filter is the triangle `max(0, 1 - |x|)`, widened by the scale factor when an axis
//! shrinks (so every source pixel contributes: antialiasing), normalised per output pixel.
//! Pixel centres sit at `i + 0.5` on both grids. The weights are rounded to 22-bit fixed point
//! and the image is filtered along the width first, rounded to uint8, then along the height;
//! an axis whose size does not change is copied. These are the steps of Pillow's
//! `Resample.c` (`ImagingResample` with 8-bit data), so the output equals Pillow's wherever
//! Pillow also filters the width first (e.g. 224x224 -> 96x96, 480x640 -> 224x224). Recent
//! Pillow filters the height first when the height shrinks much more than the width; the
//! rounding between the passes then differs by at most 1 (tests/test_resize.py).
//!
//! Images are `[H, W, C]` bytes (any `C >= 1`); the output is `[h, w, C]` or, for torch's
//! channels-first layout, `[C, h, w]`. [`Resizer::resize_batch`] spreads images over the
//! engine's pool; all of it runs without Python.

use crate::error::{Result, SampleError};
use crate::parallel;

/// Fractional bits of the fixed-point weights (Pillow's `PRECISION_BITS` for 8-bit images).
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Where the output channels go.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// `[h, w, C]`, the stored layout.
    Hwc,
    /// `[C, h, w]`, torchvision's.
    Chw,
}

/// The weights of one axis: for output pixel `o`, source pixels `start[o] ..
/// start[o] + len[o]` with weights `weights[o * ksize ..][.. len[o]]`.
#[derive(Clone, Debug)]
struct Axis {
    start: Vec<usize>,
    len: Vec<usize>,
    ksize: usize,
    weights: Vec<i32>,
    /// In and out sizes are equal: the axis is copied, not filtered.
    identity: bool,
}

impl Axis {
    fn new(input: usize, output: usize) -> Axis {
        let scale = input as f64 / output as f64;
        let filter_scale = scale.max(1.0);
        let support = filter_scale; // the triangle's support is 1
        let ksize = support.ceil() as usize * 2 + 1;
        let mut start = Vec::with_capacity(output);
        let mut len = Vec::with_capacity(output);
        let mut weights = vec![0i32; output * ksize];
        let mut k = vec![0f64; ksize];
        for o in 0..output {
            let center = (o as f64 + 0.5) * scale;
            // Pillow truncates toward zero and then clamps at 0, which is the same as this.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = (((center + support + 0.5) as i64).max(0) as usize).min(input);
            let n = hi.saturating_sub(lo);
            let mut total = 0.0;
            for (i, w) in k.iter_mut().enumerate().take(n) {
                let x = ((i + lo) as f64 - center + 0.5) / filter_scale;
                *w = (1.0 - x.abs()).max(0.0);
                total += *w;
            }
            for (i, w) in k.iter().enumerate().take(n) {
                let w = if total != 0.0 { w / total } else { 0.0 };
                let fixed = w * f64::from(1u32 << PRECISION_BITS);
                // Round half away from zero (the weights are never negative here).
                weights[o * ksize + i] = (fixed + 0.5) as i32;
            }
            start.push(lo);
            len.push(n);
        }
        Axis {
            start,
            len,
            ksize,
            weights,
            identity: input == output,
        }
    }

    #[inline]
    fn taps(&self, o: usize) -> (usize, &[i32]) {
        let at = o * self.ksize;
        (self.start[o], &self.weights[at..at + self.len[o]])
    }
}

#[inline(always)]
fn to_u8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes images of one size to another; build once, use for every image.
#[derive(Clone, Debug)]
pub struct Resizer {
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
    channels: usize,
    rows: Axis,
    cols: Axis,
}

impl Resizer {
    /// From `[in_h, in_w, channels]` images to `[out_h, out_w]`; every size must be >= 1.
    pub fn new(
        in_h: usize,
        in_w: usize,
        channels: usize,
        out_h: usize,
        out_w: usize,
    ) -> Result<Resizer> {
        if [in_h, in_w, channels, out_h, out_w].contains(&0) {
            return Err(SampleError::InvalidArgument(format!(
                "resize from {in_h}x{in_w}x{channels} to {out_h}x{out_w}: every size must be \
                 at least 1"
            )));
        }
        Ok(Resizer {
            in_h,
            in_w,
            out_h,
            out_w,
            channels,
            rows: Axis::new(in_h, out_h),
            cols: Axis::new(in_w, out_w),
        })
    }

    /// Bytes of one source image.
    pub fn input_bytes(&self) -> usize {
        self.in_h * self.in_w * self.channels
    }

    /// Bytes of one resized image.
    pub fn output_bytes(&self) -> usize {
        self.out_h * self.out_w * self.channels
    }

    /// Resizes one `[H, W, C]` image into `dst` (`output_bytes()` long, in `layout`);
    /// `scratch` is reused between calls (the width-filtered rows).
    pub fn resize(&self, src: &[u8], dst: &mut [u8], layout: Layout, scratch: &mut Vec<u8>) {
        assert_eq!(src.len(), self.input_bytes(), "source image size");
        assert_eq!(dst.len(), self.output_bytes(), "output image size");
        let c = self.channels;
        // Width pass: only the source rows the height pass reads.
        let (first_row, last_row) = if self.rows.identity {
            (0, self.in_h)
        } else {
            let first = self.rows.start[0];
            let last = (0..self.out_h)
                .map(|o| self.rows.start[o] + self.rows.len[o])
                .max()
                .unwrap_or(first);
            (first, last)
        };
        let row_out = self.out_w * c;
        let tmp: &[u8] = if self.cols.identity {
            &src[first_row * self.in_w * c..last_row * self.in_w * c]
        } else {
            scratch.resize((last_row - first_row) * row_out, 0);
            for (r, out_row) in scratch.chunks_exact_mut(row_out).enumerate() {
                let row = &src[(first_row + r) * self.in_w * c..][..self.in_w * c];
                for x in 0..self.out_w {
                    let (lo, w) = self.cols.taps(x);
                    for ch in 0..c {
                        let mut acc = 1i32 << (PRECISION_BITS - 1);
                        for (k, &wk) in w.iter().enumerate() {
                            acc += i32::from(row[(lo + k) * c + ch]) * wk;
                        }
                        out_row[x * c + ch] = to_u8(acc);
                    }
                }
            }
            &scratch[..]
        };
        // Height pass, writing the requested layout.
        let plane = self.out_h * self.out_w;
        if self.rows.identity {
            match layout {
                Layout::Hwc => dst.copy_from_slice(tmp),
                Layout::Chw => {
                    for (p, px) in tmp.chunks_exact(c).enumerate() {
                        for (ch, &v) in px.iter().enumerate() {
                            dst[ch * plane + p] = v;
                        }
                    }
                }
            }
            return;
        }
        let mut acc = vec![0i32; row_out];
        for y in 0..self.out_h {
            let (lo, w) = self.rows.taps(y);
            acc.fill(1i32 << (PRECISION_BITS - 1));
            for (k, &wk) in w.iter().enumerate() {
                let row = &tmp[(lo + k - first_row) * row_out..][..row_out];
                for (a, &p) in acc.iter_mut().zip(row) {
                    *a += i32::from(p) * wk;
                }
            }
            match layout {
                Layout::Hwc => {
                    let out = &mut dst[y * row_out..][..row_out];
                    for (o, &a) in out.iter_mut().zip(&acc) {
                        *o = to_u8(a);
                    }
                }
                Layout::Chw => {
                    for (x, px) in acc.chunks_exact(c).enumerate() {
                        for (ch, &a) in px.iter().enumerate() {
                            dst[ch * plane + y * self.out_w + x] = to_u8(a);
                        }
                    }
                }
            }
        }
    }

    /// Resizes `n` images laid end to end in `src` into `dst`, on up to `threads` threads of
    /// the engine's pool (`None`: the default; small batches stay on the calling thread).
    pub fn resize_batch(&self, src: &[u8], dst: &mut [u8], layout: Layout, threads: Option<usize>) {
        let (isz, osz) = (self.input_bytes(), self.output_bytes());
        assert!(src.len().is_multiple_of(isz), "whole source images");
        let n = src.len() / isz;
        assert_eq!(dst.len(), n * osz, "one output per source image");
        let threads = threads.unwrap_or_else(parallel::default_threads).max(1);
        let pool = if threads > 1 && n > 1 && n * osz >= PARALLEL_MIN_BYTES {
            parallel::pool(threads)
        } else {
            None
        };
        let Some(pool) = pool else {
            let mut scratch = Vec::new();
            for (s, d) in src.chunks_exact(isz).zip(dst.chunks_exact_mut(osz)) {
                self.resize(s, d, layout, &mut scratch);
            }
            return;
        };
        use rayon::prelude::*;
        pool.install(|| {
            src.par_chunks_exact(isz)
                .zip(dst.par_chunks_exact_mut(osz))
                .for_each_init(Vec::new, |scratch, (s, d)| {
                    self.resize(s, d, layout, scratch)
                });
        });
    }
}

/// Below this many output bytes a batch is resized on the calling thread.
const PARALLEL_MIN_BYTES: usize = 64 << 10;

/// Rewrites `n` `[H, W, C]` images as `[C, H, W]` (no resize), on up to `threads` threads.
pub fn hwc_to_chw(
    src: &[u8],
    dst: &mut [u8],
    h: usize,
    w: usize,
    c: usize,
    threads: Option<usize>,
) {
    let size = h * w * c;
    assert!(
        size > 0 && src.len().is_multiple_of(size) && dst.len() == src.len(),
        "whole images"
    );
    let one = |s: &[u8], d: &mut [u8]| {
        for ch in 0..c {
            let plane = &mut d[ch * h * w..(ch + 1) * h * w];
            for (p, px) in plane.iter_mut().zip(s.chunks_exact(c)) {
                *p = px[ch];
            }
        }
    };
    let threads = threads.unwrap_or_else(parallel::default_threads).max(1);
    let n = src.len() / size;
    let pool = if threads > 1 && n > 1 && src.len() >= PARALLEL_MIN_BYTES {
        parallel::pool(threads)
    } else {
        None
    };
    match pool {
        None => src
            .chunks_exact(size)
            .zip(dst.chunks_exact_mut(size))
            .for_each(|(s, d)| one(s, d)),
        Some(pool) => {
            use rayon::prelude::*;
            pool.install(|| {
                src.par_chunks_exact(size)
                    .zip(dst.par_chunks_exact_mut(size))
                    .for_each(|(s, d)| one(s, d))
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(h: usize, w: usize, c: usize, seed: u64) -> Vec<u8> {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..h * w * c)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 56) as u8
            })
            .collect()
    }

    fn resize(src: &[u8], dims: (usize, usize, usize), out: (usize, usize), l: Layout) -> Vec<u8> {
        let r = Resizer::new(dims.0, dims.1, dims.2, out.0, out.1).unwrap();
        let mut dst = vec![0; r.output_bytes()];
        r.resize(src, &mut dst, l, &mut Vec::new());
        dst
    }

    #[test]
    fn same_size_is_a_copy_and_constant_images_stay_constant() {
        let img = image(7, 5, 3, 1);
        assert_eq!(resize(&img, (7, 5, 3), (7, 5), Layout::Hwc), img);
        for (out_h, out_w) in [(3, 2), (11, 13), (1, 1), (7, 2)] {
            let flat = vec![201u8; 7 * 5 * 3];
            let got = resize(&flat, (7, 5, 3), (out_h, out_w), Layout::Hwc);
            assert!(got.iter().all(|&v| v == 201), "{out_h}x{out_w}");
        }
    }

    #[test]
    fn halving_averages_pixel_pairs() {
        // Scale 2: the widened triangle puts weights 1/8, 3/8, 3/8, 1/8 on four pixels.
        let row: Vec<u8> = vec![0, 80, 160, 240, 40, 40, 40, 40];
        let got = resize(&row, (1, 8, 1), (1, 4), Layout::Hwc);
        // o = 0: pixels 0..3 (clamped at the edge), weights 3/7, 3/7, 1/7.
        let first = (0.0 * 3.0 + 80.0 * 3.0 + 160.0) / 7.0;
        assert_eq!(got[0], (first + 0.5) as u8);
        let second = (80.0 + 160.0 * 3.0 + 240.0 * 3.0 + 40.0) / 8.0;
        assert_eq!(got[1], (second + 0.5) as u8);
    }

    #[test]
    fn chw_is_the_transpose_of_hwc() {
        let img = image(9, 6, 3, 2);
        for out in [(4, 5), (9, 6), (12, 6), (9, 3)] {
            let hwc = resize(&img, (9, 6, 3), out, Layout::Hwc);
            let chw = resize(&img, (9, 6, 3), out, Layout::Chw);
            let mut want = vec![0; hwc.len()];
            hwc_to_chw(&hwc, &mut want, out.0, out.1, 3, Some(1));
            assert_eq!(chw, want, "{out:?}");
        }
    }

    #[test]
    fn batch_on_threads_equals_one_by_one() {
        let (h, w, c, n) = (40, 30, 3, 24);
        let src: Vec<u8> = (0..n).flat_map(|i| image(h, w, c, i as u64)).collect();
        let r = Resizer::new(h, w, c, 17, 23).unwrap();
        let mut one = vec![0; n * r.output_bytes()];
        let mut many = vec![0; n * r.output_bytes()];
        r.resize_batch(&src, &mut one, Layout::Chw, Some(1));
        r.resize_batch(&src, &mut many, Layout::Chw, Some(4));
        assert_eq!(one, many);
        let mut t1 = vec![0; src.len()];
        let mut t4 = vec![0; src.len()];
        hwc_to_chw(&src, &mut t1, h, w, c, Some(1));
        hwc_to_chw(&src, &mut t4, h, w, c, Some(4));
        assert_eq!(t1, t4);
    }

    #[test]
    fn zero_sizes_are_refused() {
        assert!(Resizer::new(0, 4, 3, 2, 2).is_err());
        assert!(Resizer::new(4, 4, 3, 2, 0).is_err());
    }
}
