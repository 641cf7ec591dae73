//! PNG reading and writing for 8-bit grayscale and 16-bit depth images.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;

use crate::error::DatasetError;
use crate::image::Image;

fn png_err(path: &Path, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Png {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn decode(
    path: &Path,
) -> Result<(usize, usize, png::ColorType, png::BitDepth, Vec<u8>), DatasetError> {
    let file = File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let decoder = png::Decoder::new(BufReader::new(file));
    let mut reader = decoder.read_info().map_err(|e| png_err(path, e))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| png_err(path, "image too large"))?;
    let mut buf = vec![0; size];
    let info = reader.next_frame(&mut buf).map_err(|e| png_err(path, e))?;
    buf.truncate(info.buffer_size());
    Ok((
        info.width as usize,
        info.height as usize,
        info.color_type,
        info.bit_depth,
        buf,
    ))
}

/// Reads an 8-bit PNG as grayscale (RGB/RGBA are converted by averaging the colour channels).
pub fn read_png_gray8(path: &Path) -> Result<Image<u8>, DatasetError> {
    let (w, h, color, depth, buf) = decode(path)?;
    if depth != png::BitDepth::Eight {
        return Err(png_err(
            path,
            format!("expected 8-bit samples, found {depth:?}"),
        ));
    }
    let channels = match color {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(png_err(path, "indexed PNG not supported")),
    };
    let data: Vec<u8> = match channels {
        1 => buf,
        2 => buf.chunks_exact(2).map(|c| c[0]).collect(),
        _ => buf
            .chunks_exact(channels)
            .map(|c| ((u16::from(c[0]) + u16::from(c[1]) + u16::from(c[2])) / 3) as u8)
            .collect(),
    };
    Image::from_vec(w, h, data).map_err(|e| png_err(path, e))
}

/// Reads a 16-bit grayscale PNG (e.g. a depth image).
pub fn read_png_gray16(path: &Path) -> Result<Image<u16>, DatasetError> {
    let (w, h, color, depth, buf) = decode(path)?;
    if depth != png::BitDepth::Sixteen || color != png::ColorType::Grayscale {
        return Err(png_err(
            path,
            format!("expected 16-bit grayscale, found {color:?} {depth:?}"),
        ));
    }
    let data = buf
        .chunks_exact(2)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect();
    Image::from_vec(w, h, data).map_err(|e| png_err(path, e))
}

fn encode(
    path: &Path,
    width: usize,
    height: usize,
    (color, depth): (png::ColorType, png::BitDepth),
    bytes: &[u8],
) -> Result<(), DatasetError> {
    let file = File::create(path).map_err(|e| DatasetError::io(path, e))?;
    let w = u32::try_from(width).map_err(|e| png_err(path, e))?;
    let h = u32::try_from(height).map_err(|e| png_err(path, e))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), w, h);
    encoder.set_color(color);
    encoder.set_depth(depth);
    let mut writer = encoder.write_header().map_err(|e| png_err(path, e))?;
    writer
        .write_image_data(bytes)
        .map_err(|e| png_err(path, e))?;
    writer.finish().map_err(|e| png_err(path, e))
}

/// Writes an 8-bit grayscale PNG.
pub fn write_png_gray8(path: &Path, image: &Image<u8>) -> Result<(), DatasetError> {
    encode(
        path,
        image.width(),
        image.height(),
        (png::ColorType::Grayscale, png::BitDepth::Eight),
        image.as_slice(),
    )
}

/// Writes a 16-bit grayscale PNG.
pub fn write_png_gray16(path: &Path, image: &Image<u16>) -> Result<(), DatasetError> {
    let bytes: Vec<u8> = image
        .as_slice()
        .iter()
        .flat_map(|v| v.to_be_bytes())
        .collect();
    encode(
        path,
        image.width(),
        image.height(),
        (png::ColorType::Grayscale, png::BitDepth::Sixteen),
        &bytes,
    )
}

/// Writes an 8-bit RGB PNG of `width x height` pixels from `rgb` (row-major, 3 bytes a
/// pixel): the one writer of the workspace's pictures (figures, TESDF slices).
///
/// # Errors
/// [`DatasetError`] if `rgb` does not hold `3 * width * height` bytes or the file cannot be
/// written.
pub fn write_png_rgb8(
    path: &Path,
    width: usize,
    height: usize,
    rgb: &[u8],
) -> Result<(), DatasetError> {
    if width.checked_mul(height).and_then(|n| n.checked_mul(3)) != Some(rgb.len()) {
        return Err(png_err(
            path,
            format!("{} bytes for {width} x {height} RGB pixels", rgb.len()),
        ));
    }
    encode(
        path,
        width,
        height,
        (png::ColorType::Rgb, png::BitDepth::Eight),
        rgb,
    )
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
mod tests {
    use super::*;

    #[test]
    fn an_rgb_picture_round_trips_through_the_png_decoder() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rgb.png");
        let rgb: Vec<u8> = (0..3 * 5 * 4).map(|i| (i * 7 % 256) as u8).collect();
        write_png_rgb8(&path, 5, 4, &rgb).unwrap();
        let decoder = png::Decoder::new(std::io::BufReader::new(File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut back = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut back).unwrap();
        assert_eq!((info.width, info.height), (5, 4));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(&back[..info.buffer_size()], &rgb[..]);
        // The wrong number of bytes is an error, and no file is left half written.
        let short = dir.path().join("short.png");
        assert!(write_png_rgb8(&short, 5, 4, &rgb[1..]).is_err());
        assert!(!short.exists());
    }
}
