//! Per-feature statistics (`stats.json`): mean, std, min, max and count per element of every
//! feature, over the whole store and per task, computed by the writer while it writes.
//!
//! Each episode is one chunk: its moments are computed exactly with two passes over the
//! episode's rows (sum, then the sum of squared deviations from the chunk mean; both in f64),
//! which is as stable as Welford's update and needs no division per value. Chunks are then
//! combined with the pairwise formula of Chan, Golub and LeVeque:
//! `n = na + nb`, `d = mb - ma`, `mean = ma + d nb / n`, `M2 = M2a + M2b + d^2 na nb / n`, so
//! the error does not grow with the number of frames the way a running sum of squares does.
//!
//! Bool features are counted as 0 / 1 (the mean is the fraction true). A value that is NaN
//! or infinite (only storable with `allow_nan`) makes its element's statistics non-finite;
//! JSON has no such numbers, so they are written as `null`.

use serde_json::{json, Map, Value};

use super::dtype::DType;
use super::image::ImageSpec;
use super::manifest::{Feature, Schema, Task};

/// Value of `stats.json`'s `format` field.
pub const STATS_FORMAT: &str = "tempsample-stats";
/// Layout version of `stats.json`.
pub const STATS_VERSION: u32 = 1;
/// File name of the statistics, relative to the store root.
pub const STATS_FILE: &str = "stats.json";
/// Per-task statistics are kept for features of at most this many elements per frame
/// (state, action, proprioception). Per-pixel statistics of an image per task would cost
/// `tasks x pixels` accumulators and make `stats.json` huge; such features get overall
/// statistics only.
pub const MAX_TASK_STATS_ELEMENTS: u64 = 1024;

/// The largest `stats.json` a reader loads (a few numbers per feature element: this leaves
/// room for features of tens of millions of elements), so that a size a manifest declares
/// never sizes a read on its own.
pub const MAX_STATS_BYTES: u64 = 1 << 30;

/// Elements whose accumulators are updated together over all frames of a chunk (tens of KB:
/// they stay in L1/L2).
const BLOCK: usize = 1024;

/// Count, mean, sum of squared deviations (`M2`), min and max of each element.
#[derive(Clone, Debug, PartialEq)]
pub struct Moments {
    pub count: u64,
    pub mean: Vec<f64>,
    pub m2: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

/// Runs `$body` with `$get` bound to a decoder of element `i` of the little-endian bytes of
/// `$dtype`, monomorphised per type so the inner loops carry no dtype branch.
macro_rules! with_decoder {
    ($dtype:expr, |$get:ident| $body:expr) => {{
        macro_rules! le {
            ($t:ty, $n:expr) => {
                |b: &[u8], i: usize| {
                    <$t>::from_le_bytes(b[i * $n..i * $n + $n].try_into().expect("element")) as f64
                }
            };
        }
        match $dtype {
            DType::Bool => {
                let $get = |b: &[u8], i: usize| f64::from(u8::from(b[i] != 0));
                $body
            }
            DType::U8 => {
                let $get = |b: &[u8], i: usize| f64::from(b[i]);
                $body
            }
            DType::I8 => {
                let $get = |b: &[u8], i: usize| f64::from(b[i] as i8);
                $body
            }
            DType::U16 => {
                let $get = le!(u16, 2);
                $body
            }
            DType::I16 => {
                let $get = le!(i16, 2);
                $body
            }
            DType::U32 => {
                let $get = le!(u32, 4);
                $body
            }
            DType::I32 => {
                let $get = le!(i32, 4);
                $body
            }
            DType::U64 => {
                let $get = le!(u64, 8);
                $body
            }
            DType::I64 => {
                let $get = le!(i64, 8);
                $body
            }
            DType::F16 => {
                let $get =
                    |b: &[u8], i: usize| f16_to_f64(u16::from_le_bytes([b[2 * i], b[2 * i + 1]]));
                $body
            }
            DType::F32 => {
                let $get = le!(f32, 4);
                $body
            }
            DType::F64 => {
                let $get = le!(f64, 8);
                $body
            }
        }
    }};
}

/// IEEE half precision to f64 (exact: every f16 is representable).
pub fn f16_to_f64(bits: u16) -> f64 {
    let sign = if bits & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((bits >> 10) & 0x1f);
    let frac = f64::from(bits & 0x03ff);
    let magnitude = match exp {
        0 => frac * 2f64.powi(-24),
        31 if frac == 0.0 => f64::INFINITY,
        31 => f64::NAN,
        _ => (1.0 + frac / 1024.0) * 2f64.powi(exp - 15),
    };
    sign * magnitude
}

impl Moments {
    /// No values yet (count 0; mean and M2 zero, min +inf, max -inf).
    pub fn empty(elements: usize) -> Moments {
        Moments {
            count: 0,
            mean: vec![0.0; elements],
            m2: vec![0.0; elements],
            min: vec![f64::INFINITY; elements],
            max: vec![f64::NEG_INFINITY; elements],
        }
    }

