//! The PNG of `inspect`: one histogram per action dimension (top rows), and the
//! prototypes (red) against the data (grey) in the plane of the data's first two
//! principal components (bottom). Plain pixels, no text: the layout is fixed and
//! `inspect` prints what each panel shows.

use std::path::Path;

use anyhow::{Context, Result};

struct Canvas {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl Canvas {
    fn new(width: usize, height: usize) -> Self {
        Canvas { width, height, pixels: vec![255; width * height * 3] }
    }

    fn rect(&mut self, x0: usize, y0: usize, x1: usize, y1: usize, rgb: [u8; 3]) {
        for y in y0.min(self.height)..y1.min(self.height) {
            for x in x0.min(self.width)..x1.min(self.width) {
                self.pixels[(y * self.width + x) * 3..][..3].copy_from_slice(&rgb);
            }
        }
    }

    fn frame(&mut self, x0: usize, y0: usize, x1: usize, y1: usize) {
        let grey = [180, 180, 180];
        self.rect(x0, y0, x1, y0 + 1, grey);
        self.rect(x0, y1 - 1, x1, y1, grey);
        self.rect(x0, y0, x0 + 1, y1, grey);
        self.rect(x1 - 1, y0, x1, y1, grey);
    }

    fn save(&self, path: &Path) -> Result<()> {
        let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder
            .write_header()
            .and_then(|mut w| w.write_image_data(&self.pixels))
            .with_context(|| format!("writing {}", path.display()))
    }
}

/// The two leading principal directions of row vectors `data` (dimension `dim`),
/// by power iteration with deflation; enough for a picture.
fn principal_axes(data: &[f32], dim: usize) -> (Vec<f64>, [Vec<f64>; 2]) {
    let n = data.len() / dim;
    let mut mean = vec![0.0; dim];
    for row in data.chunks(dim) {
        for (m, &x) in mean.iter_mut().zip(row) {
            *m += x as f64 / n as f64;
        }
    }
    let mut cov = vec![0.0; dim * dim];
    for row in data.chunks(dim) {
        for i in 0..dim {
            for j in 0..dim {
                cov[i * dim + j] += (row[i] as f64 - mean[i]) * (row[j] as f64 - mean[j]) / n as f64;
            }
        }
    }
    let mut axes: [Vec<f64>; 2] = [vec![0.0; dim], vec![0.0; dim]];
    for axis in &mut axes {
        let mut v: Vec<f64> = (0..dim).map(|i| 1.0 + i as f64 * 0.01).collect();
        for _ in 0..200 {
            let mut w: Vec<f64> = (0..dim).map(|i| (0..dim).map(|j| cov[i * dim + j] * v[j]).sum()).collect();
            let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-300);
            w.iter_mut().for_each(|x| *x /= norm);
            v = w;
        }
        let lambda: f64 = (0..dim).map(|i| v[i] * (0..dim).map(|j| cov[i * dim + j] * v[j]).sum::<f64>()).sum();
        for i in 0..dim {
            for j in 0..dim {
                cov[i * dim + j] -= lambda * v[i] * v[j];
            }
        }
        *axis = v;
    }
    (mean, axes)
}

/// `data` and `prototypes` are chunks flattened to rows of `chunk_len` values with
/// `action_dim` values per step.
pub fn write(path: &Path, data: &[f32], prototypes: &[f32], chunk_len: usize, action_dim: usize) -> Result<()> {
    let (panel, gap) = (160usize, 10usize);
    let columns = action_dim.min(7);
    let hist_rows = action_dim.div_ceil(columns);
    let width = gap + columns * (panel + gap);
    let scatter = width - 2 * gap;
    let height = gap + hist_rows * (panel / 2 + gap) + scatter + gap;
    let mut canvas = Canvas::new(width, height);

    // Histograms of every action value per dimension: data grey, prototypes red outline.
    let bins = 40;
    for d in 0..action_dim {
        let (x0, y0) = (gap + (d % columns) * (panel + gap), gap + (d / columns) * (panel / 2 + gap));
        let values = |rows: &[f32]| -> Vec<f32> { rows.iter().skip(d).step_by(action_dim).copied().collect() };
        let (dv, pv) = (values(data), values(prototypes));
        let (lo, hi) = dv.iter().chain(&pv).fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &x| (l.min(x), h.max(x)));
        let span = (hi - lo).max(1e-6);
        let histogram = |vals: &[f32]| {
            let mut counts = vec![0usize; bins];
            for &x in vals {
                counts[(((x - lo) / span) * (bins - 1) as f32).round() as usize] += 1;
            }
            counts
        };
        let (dh, ph) = (histogram(&dv), histogram(&pv));
        let (dmax, pmax) = (*dh.iter().max().unwrap_or(&1) as f32, *ph.iter().max().unwrap_or(&1) as f32);
        let bar = panel / bins;
        let tall = panel / 2 - 2;
        for b in 0..bins {
            let hd = (dh[b] as f32 / dmax.max(1.0) * tall as f32) as usize;
            let hp = (ph[b] as f32 / pmax.max(1.0) * tall as f32) as usize;
            let x = x0 + b * bar;
            canvas.rect(x, y0 + panel / 2 - hd, x + bar, y0 + panel / 2, [150, 150, 150]);
            canvas.rect(x, y0 + panel / 2 - hp, x + bar, y0 + panel / 2 - hp + 2, [220, 30, 30]);
        }
        canvas.frame(x0, y0, x0 + panel, y0 + panel / 2 + 1);
    }

    // Projection of whole chunks onto the data's two principal axes.
    let (mean, axes) = principal_axes(data, chunk_len);
    let project = |row: &[f32]| -> [f64; 2] {
        let centred: Vec<f64> = row.iter().zip(&mean).map(|(&x, m)| x as f64 - m).collect();
        [0, 1].map(|a| centred.iter().zip(&axes[a]).map(|(c, w)| c * w).sum())
    };
    let points: Vec<[f64; 2]> = data.chunks(chunk_len).map(project).collect();
    let protos: Vec<[f64; 2]> = prototypes.chunks(chunk_len).map(project).collect();
    let bound = points.iter().chain(&protos).fold(1e-9f64, |b, p| b.max(p[0].abs()).max(p[1].abs()));
    let (sx, sy) = (gap, gap + hist_rows * (panel / 2 + gap));
    let to_pixel = |p: [f64; 2]| {
        let f = |v: f64| ((v / bound * 0.48 + 0.5) * (scatter - 1) as f64) as usize;
        (sx + f(p[0]), sy + f(-p[1]))
    };
    for p in points {
        let (x, y) = to_pixel(p);
        canvas.rect(x, y, x + 2, y + 2, [150, 150, 150]);
    }
    for p in protos {
        let (x, y) = to_pixel(p);
        canvas.rect(x.saturating_sub(2), y.saturating_sub(2), x + 3, y + 3, [220, 30, 30]);
    }
    canvas.frame(sx, sy, sx + scatter, sy + scatter);
    canvas.save(path)
}
