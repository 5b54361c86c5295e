//! Resampling an image onto another camera's pixel grid: block means, then separable bilinear
//! sampling on an axis-aligned grid.
//!
//! This is how a pose network's input is made from a frame (TrajNet sees every camera through
//! one small canonical camera, DESIGN.md §5): a `k_x × k_y` block mean does the bulk of a large
//! reduction without aliasing, and the bilinear step takes the remaining factor and the shift of
//! the principal point. Because the canonical grid is axis-aligned, every output column reads the
//! same two pooled columns with the same weights (and likewise for rows), so the taps are planned
//! once per camera and each frame costs one pass over the source and a small gather.
//!
//! The arithmetic is the reference's in the Python package (`ddso.priors.to_canonical`, numpy),
//! operation for operation in `f32`: integer block sums divided by `k_x k_y`, then
//! `row = p[y0]·wy0 + p[y1]·wy1` and `out = row[x0]·wx0 + row[x1]·wx1`, so 8-bit frames give
//! bit-identical inputs to the network.

use crate::error::{Error, Result};

/// How sample coordinates beyond the source's border are treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// Coordinates are clamped to the border: the border pixels extend outwards.
    Edge,
    /// Taps outside the image weigh nothing (the image is zero outside).
    Zero,
}

/// The two taps and weights of every output sample along one axis.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisTaps {
    pub lower: Vec<usize>,
    pub upper: Vec<usize>,
    pub lower_weight: Vec<f32>,
    pub upper_weight: Vec<f32>,
}

impl AxisTaps {
    /// Taps of the coordinates `scale · i + offset`, `i = 0..count`, into an axis of `size`
    /// samples (centres at integers), as `grid_sample(align_corners=True)` takes them.
    pub fn plan(count: usize, scale: f64, offset: f64, size: usize, padding: Padding) -> Self {
        let mut taps = AxisTaps { lower: Vec::with_capacity(count), upper: Vec::with_capacity(count), lower_weight: Vec::with_capacity(count), upper_weight: Vec::with_capacity(count) };
        let last = size as f64 - 1.0;
        let clip = |i: f64| i.clamp(0.0, last) as usize;
        for i in 0..count {
            let coordinate = scale * i as f64 + offset;
            let c = if padding == Padding::Edge { coordinate.clamp(0.0, last) } else { coordinate };
            let i0 = c.floor();
            let frac = c - i0;
            let (mut w0, mut w1) = (1.0 - frac, frac);
            if padding == Padding::Zero {
                if !(i0 >= 0.0 && i0 < size as f64) {
                    w0 = 0.0;
                }
                if !(i0 + 1.0 >= 0.0 && i0 + 1.0 < size as f64) {
                    w1 = 0.0;
                }
            }
            taps.lower.push(clip(i0));
            taps.upper.push(clip(i0 + 1.0));
            taps.lower_weight.push(w0 as f32);
            taps.upper_weight.push(w1 as f32);
        }
        taps
    }

    pub fn len(&self) -> usize {
        self.lower.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lower.is_empty()
    }
}

/// A planned resampling from `source_width × source_height` images to `width × height`.
#[derive(Debug, Clone, PartialEq)]
pub struct Resampler {
    pub source_width: usize,
    pub source_height: usize,
    pub pool_x: usize,
    pub pool_y: usize,
    pub columns: AxisTaps,
    pub rows: AxisTaps,
}