    /// Per-channel moments of `frames` sampled image frames whose (downsampled) pixels are
    /// `pixels` (HWC, `channels` values per pixel), scaled to [0, 1] as LeRobot does (pixel
    /// / 255). `count` is the number of frames and `m2` is per pixel of a frame, so merging
    /// episodes with [`merge`](Self::merge) weights every sampled frame equally and `std` is
    /// the population std over all sampled pixels.
    pub fn of_image_pixels(pixels: &[u8], channels: usize, frames: u64) -> Moments {
        let n_pixels = pixels.len() / channels.max(1);
        let mut m = Moments::of_rows(DType::U8, pixels, n_pixels as u64, channels);
        if frames == 0 || n_pixels == 0 {
            return Moments::empty(channels);
        }
        let per_frame = n_pixels as f64 / frames as f64;
        for v in m.mean.iter_mut().chain(&mut m.min).chain(&mut m.max) {
            *v /= 255.0;
        }
        for v in &mut m.m2 {
            *v /= 255.0 * 255.0 * per_frame;
        }
        m.count = frames;
        m
    }

    /// Exact moments of `frames` rows of `elements` values each.
    pub fn of_rows(dtype: DType, bytes: &[u8], frames: u64, elements: usize) -> Moments {
        debug_assert_eq!(
            bytes.len() as u64,
            frames * (elements * dtype.size()) as u64
        );
        let (b, t, e) = (bytes, frames as usize, elements);
        match dtype {
            DType::Bool => narrow_moments::<u8, 1>(b, t, e, 0, |c| u8::from(c[0] != 0)),
            DType::U8 => narrow_moments::<u8, 1>(b, t, e, 0, |c| c[0]),
            DType::I8 => narrow_moments::<u8, 1>(b, t, e, 128, |c| c[0] ^ 0x80),
            DType::U16 => narrow_moments::<u16, 2>(b, t, e, 0, u16::from_le_bytes),
            DType::I16 => {
                narrow_moments::<u16, 2>(b, t, e, 32768, |c| u16::from_le_bytes(c) ^ 0x8000)
            }
            _ => with_decoder!(dtype, |get| Moments::of_rows_with(get, b, t, e)),
        }
    }

