//! The image preprocessing of openpi's LIBERO client: a 180-degree rotation and
//! `image_tools.resize_with_pad`, which resizes with PIL's bilinear filter
//! (antialiased when shrinking) keeping the aspect ratio and pads with zeros.
//! The resampling follows Pillow's `Resample.c` (fixed-point 8-bit passes,
//! horizontal then vertical), so the bytes equal PIL's.

/// An RGB image, row-major `height x width x 3`.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb {
    pub height: usize,
    pub width: usize,
    pub pixels: Vec<u8>,
}

impl Rgb {
    /// `img[::-1, ::-1]`: the same pixels in reverse order.
    pub fn rotate_180(&self) -> Rgb {
        let pixels = self.pixels.chunks_exact(3).rev().flatten().copied().collect();
        Rgb { height: self.height, width: self.width, pixels }
    }

    /// openpi's `resize_with_pad(image, height, width)`.
    pub fn resize_with_pad(&self, height: usize, width: usize) -> Rgb {
        if (self.height, self.width) == (height, width) {
            return self.clone();
        }
        let ratio = f64::max(self.width as f64 / width as f64, self.height as f64 / height as f64);
        let (resized_height, resized_width) =
            ((self.height as f64 / ratio) as usize, (self.width as f64 / ratio) as usize);
        let resized = self.resize_bilinear(resized_height, resized_width);
        let pad_top = (height.saturating_sub(resized_height) as f64 / 2.0) as usize;
        let pad_left = (width.saturating_sub(resized_width) as f64 / 2.0) as usize;
        let mut pixels = vec![0u8; height * width * 3];
        for (y, row) in resized.pixels.chunks_exact(resized_width * 3).enumerate().take(height - pad_top) {
            let start = ((y + pad_top) * width + pad_left) * 3;
            let len = row.len().min((width - pad_left) * 3);
            pixels[start..start + len].copy_from_slice(&row[..len]);
        }
        Rgb { height, width, pixels }
    }

    /// PIL's `Image.resize((width, height), Image.BILINEAR)`.
    pub fn resize_bilinear(&self, height: usize, width: usize) -> Rgb {
        let mut image = self.clone();
        if width != self.width {
            let taps = Taps::new(self.width, width);
            let mut pixels = vec![0u8; self.height * width * 3];
            for y in 0..self.height {
                for x in 0..width {
                    for c in 0..3 {
                        pixels[(y * width + x) * 3 + c] = taps.apply(x, |i| image.pixels[(y * self.width + i) * 3 + c]);
                    }
                }
            }
            image = Rgb { height: self.height, width, pixels };
        }
        if height != self.height {
            let taps = Taps::new(self.height, height);
            let mut pixels = vec![0u8; height * width * 3];
            for y in 0..height {
                for x in 0..width {
                    for c in 0..3 {
                        pixels[(y * width + x) * 3 + c] = taps.apply(y, |i| image.pixels[(i * width + x) * 3 + c]);
                    }
                }
            }
            image = Rgb { height, width, pixels };
        }
        image
    }
}

/// Pillow's fixed-point precision for 8-bit images.
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// For each output index, the first input index and the fixed-point weights
/// of the inputs from there (Pillow's `precompute_coeffs` and
/// `normalize_coeffs_8bpc` for the bilinear filter, support 1).
struct Taps {
    first: Vec<usize>,
    weights: Vec<Vec<i32>>,
}

impl Taps {
    fn new(in_size: usize, out_size: usize) -> Taps {
        let scale = in_size as f64 / out_size as f64;
        let filter_scale = scale.max(1.0);
        let support = filter_scale;
        let inverse_scale = 1.0 / filter_scale;
        let (mut first, mut weights) = (Vec::with_capacity(out_size), Vec::with_capacity(out_size));
        for out in 0..out_size {
            let center = (out as f64 + 0.5) * scale;
            let min = ((center - support + 0.5) as i64).max(0) as usize;
            let max = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let raw: Vec<f64> = (min..max)
                .map(|i| {
                    let x = ((i as f64 - center + 0.5) * inverse_scale).abs();
                    if x < 1.0 {
                        1.0 - x
                    } else {
                        0.0
                    }
                })
                .collect();
            let sum: f64 = raw.iter().sum();
            let unit = (1u32 << PRECISION_BITS) as f64;
            let fixed = raw
                .iter()
                .map(|&w| {
                    let w = if sum != 0.0 { w / sum } else { w };
                    if w < 0.0 {
                        (-0.5 + w * unit) as i32
                    } else {
                        (0.5 + w * unit) as i32
                    }
                })
                .collect();
            first.push(min);
            weights.push(fixed);
        }
        Taps { first, weights }
    }

    fn apply(&self, out: usize, input: impl Fn(usize) -> u8) -> u8 {
        let mut sum: i32 = 1 << (PRECISION_BITS - 1);
        for (k, &w) in self.weights[out].iter().enumerate() {
            sum += input(self.first[out] + k) as i32 * w;
        }
        (sum >> PRECISION_BITS).clamp(0, 255) as u8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(height: usize, width: usize) -> Rgb {
        let pixels = (0..height * width * 3).map(|i| (i * 7 % 251) as u8).collect();
        Rgb { height, width, pixels }
    }

    #[test]
    fn rotating_twice_is_the_identity_and_once_swaps_corners() {
        let image = gradient(4, 5);
        let rotated = image.rotate_180();
        assert_eq!(&rotated.pixels[..3], &image.pixels[image.pixels.len() - 3..]);
        assert_eq!(rotated.rotate_180(), image);
    }

    #[test]
    fn a_constant_image_stays_constant_and_padding_is_black() {
        let image = Rgb { height: 40, width: 80, pixels: vec![200; 40 * 80 * 3] };
        let out = image.resize_with_pad(32, 32);
        // 80x40 -> 32x16 centred vertically: rows 8..24 grey, the rest zero.
        for y in 0..32 {
            let row = &out.pixels[y * 96..(y + 1) * 96];
            let expected = if (8..24).contains(&y) { 200 } else { 0 };
            assert!(row.iter().all(|&p| p == expected), "row {y}: {row:?}");
        }
    }

    #[test]
    fn the_right_size_is_returned_as_it_is() {
        let image = gradient(6, 6);
        assert_eq!(image.resize_with_pad(6, 6), image);
    }
}
