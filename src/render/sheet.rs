//! A batch's contact sheet: every pair's two posters (first frames) as thumbnails, side by side,
//! in a grid, so whoever made the batch sees at a glance what labelers will be shown (a blank
//! frame, a camera that misses the robot, pairs that look the same) before anyone labels it.
//!
//! Pair `k` is cell `k`, read left to right and top to bottom; in a cell, trajectory `a` is on
//! the left under a blue bar and `b` on the right under an orange bar (storage order: labelers
//! see them in a random order).

use std::path::Path;

use image::{Rgb, RgbImage, imageops};

use super::RenderError;

/// Thumbnail width in pixels (height follows the posters' aspect ratio).
pub const THUMB_WIDTH: u32 = 160;
/// Pairs per row.
pub const COLUMNS: u32 = 4;
/// At most this many pairs are drawn (the first ones); the sheet says how many it shows.
pub const MAX_PAIRS: usize = 64;

pub const GAP: u32 = 4;
pub const CELL_GAP: u32 = 12;
pub const BAR: u32 = 4;
const BACKGROUND: Rgb<u8> = Rgb([32, 32, 36]);
pub const A_BAR: Rgb<u8> = Rgb([66, 133, 244]);
pub const B_BAR: Rgb<u8> = Rgb([251, 140, 0]);

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RenderError + '_ {
    move |source| RenderError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn image_err(path: &Path, e: image::ImageError) -> RenderError {
    io(path)(std::io::Error::new(std::io::ErrorKind::InvalidData, e))
}

/// The sheet of `pairs` (each pair's `a` and `b` poster), at most [`MAX_PAIRS`] of them.
pub fn contact_sheet(pairs: &[(RgbImage, RgbImage)]) -> RgbImage {
    let pairs = &pairs[..pairs.len().min(MAX_PAIRS)];
    let thumb_h = pairs.first().map_or(THUMB_WIDTH * 3 / 4, |(a, _)| {
        (THUMB_WIDTH as u64 * a.height() as u64 / a.width().max(1) as u64).max(1) as u32
    });
    let cell_w = 2 * THUMB_WIDTH + GAP;
    let cell_h = BAR + thumb_h;
    let cols = COLUMNS.min(pairs.len().max(1) as u32);
    let rows = (pairs.len() as u32).div_ceil(cols).max(1);
    let mut sheet = RgbImage::from_pixel(
        cols * cell_w + (cols + 1) * CELL_GAP,
        rows * cell_h + (rows + 1) * CELL_GAP,
        BACKGROUND,
    );
    for (k, (a, b)) in pairs.iter().enumerate() {
        let (col, row) = (k as u32 % cols, k as u32 / cols);
        let x = CELL_GAP + col * (cell_w + CELL_GAP);
        let y = CELL_GAP + row * (cell_h + CELL_GAP);
        for (i, (poster, bar)) in [(a, A_BAR), (b, B_BAR)].into_iter().enumerate() {
            let x = x + i as u32 * (THUMB_WIDTH + GAP);
            let bar_img = RgbImage::from_pixel(THUMB_WIDTH, BAR, bar);
            imageops::overlay(&mut sheet, &bar_img, x as i64, y as i64);
            let thumb =
                imageops::resize(poster, THUMB_WIDTH, thumb_h, imageops::FilterType::Triangle);
            imageops::overlay(&mut sheet, &thumb, x as i64, (y + BAR) as i64);
        }
    }
    sheet
}

/// Reads the posters (PNG files, `a` then `b` per pair), and writes their contact sheet to
/// `out` as a PNG, atomically. Returns how many pairs it shows.
pub fn write_contact_sheet<P: AsRef<Path>>(
    posters: &[(P, P)],
    out: &Path,
) -> Result<usize, RenderError> {
    let read = |p: &Path| -> Result<RgbImage, RenderError> {
        Ok(image::open(p).map_err(|e| image_err(p, e))?.to_rgb8())
    };
    let mut pairs = Vec::with_capacity(posters.len().min(MAX_PAIRS));
    for (a, b) in posters.iter().take(MAX_PAIRS) {
        pairs.push((read(a.as_ref())?, read(b.as_ref())?));
    }
    let sheet = contact_sheet(&pairs);
    super::video::write_image(out, &sheet)?;
    Ok(pairs.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_pair_is_a_cell_with_a_left_and_b_right() {
        // Posters of one colour each, 320x240: a red, b green for pair 0; then 4 more pairs.
        let solid = |c: [u8; 3]| RgbImage::from_pixel(320, 240, Rgb(c));
        let mut pairs = vec![(solid([200, 0, 0]), solid([0, 200, 0]))];
        for _ in 0..4 {
            pairs.push((solid([0, 0, 200]), solid([200, 200, 200])));
        }
        let s = contact_sheet(&pairs);
        let thumb_h = 120;
        let cell_w = 2 * THUMB_WIDTH + GAP;
        // 4 columns, 2 rows.
        assert_eq!(s.width(), 4 * cell_w + 5 * CELL_GAP);
        assert_eq!(s.height(), 2 * (BAR + thumb_h) + 3 * CELL_GAP);
        let at = |x: u32, y: u32| s.get_pixel(x, y).0;
        let (x0, y0) = (CELL_GAP, CELL_GAP);
        assert_eq!(at(x0 + 10, y0 + 1), A_BAR.0, "a's bar");
        assert_eq!(at(x0 + THUMB_WIDTH + GAP + 10, y0 + 1), B_BAR.0, "b's bar");
        assert_eq!(at(x0 + 80, y0 + BAR + 60), [200, 0, 0], "a on the left");
        assert_eq!(at(x0 + THUMB_WIDTH + GAP + 80, y0 + BAR + 60), [0, 200, 0]);
        // Pair 4 starts the second row.
        let y1 = CELL_GAP + BAR + thumb_h + CELL_GAP;
        assert_eq!(at(x0 + 80, y1 + BAR + 60), [0, 0, 200]);
        assert_eq!(at(x0 + cell_w + CELL_GAP + 80, y1 + BAR + 60), BACKGROUND.0);
    }

    #[test]
    fn a_sheet_round_trips_through_its_file_and_an_unreadable_poster_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = |n: &str| dir.path().join(n);
        RgbImage::from_pixel(64, 48, Rgb([1, 2, 3]))
            .save(p("a.png"))
            .unwrap();
        RgbImage::from_pixel(64, 48, Rgb([4, 5, 6]))
            .save(p("b.png"))
            .unwrap();
        let n = write_contact_sheet(&[(p("a.png"), p("b.png"))], &p("sheet.png")).unwrap();
        assert_eq!(n, 1);
        let back = image::open(p("sheet.png")).unwrap().to_rgb8();
        assert_eq!(back.width(), 2 * THUMB_WIDTH + GAP + 2 * CELL_GAP);
        assert_eq!(
            back.get_pixel(CELL_GAP + 5, CELL_GAP + BAR + 5).0,
            [1, 2, 3]
        );
        std::fs::write(p("bad.png"), b"not a png").unwrap();
        let e = write_contact_sheet(&[(p("a.png"), p("bad.png"))], &p("sheet2.png"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.png"), "{e}");
        assert!(!p("sheet2.png").exists());
    }
}