    fn of_rows_with(
        get: impl Fn(&[u8], usize) -> f64,
        bytes: &[u8],
        frames: usize,
        elements: usize,
    ) -> Moments {
        let mut m = Moments::empty(elements);
        if frames == 0 || elements == 0 {
            return m;
        }
        let mut nan = vec![false; elements];
        // Element blocks outside, frames inside: the accumulators stay in cache (an image's
        // would not, and streaming them once per frame is what costs).
        for first in (0..elements).step_by(BLOCK) {
            let last = (first + BLOCK).min(elements);
            for t in 0..frames {
                let row = t * elements + first;
                let stats = m.mean[first..last]
                    .iter_mut()
                    .zip(&mut m.min[first..last])
                    .zip(&mut m.max[first..last])
                    .zip(&mut nan[first..last]);
                for (e, (((sum, lo), hi), nan)) in stats.enumerate() {
                    let x = get(bytes, row + e);
                    *sum += x;
                    // `x < min` is false for NaN: track it apart so that it propagates.
                    *nan |= x.is_nan();
                    if x < *lo {
                        *lo = x;
                    }
                    if x > *hi {
                        *hi = x;
                    }
                }
            }
        }
        let n = frames as f64;
        let stats = m.mean.iter_mut().zip(&mut m.min).zip(&mut m.max).zip(&nan);
        for (((mean, lo), hi), &nan) in stats {
            *mean /= n;
            if nan {
                (*mean, *lo, *hi) = (f64::NAN, f64::NAN, f64::NAN);
            }
        }
        for first in (0..elements).step_by(BLOCK) {
            let last = (first + BLOCK).min(elements);
            for t in 0..frames {
                let row = t * elements + first;
                let acc = m.m2[first..last].iter_mut().zip(&m.mean[first..last]);
                for (e, (m2, mean)) in acc.enumerate() {
                    let d = get(bytes, row + e) - mean;
                    *m2 += d * d;
                }
            }
        }
        m.count = frames as u64;
        m
    }

    /// Combines `other` into `self` (Chan et al.); both must have the same element count.
    pub fn merge(&mut self, other: &Moments) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = other.clone();
            return;
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let n = na + nb;
        let (wb, wab) = (nb / n, na * nb / n);
        for (mean, (m2, (&mb, &m2b))) in self
            .mean
            .iter_mut()
            .zip(self.m2.iter_mut().zip(other.mean.iter().zip(&other.m2)))
        {
            let d = mb - *mean;
            *mean += d * wb;
            *m2 += m2b + d * d * wab;
        }
        // Keep NaN sticky: f64::min / max would drop it.
        let pick = |a: f64, b: f64, f: fn(f64, f64) -> f64| {
            if a.is_nan() || b.is_nan() {
                f64::NAN
            } else {
                f(a, b)
            }
        };
        for (lo, &b) in self.min.iter_mut().zip(&other.min) {
            *lo = pick(*lo, b, f64::min);
        }
        for (hi, &b) in self.max.iter_mut().zip(&other.max) {
            *hi = pick(*hi, b, f64::max);
        }
        self.count += other.count;
    }

    /// Population standard deviation (ddof 0, as numpy's default and LeRobot's stats). An
    /// element that held NaN or inf has a NaN M2 and keeps it (written as `null`):
    /// `f64::max(NaN, 0.0)` would turn it into a std of 0.
    pub fn std(&self) -> Vec<f64> {
        let n = self.count.max(1) as f64;
        self.m2
            .iter()
            .map(|&m2| {
                if m2.is_nan() {
                    f64::NAN
                } else {
                    (m2.max(0.0) / n).sqrt()
                }
            })
            .collect()
    }

    /// `{"count", "mean", "std", "min", "max"}` with nested lists in the feature's shape.
    pub fn to_json(&self, shape: &[u64]) -> Value {
        json!({
            "count": self.count,
            "mean": nest(&self.mean, shape),
            "std": nest(&self.std(), shape),
            "min": nest(&self.min, shape),
            "max": nest(&self.max, shape),
        })
    }
}

/// `values` (C order) as nested JSON lists of `shape`; a scalar for `shape == []`.
fn nest(values: &[f64], shape: &[u64]) -> Value {
    let num = |x: f64| {
        serde_json::Number::from_f64(x)
            .map(Value::Number)
            .unwrap_or(Value::Null)
    };
    match shape {
        [] => num(values[0]),
        [_] => Value::Array(values.iter().map(|&x| num(x)).collect()),
        [n, rest @ ..] => {
            let step = values.len() / *n as usize;
            Value::Array(values.chunks_exact(step).map(|c| nest(c, rest)).collect())
        }
    }
}