/// Source pixels a resampler reads.
#[derive(Debug, Clone, Copy)]
pub enum SourcePixels<'a> {
    U8(&'a [u8]),
    F32(&'a [f32]),
}

impl Resampler {
    /// Block means of `pool_x × pool_y` (trailing columns and rows that fill no block are
    /// dropped), then output pixel `(i, j)` sampled at pooled `(scale_x·i + offset_x,
    /// scale_y·j + offset_y)`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(source_width: usize, source_height: usize, pool_x: usize, pool_y: usize, width: usize, height: usize, scale_x: f64, offset_x: f64, scale_y: f64, offset_y: f64, padding: Padding) -> Result<Self> {
        if pool_x == 0 || pool_y == 0 || pool_x > source_width || pool_y > source_height {
            return Err(Error::input(format!("block size {pool_x}×{pool_y} does not fit a {source_width}×{source_height} image")));
        }
        if width == 0 || height == 0 {
            return Err(Error::input(format!("the output must have pixels, got {width}×{height}")));
        }
        if ![scale_x, offset_x, scale_y, offset_y].iter().all(|v| v.is_finite()) {
            return Err(Error::input("resampling scales and offsets must be finite"));
        }
        let (pooled_w, pooled_h) = (source_width / pool_x, source_height / pool_y);
        Ok(Resampler {
            source_width,
            source_height,
            pool_x,
            pool_y,
            columns: AxisTaps::plan(width, scale_x, offset_x, pooled_w, padding),
            rows: AxisTaps::plan(height, scale_y, offset_y, pooled_h, padding),
        })
    }

    pub fn width(&self) -> usize {
        self.columns.len()
    }

    pub fn height(&self) -> usize {
        self.rows.len()
    }

    /// The resampled image, row-major `height × width`.
    pub fn apply(&self, source: SourcePixels<'_>) -> Result<Vec<f32>> {
        let n = self.source_width * self.source_height;
        let len = match source {
            SourcePixels::U8(s) => s.len(),
            SourcePixels::F32(s) => s.len(),
        };
        if len != n {
            return Err(Error::input(format!("expected {}×{} = {n} pixels, got {len}", self.source_width, self.source_height)));
        }
        let pooled = match source {
            // Column sums of up to 257 rows fit 16 bits (twice the lanes of 32).
            SourcePixels::U8(s) if self.pool_y <= 257 => self.block_means::<u8, u16, u32>(s, |v| v as u16, |sum| sum as f32),
            SourcePixels::U8(s) => self.block_means::<u8, u32, u32>(s, |v| v as u32, |sum| sum as f32),
            // Floats are summed in f64: a float32 running sum of up to k² terms would lose bits.
            SourcePixels::F32(s) => self.block_means::<f32, f64, f64>(s, |v| v as f64, |sum| sum as f32),
        };
        let pooled_w = self.source_width / self.pool_x;
        let c = &self.columns;
        let mut out = Vec::with_capacity(self.width() * self.height());
        let mut row = vec![0.0f32; pooled_w];
        for j in 0..self.height() {
            let (r0, r1) = (&pooled[self.rows.lower[j] * pooled_w..][..pooled_w], &pooled[self.rows.upper[j] * pooled_w..][..pooled_w]);
            let (w0, w1) = (self.rows.lower_weight[j], self.rows.upper_weight[j]);
            for ((r, a), b) in row.iter_mut().zip(r0).zip(r1) {
                *r = a * w0 + b * w1;
            }
            out.extend((0..c.len()).map(|i| row[c.lower[i]] * c.lower_weight[i] + row[c.upper[i]] * c.upper_weight[i]));
        }
        Ok(out)
    }

    /// The `pool_x × pool_y` block means, row-major: each block row's source rows summed
    /// column by column (a loop that vectorizes), then every `pool_x` neighbouring sums; `widen`
    /// turns a pixel into the sum type, `finish` a block's sum into f32 before the division (an
    /// exact division in f32, as the reference does).
    fn block_means<T: Copy, C: Copy + Default + std::ops::AddAssign, S: Copy + Default + std::ops::AddAssign + From<C>>(&self, source: &[T], widen: impl Fn(T) -> C, finish: impl Fn(S) -> f32) -> Vec<f32> {
        let (kx, ky) = (self.pool_x, self.pool_y);
        let (pw, ph) = (self.source_width / kx, self.source_height / ky);
        let count = (kx * ky) as f32;
        let mut column_sums = vec![C::default(); pw * kx];
        let mut pooled = Vec::with_capacity(pw * ph);
        for by in 0..ph {
            column_sums.fill(C::default());
            for y in by * ky..(by + 1) * ky {
                let row = &source[y * self.source_width..][..pw * kx];
                for (c, &v) in column_sums.iter_mut().zip(row) {
                    *c += widen(v);
                }
            }
            pooled.extend(column_sums.chunks_exact(kx).map(|block| {
                let mut sum = S::default();
                for &v in block {
                    sum += S::from(v);
                }
                finish(sum) / count
            }));
        }
        pooled
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A direct per-pixel definition: bilinear interpolation of the block-mean image at each
    /// output pixel's coordinate, edge-clamped.
    fn reference(src: &[u8], w: usize, h: usize, k: usize, out_w: usize, out_h: usize, sx: f64, ox: f64, sy: f64, oy: f64) -> Vec<f64> {
        let (pw, ph) = (w / k, h / k);
        let pooled = |x: usize, y: usize| -> f64 {
            let mut s = 0.0;
            for yy in y * k..(y + 1) * k {
                for xx in x * k..(x + 1) * k {
                    s += src[yy * w + xx] as f64;
                }
            }
            s / (k * k) as f64
        };
        let mut out = Vec::new();
        for j in 0..out_h {
            for i in 0..out_w {
                let x = (sx * i as f64 + ox).clamp(0.0, pw as f64 - 1.0);
                let y = (sy * j as f64 + oy).clamp(0.0, ph as f64 - 1.0);
                let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(pw - 1), (y0 + 1).min(ph - 1));
                let (fx, fy) = (x - x0 as f64, y - y0 as f64);
                let top = pooled(x0, y0) * (1.0 - fx) + pooled(x1, y0) * fx;
                let bottom = pooled(x0, y1) * (1.0 - fx) + pooled(x1, y1) * fx;
                out.push(top * (1.0 - fy) + bottom * fy);
            }
        }
        out
    }

    #[test]
    fn block_mean_then_bilinear_matches_the_per_pixel_definition() {
        let (w, h) = (97, 61);
        let src: Vec<u8> = (0..w * h).map(|i| ((i * 37 + (i / w) * 11) % 251) as u8).collect();
        let (out_w, out_h, sx, ox, sy, oy) = (40, 25, 0.83, -0.7, 0.91, 0.4);
        let r = Resampler::new(w, h, 2, 2, out_w, out_h, sx, ox, sy, oy, Padding::Edge).unwrap();
        let got = r.apply(SourcePixels::U8(&src)).unwrap();
        let want = reference(&src, w, h, 2, out_w, out_h, sx, ox, sy, oy);
        assert_eq!(got.len(), want.len());
        let worst = got.iter().zip(&want).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-3, "largest difference {worst}");
        // Float frames of the same values resample to the same image.
        let f: Vec<f32> = src.iter().map(|&v| v as f32).collect();
        let got_f = r.apply(SourcePixels::F32(&f)).unwrap();
        let worst = got.iter().zip(&got_f).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst < 1e-4, "u8 and f32 frames differ by {worst}");
    }

    #[test]
    fn zero_padding_fades_out_beyond_the_border_and_edge_padding_extends_it() {
        let (w, h) = (8, 8);
        let src = vec![200u8; w * h];
        // The first output column samples half a pixel left of the image.
        let edge = Resampler::new(w, h, 1, 1, 4, 1, 1.0, -0.5, 1.0, 3.0, Padding::Edge).unwrap().apply(SourcePixels::U8(&src)).unwrap();
        let zero = Resampler::new(w, h, 1, 1, 4, 1, 1.0, -0.5, 1.0, 3.0, Padding::Zero).unwrap().apply(SourcePixels::U8(&src)).unwrap();
        assert_eq!(edge, vec![200.0; 4]);
        assert_eq!(zero[0], 100.0);
        assert_eq!(&zero[1..], &[200.0; 3]);
    }

    #[test]
    fn bad_plans_and_sizes_are_refused() {
        assert!(Resampler::new(8, 8, 9, 1, 4, 4, 1.0, 0.0, 1.0, 0.0, Padding::Edge).is_err());
        assert!(Resampler::new(8, 8, 1, 1, 0, 4, 1.0, 0.0, 1.0, 0.0, Padding::Edge).is_err());
        assert!(Resampler::new(8, 8, 1, 1, 4, 4, f64::NAN, 0.0, 1.0, 0.0, Padding::Edge).is_err());
        let r = Resampler::new(8, 8, 2, 2, 4, 4, 1.0, 0.0, 1.0, 0.0, Padding::Edge).unwrap();
        assert!(r.apply(SourcePixels::U8(&[0u8; 63])).is_err());
    }
}
