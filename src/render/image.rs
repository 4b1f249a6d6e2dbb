//! An RGBA8 image on the CPU: what the renderer reads back and the plotter draws into,
//! with the few drawing primitives they need (filled rectangles, anti-aliased lines via a
//! coverage mask, bitmap text) and PNG encoding.
use super::font;
use crate::{Error, Result};
use std::path::Path;

/// Straight (not premultiplied) 8-bit RGBA, sRGB-encoded, rows top to bottom.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    width: u32,
    height: u32,
    rgba: Vec<u8>,
}

/// An axis-aligned pixel rectangle: x in `x0..x1`, y in `y0..y1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rect {
    pub x0: i32,
    pub y0: i32,
    pub x1: i32,
    pub y1: i32,
}

impl Rect {
    pub fn width(&self) -> i32 {
        self.x1 - self.x0
    }
    pub fn height(&self) -> i32 {
        self.y1 - self.y0
    }
}

impl Image {
    /// A `width` x `height` image filled with `color`.
    pub fn new(width: u32, height: u32, color: [u8; 4]) -> Image {
        let n = width as usize * height as usize;
        let mut rgba = Vec::with_capacity(4 * n);
        for _ in 0..n {
            rgba.extend_from_slice(&color);
        }
        Image {
            width,
            height,
            rgba,
        }
    }

    /// Wrap `rgba` (4 bytes per pixel, rows top to bottom).
    pub fn from_rgba(width: u32, height: u32, rgba: Vec<u8>) -> Result<Image> {
        let want = 4 * width as usize * height as usize;
        if rgba.len() != want {
            return Err(Error::input(format!(
                "a {width}x{height} RGBA image needs {want} bytes, got {}",
                rgba.len()
            )));
        }
        Ok(Image {
            width,
            height,
            rgba,
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    /// The pixels, 4 bytes each, rows top to bottom.
    pub fn rgba(&self) -> &[u8] {
        &self.rgba
    }

    /// The pixel at (x, y); panics outside the image (a caller bug, not bad input).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 4] {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) outside"
        );
        let i = 4 * (y as usize * self.width as usize + x as usize);
        [
            self.rgba[i],
            self.rgba[i + 1],
            self.rgba[i + 2],
            self.rgba[i + 3],
        ]
    }

    /// Blend `color` over the pixel at (x, y) with opacity `alpha` (0..=1, times the
    /// color's own alpha); points outside the image are ignored.
    pub fn blend(&mut self, x: i32, y: i32, color: [u8; 4], alpha: f32) {
        if x < 0 || y < 0 || x >= self.width as i32 || y >= self.height as i32 {
            return;
        }
        let a = (alpha.clamp(0.0, 1.0) * color[3] as f32 / 255.0).clamp(0.0, 1.0);
        if a <= 0.0 {
            return;
        }
        let i = 4 * (y as usize * self.width as usize + x as usize);
        let px = &mut self.rgba[i..i + 4];
        for c in 0..3 {
            px[c] = (px[c] as f32 + (color[c] as f32 - px[c] as f32) * a).round() as u8;
        }
        px[3] = (px[3] as f32 + (255.0 - px[3] as f32) * a).round() as u8;
    }

    /// Fill `rect` (clipped to the image) with `color`, blended by its alpha.
    pub fn fill_rect(&mut self, rect: Rect, color: [u8; 4]) {
        let (x0, x1) = (rect.x0.max(0), rect.x1.min(self.width as i32));
        let (y0, y1) = (rect.y0.max(0), rect.y1.min(self.height as i32));
        for y in y0..y1 {
            for x in x0..x1 {
                self.blend(x, y, color, 1.0);
            }
        }
    }

    /// A one-pixel outline just inside `rect`.
    pub fn stroke_rect(&mut self, rect: Rect, color: [u8; 4]) {
        let Rect { x0, y0, x1, y1 } = rect;
        self.fill_rect(
            Rect {
                x0,
                y0,
                x1,
                y1: y0 + 1,
            },
            color,
        );
        self.fill_rect(
            Rect {
                x0,
                y0: y1 - 1,
                x1,
                y1,
            },
            color,
        );
        self.fill_rect(
            Rect {
                x0,
                y0: y0 + 1,
                x1: x0 + 1,
                y1: y1 - 1,
            },
            color,
        );
        self.fill_rect(
            Rect {
                x0: x1 - 1,
                y0: y0 + 1,
                x1,
                y1: y1 - 1,
            },
            color,
        );
    }

    /// Copy `src` with its top-left corner at (x, y), clipped to this image.
    pub fn blit(&mut self, src: &Image, x: i32, y: i32) {
        for sy in 0..src.height as i32 {
            let dy = y + sy;
            if dy < 0 || dy >= self.height as i32 {
                continue;
            }
            let sx0 = (-x).max(0);
            let sx1 = (self.width as i32 - x).min(src.width as i32);
            if sx0 >= sx1 {
                continue;
            }
            let s = 4 * (sy as usize * src.width as usize + sx0 as usize);
            let d = 4 * (dy as usize * self.width as usize + (x + sx0) as usize);
            let n = 4 * (sx1 - sx0) as usize;
            self.rgba[d..d + n].copy_from_slice(&src.rgba[s..s + n]);
        }
    }

    /// Draw `text` in the built-in 5x7 font, each font pixel a `scale` x `scale` block,
    /// with its top-left corner at (x, y). Characters outside printable ASCII show as a box.
    pub fn draw_text(&mut self, x: i32, y: i32, text: &str, color: [u8; 4], scale: u32) {
        let s = scale.max(1) as i32;
        for (i, ch) in text.chars().enumerate() {
            let gx = x + i as i32 * font::ADVANCE as i32 * s;
            let drop = font::drop_of(ch);
            for (r, bits) in font::glyph(ch).iter().enumerate() {
                let r = r + drop;
                for c in 0..font::WIDTH {
                    if bits & (1 << (font::WIDTH - 1 - c)) != 0 {
                        let px = gx + c as i32 * s;
                        let py = y + r as i32 * s;
                        self.fill_rect(
                            Rect {
                                x0: px,
                                y0: py,
                                x1: px + s,
                                y1: py + s,
                            },
                            color,
                        );
                    }
                }
            }
        }
    }

    /// Draw `text` turned a quarter turn counter-clockwise (read bottom to top), its
    /// baseline-left corner at (x, y): the first character sits lowest.
    pub fn draw_text_up(&mut self, x: i32, y: i32, text: &str, color: [u8; 4], scale: u32) {
        let s = scale.max(1) as i32;
        for (i, ch) in text.chars().enumerate() {
            let gy = y - i as i32 * font::ADVANCE as i32 * s;
            let drop = font::drop_of(ch);
            for (r, bits) in font::glyph(ch).iter().enumerate() {
                let r = r + drop;
                for c in 0..font::WIDTH {
                    if bits & (1 << (font::WIDTH - 1 - c)) != 0 {
                        // glyph column c runs up the image, glyph row r runs right
                        let px = x + r as i32 * s;
                        let py = gy - (c as i32 + 1) * s;
                        self.fill_rect(
                            Rect {
                                x0: px,
                                y0: py,
                                x1: px + s,
                                y1: py + s,
                            },
                            color,
                        );
                    }
                }
            }
        }
    }

    /// Composite `color` through a coverage mask covering `rect` (row-major, one value in
    /// 0..=1 per pixel of the rectangle).
    pub fn composite_mask(&mut self, rect: Rect, mask: &[f32], color: [u8; 4]) {
        let w = rect.width().max(0) as usize;
        assert_eq!(mask.len(), w * rect.height().max(0) as usize);
        for (i, &a) in mask.iter().enumerate() {
            if a > 0.0 {
                let x = rect.x0 + (i % w) as i32;
                let y = rect.y0 + (i / w) as i32;
                self.blend(x, y, color, a);
            }
        }
    }

    /// The image as PNG bytes (8-bit RGBA).
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        if self.width == 0 || self.height == 0 {
            return Err(Error::input(format!(
                "cannot encode a {}x{} image as PNG",
                self.width, self.height
            )));
        }
        let mut bytes = Vec::new();
        let fail = |e: png::EncodingError| Error::input(format!("PNG encoding failed: {e}"));
        {
            let mut encoder = png::Encoder::new(&mut bytes, self.width, self.height);
            encoder.set_color(png::ColorType::Rgba);
            encoder.set_depth(png::BitDepth::Eight);
            encoder.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
            let mut writer = encoder.write_header().map_err(fail)?;
            writer.write_image_data(&self.rgba).map_err(fail)?;
            writer.finish().map_err(fail)?;
        }
        Ok(bytes)
    }