/// 8- and 16-bit values as the unsigned type the accumulation runs in. The narrow native
/// min/max and 32-bit sums vectorise even at the x86-64 baseline (SSE2), where 64-bit min,
/// max and multiply do not: about 10x faster than the f64 path on images.
trait Narrow: Copy + Ord + Default {
    const LO: Self;
    const HI: Self;
    /// Run accumulator of `x^2`: u32 for u8 (65025 * 65536 frames < 2^32), u64 for u16.
    type Sq: Copy + Default + std::ops::AddAssign + Into<u64>;
    fn wide(self) -> u32;
    fn sq(self) -> Self::Sq;
}

impl Narrow for u8 {
    const LO: u8 = u8::MIN;
    const HI: u8 = u8::MAX;
    type Sq = u32;
    fn wide(self) -> u32 {
        u32::from(self)
    }
    fn sq(self) -> u32 {
        u32::from(self) * u32::from(self)
    }
}

impl Narrow for u16 {
    const LO: u16 = u16::MIN;
    const HI: u16 = u16::MAX;
    type Sq = u64;
    fn wide(self) -> u32 {
        u32::from(self)
    }
    fn sq(self) -> u64 {
        u64::from(u32::from(self) * u32::from(self))
    }
}

/// Exact one-pass moments of 8/16-bit integers: `decode` maps each element to an unsigned
/// `U` (signed types shifted by `shift`, which is subtracted again; the variance does not
/// change under a shift). Integer sums of `x` and `x^2` cannot round, and
/// `M2 = (n sum(x^2) - sum(x)^2) / n` is exact in 128-bit arithmetic.
fn narrow_moments<U: Narrow, const W: usize>(
    bytes: &[u8],
    frames: usize,
    elements: usize,
    shift: u32,
    decode: impl Fn([u8; W]) -> U,
) -> Moments {
    // Frames per run of 32-bit sums: 65535 * 65536 < 2^32.
    const RUN: usize = 1 << 16;
    let mut m = Moments::empty(elements);
    if frames == 0 || elements == 0 {
        return m;
    }
    let mut sum = vec![0u64; elements];
    let mut sq = vec![0u64; elements];
    let mut lo = vec![U::HI; elements];
    let mut hi = vec![U::LO; elements];
    let width = BLOCK.min(elements);
    let (mut x, mut rs, mut rq) = (
        vec![U::default(); width],
        vec![0u32; width],
        vec![U::Sq::default(); width],
    );
    let row_bytes = elements * W;
    for first in (0..elements).step_by(BLOCK) {
        let last = (first + BLOCK).min(elements);
        let n = last - first;
        let (lo, hi) = (&mut lo[first..last], &mut hi[first..last]);
        for run in bytes.chunks(row_bytes * RUN) {
            rs[..n].fill(0);
            rq[..n].fill(U::Sq::default());
            for row in run.chunks_exact(row_bytes) {
                let src = row[first * W..last * W].chunks_exact(W);
                for (v, c) in x[..n].iter_mut().zip(src) {
                    *v = decode(c.try_into().expect("W bytes"));
                }
                let acc = lo.iter_mut().zip(hi.iter_mut()).zip(&mut rs[..n]);
                for (((l, h), s), &v) in acc.zip(&x[..n]) {
                    *l = (*l).min(v);
                    *h = (*h).max(v);
                    *s += v.wide();
                }
                for (q, &v) in rq[..n].iter_mut().zip(&x[..n]) {
                    *q += v.sq();
                }
            }
            for ((t, tq), (&s, &q)) in sum[first..last]
                .iter_mut()
                .zip(&mut sq[first..last])
                .zip(rs[..n].iter().zip(&rq[..n]))
            {
                *t += u64::from(s);
                *tq += q.into();
            }
        }
    }
    let nf = frames as f64;
    let n = frames as u128;
    let out = m
        .mean
        .iter_mut()
        .zip(&mut m.m2)
        .zip(m.min.iter_mut().zip(&mut m.max));
    for (((mean, m2), (min, max)), (((&s, &q), &l), &h)) in
        out.zip(sum.iter().zip(&sq).zip(&lo).zip(&hi))
    {
        let (s, q) = (u128::from(s), u128::from(q));
        // The shift comes off the exact sum, before the one rounding division.
        *mean = (s as i128 - n as i128 * i128::from(shift)) as f64 / nf;
        *m2 = (n * q - s * s) as f64 / nf;
        *min = f64::from(l.wide()) - f64::from(shift);
        *max = f64::from(h.wide()) - f64::from(shift);
    }
    m.count = frames as u64;
    m
}

/// The frames of an episode of `len` frames whose pixels enter an image feature's
/// statistics: LeRobot's `sample_indices` (`compute_stats.py`): `n = max(min(len, 100),
/// min(int(len^0.75), 10000))` frames evenly spaced over the episode, rounded to the nearest
/// frame (numpy rounds halves to even, as here).
pub fn image_stats_frames(len: u64) -> Vec<u64> {
    if len == 0 {
        return Vec::new();
    }
    let floor = len.min(100);
    let n = floor.max(((len as f64).powf(0.75) as u64).min(10_000));
    if n == 1 {
        return vec![0];
    }
    let step = (len - 1) as f64 / (n - 1) as f64;
    (0..n)
        .map(|i| {
            let x = if i == n - 1 {
                (len - 1) as f64
            } else {
                i as f64 * step
            };
            let r = x.round_ties_even();
            r as u64
        })
        .collect()
}

/// LeRobot's `auto_downsample_height_width`: images whose longer side is 300 or more are
/// strided by `int(longer side / 150)` in both directions before their statistics are taken.
pub fn image_stats_stride(spec: &ImageSpec) -> usize {
    let (h, w) = (spec.height as usize, spec.width as usize);
    if h.max(w) < 300 {
        1
    } else if w > h {
        w / 150
    } else {
        h / 150
    }
}

/// Appends the pixels of one decoded frame (HWC) that enter the statistics to `out`.
pub fn push_stats_pixels(spec: &ImageSpec, frame: &[u8], out: &mut Vec<u8>) {
    let stride = image_stats_stride(spec);
    let (h, w, c) = (
        spec.height as usize,
        spec.width as usize,
        usize::from(spec.channels),
    );
    if stride == 1 {
        out.extend_from_slice(frame);
        return;
    }
    for y in (0..h).step_by(stride) {
        let row = &frame[y * w * c..(y + 1) * w * c];
        for x in (0..w).step_by(stride) {
            out.extend_from_slice(&row[x * c..(x + 1) * c]);
        }
    }
}

/// Shape of a feature's statistics: the feature's shape, or `[C, 1, 1]` for an image
/// feature (per channel, LeRobot's layout).
pub fn stats_shape(f: &Feature) -> Vec<u64> {
    match &f.image {
        Some(spec) => vec![u64::from(spec.channels), 1, 1],
        None => f.shape.clone(),
    }
}

/// The writer's running statistics: overall per feature, and per task for small features.
#[derive(Clone, Debug)]
pub struct StatsAccumulator {
    overall: Vec<Moments>,
    /// `[task][feature]`; `None` for features over [`MAX_TASK_STATS_ELEMENTS`].
    per_task: Vec<Vec<Option<Moments>>>,
    elements: Vec<usize>,
    frames: u64,
}

impl StatsAccumulator {
    pub fn new(schema: &Schema) -> StatsAccumulator {
        let elements: Vec<usize> = schema
            .0
            .iter()
            .map(|f| stats_shape(f).iter().product::<u64>() as usize)
            .collect();
        StatsAccumulator {
            overall: elements.iter().map(|&e| Moments::empty(e)).collect(),
            per_task: Vec::new(),
            elements,
            frames: 0,
        }
    }