    /// Write the image as a PNG file, atomically (a crash never leaves half a file).
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let bytes = self.encode_png().map_err(|e| e.in_file(path))?;
        crate::error::write_atomic(path, &bytes)
    }
}

/// Coverage of a round-capped line of half-width `radius` from `a` to `b` (pixel units,
/// pixel centres at +0.5) over the pixels of `clip`, max-accumulated into `mask` (row-major
/// over `clip`), so overlapping segments of one polyline never darken their joints.
pub(crate) fn stroke_segment(
    mask: &mut [f32],
    clip: Rect,
    a: (f64, f64),
    b: (f64, f64),
    radius: f64,
) {
    let reach = radius + 1.0;
    let x0 = ((a.0.min(b.0) - reach).floor() as i32).max(clip.x0);
    let x1 = ((a.0.max(b.0) + reach).ceil() as i32).min(clip.x1);
    let y0 = ((a.1.min(b.1) - reach).floor() as i32).max(clip.y0);
    let y1 = ((a.1.max(b.1) + reach).ceil() as i32).min(clip.y1);
    let w = clip.width() as usize;
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    for y in y0..y1 {
        let py = y as f64 + 0.5;
        for x in x0..x1 {
            let px = x as f64 + 0.5;
            // distance from the pixel centre to the segment
            let t = if len2 > 0.0 {
                (((px - a.0) * dx + (py - a.1) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (qx, qy) = (a.0 + t * dx - px, a.1 + t * dy - py);
            let d = (qx * qx + qy * qy).sqrt();
            let cover = (radius + 0.5 - d).clamp(0.0, 1.0) as f32;
            if cover > 0.0 {
                let i = (y - clip.y0) as usize * w + (x - clip.x0) as usize;
                if cover > mask[i] {
                    mask[i] = cover;
                }
            }
        }
    }
}