    fn has_task_stats(elements: usize) -> bool {
        elements as u64 <= MAX_TASK_STATS_ELEMENTS
    }

    /// Moments of one episode's features (schema order), to be [`add`](Self::add)ed once the
    /// episode is accepted. For an image feature `data` holds the pixels of the frames
    /// [`image_stats_frames`] picks, each reduced by [`push_stats_pixels`].
    pub fn episode(&self, schema: &Schema, frames: u64, data: &[&[u8]]) -> Vec<Moments> {
        schema
            .0
            .iter()
            .zip(data)
            .zip(&self.elements)
            .map(|((f, bytes), &e)| match &f.image {
                Some(_) => {
                    let sampled = image_stats_frames(frames).len() as u64;
                    Moments::of_image_pixels(bytes, e, sampled)
                }
                None => Moments::of_rows(f.dtype, bytes, frames, e),
            })
            .collect()
    }

    /// Adds an episode's moments to its task's and to the overall statistics.
    pub fn add(&mut self, task: u32, frames: u64, episode: &[Moments]) {
        self.frames += frames;
        let task = task as usize;
        while self.per_task.len() <= task {
            let row = self
                .elements
                .iter()
                .map(|&e| Self::has_task_stats(e).then(|| Moments::empty(e)))
                .collect();
            self.per_task.push(row);
        }
        for (i, m) in episode.iter().enumerate() {
            self.overall[i].merge(m);
            if let Some(t) = &mut self.per_task[task][i] {
                t.merge(m);
            }
        }
    }

    /// The `stats.json` document (see `docs/store-format.md`).
    pub fn to_json(&self, schema: &Schema, tasks: &[Task]) -> Value {
        let feature_map = |moments: &[Option<&Moments>]| {
            let mut map = Map::new();
            for (f, m) in schema.0.iter().zip(moments) {
                if let Some(m) = m {
                    map.insert(f.name.clone(), m.to_json(&stats_shape(f)));
                }
            }
            Value::Object(map)
        };
        let overall: Vec<Option<&Moments>> = self.overall.iter().map(Some).collect();
        let mut per_task = Map::new();
        for (i, t) in tasks.iter().enumerate() {
            let row: Vec<Option<&Moments>> = match self.per_task.get(i) {
                Some(r) => r.iter().map(Option::as_ref).collect(),
                None => vec![None; schema.0.len()],
            };
            per_task.insert(t.name.clone(), feature_map(&row));
        }
        let count = self.frames;
        json!({
            "format": STATS_FORMAT,
            "version": STATS_VERSION,
            "num_frames": count,
            "max_task_stats_elements": MAX_TASK_STATS_ELEMENTS,
            "features": feature_map(&overall),
            "tasks": Value::Object(per_task),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bytes_f64(v: &[f64]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn naive(v: &[f64], elements: usize) -> (Vec<f64>, Vec<f64>) {
        let n = (v.len() / elements) as f64;
        let mut mean = vec![0.0; elements];
        for (i, x) in v.iter().enumerate() {
            mean[i % elements] += x / n;
        }
        let mut var = vec![0.0; elements];
        for (i, x) in v.iter().enumerate() {
            var[i % elements] += (x - mean[i % elements]).powi(2) / n;
        }
        (mean, var.into_iter().map(f64::sqrt).collect())
    }

    #[test]
    fn merge_of_chunks_equals_whole() {
        // A large offset makes a naive sum-of-squares lose every digit of the variance.
        let values: Vec<f64> = (0..600)
            .map(|i| 1e9 + ((i * 7919) % 101) as f64 * 0.5)
            .collect();
        let whole = Moments::of_rows(DType::F64, &bytes_f64(&values), 300, 2);
        let (mean, std) = naive(&values, 2);
        for cut in [1usize, 7, 150, 299] {
            let mut acc = Moments::empty(2);
            let (a, b) = values.split_at(cut * 2);
            acc.merge(&Moments::of_rows(DType::F64, &bytes_f64(a), cut as u64, 2));
            acc.merge(&Moments::of_rows(
                DType::F64,
                &bytes_f64(b),
                (300 - cut) as u64,
                2,
            ));
            assert_eq!(acc.count, 300);
            for e in 0..2 {
                assert!((acc.mean[e] - mean[e]).abs() < 1e-6, "{cut} {e}");
                assert!((acc.std()[e] - std[e]).abs() < 1e-6 * std[e], "{cut} {e}");
                assert_eq!(acc.min[e], whole.min[e]);
                assert_eq!(acc.max[e], whole.max[e]);
            }
        }
    }

    #[test]
    fn decodes_every_dtype_and_propagates_nan() {
        assert_eq!(f16_to_f64(0x3c00), 1.0);
        assert_eq!(f16_to_f64(0xc000), -2.0);
        assert_eq!(f16_to_f64(0x0001), 2f64.powi(-24));
        assert_eq!(f16_to_f64(0x7c00), f64::INFINITY);
        assert!(f16_to_f64(0x7e00).is_nan());
        let m = Moments::of_rows(DType::I16, &[0xff, 0xff, 0x02, 0x00], 2, 1);
        assert_eq!((m.mean[0], m.min[0], m.max[0]), (0.5, -1.0, 2.0));
        // NaN and inf leave a NaN std (null in stats.json), never 0.
        let v: Vec<u8> = [1.0, f64::NAN, f64::INFINITY, 2.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let m = Moments::of_rows(DType::F64, &v, 2, 2);
        assert!(m.std().iter().all(|s| s.is_nan()), "{:?}", m.std());
        let m = Moments::of_rows(DType::Bool, &[1, 0, 1, 1], 4, 1);
        assert_eq!(m.mean[0], 0.75);
        // The integer path agrees with the float path.
        let v: Vec<u8> = (0..300u32).map(|i| ((i * 7919) % 251) as u8).collect();
        let fast = Moments::of_rows(DType::U8, &v, 100, 3);
        let as_f64: Vec<u8> = v.iter().flat_map(|&b| f64::from(b).to_le_bytes()).collect();
        let slow = Moments::of_rows(DType::F64, &as_f64, 100, 3);
        for e in 0..3 {
            assert!((fast.mean[e] - slow.mean[e]).abs() < 1e-12);
            assert!((fast.m2[e] - slow.m2[e]).abs() < 1e-9 * slow.m2[e]);
            assert_eq!((fast.min[e], fast.max[e]), (slow.min[e], slow.max[e]));
        }
        let v: Vec<u8> = [-32768i16, 32767, -1]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let m = Moments::of_rows(DType::I16, &v, 3, 1);
        assert_eq!(
            (m.min[0], m.max[0], m.mean[0]),
            (-32768.0, 32767.0, -2.0 / 3.0)
        );
        let m = Moments::of_rows(DType::F64, &bytes_f64(&[1.0, f64::NAN, 3.0]), 3, 1);
        assert!(m.mean[0].is_nan() && m.min[0].is_nan() && m.max[0].is_nan());
        let mut acc = Moments::of_rows(DType::F64, &bytes_f64(&[1.0]), 1, 1);
        acc.merge(&m);
        assert!(acc.min[0].is_nan());
        assert_eq!(acc.to_json(&[])["min"], Value::Null);
    }

    #[test]
    fn nests_in_the_feature_shape() {
        let v: Vec<f64> = (0..6).map(f64::from).collect();
        assert_eq!(nest(&v, &[2, 3]), json!([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]));
        assert_eq!(nest(&v[..1], &[]), json!(0.0));
        assert_eq!(
            nest(&v, &[3, 1, 2]),
            json!([[[0.0, 1.0]], [[2.0, 3.0]], [[4.0, 5.0]]])
        );
    }
}
