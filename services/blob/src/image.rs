//! Reading frames from image files: PGM (binary `P5` and plain `P2`, 8 or
//! 16 bits) and PNG (grey, grey + alpha, RGB, RGBA, palette; 1 to 16 bits),
//! all turned into 8-bit grey (colour by Rec. 601 luma, alpha ignored,
//! 16-bit scaled to 8). Files are untrusted: every size is checked before
//! anything is allocated, and a broken file is an error naming what is
//! wrong, never a panic.

use std::path::{Path, PathBuf};

use crate::frame::GrayFrame;

/// Largest image side accepted, pixels.
pub const MAX_SIDE: u32 = trackbus_support::lab::blob::MAX_SIDE_PX;

/// Why an image cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The file cannot be read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Neither a PGM nor a PNG file.
    #[error("not a PGM (P2/P5) or PNG image (it starts with {start:02x?})")]
    UnknownFormat {
        /// Its first bytes.
        start: Vec<u8>,
    },
    /// The PGM header is broken.
    #[error("broken PGM header: {0}")]
    PgmHeader(&'static str),
    /// The PGM pixel data is short or has a bad value.
    #[error("broken PGM data: {0}")]
    PgmData(String),
    /// The PNG decoder refused the file.
    #[error("broken PNG: {0}")]
    Png(#[from] png::DecodingError),
    /// The image is larger than [`MAX_SIDE`] or empty.
    #[error("image of {width}×{height} pixels; accepted are 1 to {MAX_SIDE} per side")]
    Size {
        /// Width.
        width: u64,
        /// Height.
        height: u64,
    },
    /// An image in a file, with the file's name.
    #[error("{path}")]
    In {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        #[source]
        source: Box<ImageError>,
    },
}

fn check_size(width: u64, height: u64) -> Result<(u32, u32), ImageError> {
    if width == 0 || height == 0 || width > u64::from(MAX_SIDE) || height > u64::from(MAX_SIDE) {
        return Err(ImageError::Size { width, height });
    }
    Ok((width as u32, height as u32))
}

/// Decodes an image file's bytes (PGM or PNG, told by their first bytes)
/// into `frame`.
pub fn decode(bytes: &[u8], frame: &mut GrayFrame) -> Result<(), ImageError> {
    if bytes.starts_with(b"P5") || bytes.starts_with(b"P2") {
        decode_pgm(bytes, frame)
    } else if bytes.starts_with(&[0x89, b'P', b'N', b'G']) {
        decode_png(bytes, frame)
    } else {
        Err(ImageError::UnknownFormat {
            start: bytes.iter().take(4).copied().collect(),
        })
    }
}

/// Reads and decodes the image file `path` into `frame`.
pub fn read(path: &Path, frame: &mut GrayFrame) -> Result<(), ImageError> {
    let bytes = std::fs::read(path).map_err(|source| ImageError::Io {
        path: path.to_owned(),
        source,
    })?;
    decode(&bytes, frame).map_err(|e| ImageError::In {
        path: path.to_owned(),
        source: Box::new(e),
    })
}

/// Cursor over a PGM header.
struct Header<'a> {
    b: &'a [u8],
    at: usize,
}

impl Header<'_> {
    fn skip_space_and_comments(&mut self) {
        loop {
            while self.at < self.b.len() && self.b[self.at].is_ascii_whitespace() {
                self.at += 1;
            }
            if self.at < self.b.len() && self.b[self.at] == b'#' {
                while self.at < self.b.len() && self.b[self.at] != b'\n' {
                    self.at += 1;
                }
            } else {
                return;
            }
        }
    }

    fn number(&mut self, what: &'static str) -> Result<u64, ImageError> {
        self.skip_space_and_comments();
        let start = self.at;
        while self.at < self.b.len() && self.b[self.at].is_ascii_digit() {
            self.at += 1;
            if self.at - start > 9 {
                return Err(ImageError::PgmHeader(what));
            }
        }
        if start == self.at {
            return Err(ImageError::PgmHeader(what));
        }
        std::str::from_utf8(&self.b[start..self.at])
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or(ImageError::PgmHeader(what))
    }
}

/// Decodes a PGM image (`P5` binary or `P2` plain, maxval 1 to 65535).
pub fn decode_pgm(bytes: &[u8], frame: &mut GrayFrame) -> Result<(), ImageError> {
    let plain = bytes.starts_with(b"P2");
    if !plain && !bytes.starts_with(b"P5") {
        return Err(ImageError::PgmHeader("no P5/P2 magic number"));
    }
    let mut h = Header { b: bytes, at: 2 };
    let width = h.number("width missing or not a number")?;
    let height = h.number("height missing or not a number")?;
    let maxval = h.number("maxval missing or not a number")?;
    if maxval == 0 || maxval > 65535 {
        return Err(ImageError::PgmHeader("maxval must be 1 to 65535"));
    }
    let (w, hgt) = check_size(width, height)?;
    let n = w as usize * hgt as usize;
    let scale = |v: u64| -> u8 { ((v * 255 + maxval / 2) / maxval).min(255) as u8 };
    if plain {
        frame.resize(w, hgt);
        let out = frame.data_mut();
        for (i, px) in out.iter_mut().enumerate() {
            let v = h.number("").map_err(|_| {
                ImageError::PgmData(format!("pixel {i} of {n} missing or not a number"))
            })?;
            if v > maxval {
                return Err(ImageError::PgmData(format!(
                    "pixel {i} is {v}, above maxval {maxval}"
                )));
            }
            *px = scale(v);
        }
        return Ok(());
    }
    // Exactly one whitespace byte after maxval, then the raster.
    if h.at >= bytes.len() || !bytes[h.at].is_ascii_whitespace() {
        return Err(ImageError::PgmHeader("no whitespace after maxval"));
    }
    let data = &bytes[h.at + 1..];
    let bpp = if maxval < 256 { 1 } else { 2 };
    if data.len() < n * bpp {
        return Err(ImageError::PgmData(format!(
            "{} bytes of pixels for {w}×{hgt} at {bpp} byte(s) each, need {}",
            data.len(),
            n * bpp
        )));
    }
    frame.resize(w, hgt);
    let out = frame.data_mut();
    if bpp == 1 {
        if maxval == 255 {
            out.copy_from_slice(&data[..n]);
        } else {
            for (o, &v) in out.iter_mut().zip(data) {
                *o = scale(u64::from(v).min(maxval));
            }
        }
    } else {
        for (o, v) in out.iter_mut().zip(data.chunks_exact(2)) {
            let v = u64::from(u16::from_be_bytes([v[0], v[1]]));
            *o = scale(v.min(maxval));
        }
    }
    Ok(())
}

/// Decodes a PNG image to 8-bit grey.
pub fn decode_png(bytes: &[u8], frame: &mut GrayFrame) -> Result<(), ImageError> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    // Bound what a hostile header can make the decoder allocate.
    decoder.set_limits(png::Limits {
        bytes: 4 * MAX_SIDE as usize * MAX_SIDE as usize,
    });
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info()?;
    let (w, h) = {
        let info = reader.info();
        check_size(u64::from(info.width), u64::from(info.height))?
    };
    let size = reader.output_buffer_size().ok_or(ImageError::Size {
        width: u64::from(w),
        height: u64::from(h),
    })?;
    let mut buf = vec![0u8; size];
    let out = reader.next_frame(&mut buf)?;
    let channels = out.color_type.samples();
    let line = out.line_size;
    frame.resize(w, h);
    let dst = frame.data_mut();
    for y in 0..h as usize {
        let src = &buf[y * line..y * line + w as usize * channels];
        let row = &mut dst[y * w as usize..(y + 1) * w as usize];
        match out.color_type {
            png::ColorType::Grayscale | png::ColorType::GrayscaleAlpha => {
                for (d, s) in row.iter_mut().zip(src.chunks_exact(channels)) {
                    *d = s[0];
                }
            }
            png::ColorType::Rgb | png::ColorType::Rgba | png::ColorType::Indexed => {
                for (d, s) in row.iter_mut().zip(src.chunks_exact(channels)) {
                    *d = luma(s[0], s[1], s[2]);
                }
            }
        }
    }
    Ok(())
}

/// Rec. 601 luma of an 8-bit RGB pixel.
#[inline]
pub fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((77 * u32::from(r) + 150 * u32::from(g) + 29 * u32::from(b) + 128) >> 8) as u8
}

/// Writes `frame` as a binary PGM (for recording frames and for tests).
pub fn encode_pgm(frame: &GrayFrame) -> Vec<u8> {
    let mut out = format!("P5\n{} {}\n255\n", frame.width(), frame.height()).into_bytes();
    out.extend_from_slice(frame.data());
    out
}

/// Writes `frame` as an 8-bit grey PNG.
pub fn encode_png(frame: &GrayFrame) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, frame.width(), frame.height());
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header()?;
        w.write_image_data(frame.data())?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> GrayFrame {
        let mut f = GrayFrame::new(7, 5);
        for (i, p) in f.data_mut().iter_mut().enumerate() {
            *p = (i * 7 % 256) as u8;
        }
        f
    }

    #[test]
    fn pgm_round_trips_binary_and_plain() {
        let f = sample();
        let mut g = GrayFrame::default();
        decode(&encode_pgm(&f), &mut g).unwrap();
        assert_eq!(g, f);
        let mut plain = String::from("P2\n# a comment\n7 5\n255\n");
        for p in f.data() {
            plain.push_str(&format!("{p} "));
        }
        decode(plain.as_bytes(), &mut g).unwrap();
        assert_eq!(g, f);
    }

    #[test]
    fn pgm_sixteen_bit_and_small_maxval_are_scaled() {
        let mut b = b"P5 2 1 65535\n".to_vec();
        b.extend_from_slice(&[0xff, 0xff, 0x80, 0x00]);
        let mut g = GrayFrame::default();
        decode(&b, &mut g).unwrap();
        assert_eq!(g.data(), &[255, 128]);
        let b = b"P2 3 1 15\n0 15 8\n";
        decode(b, &mut g).unwrap();
        assert_eq!(g.data(), &[0, 255, 136]);
    }

    #[test]
    fn png_grey_and_colour_decode_to_grey() {
        let f = sample();
        let mut g = GrayFrame::default();
        decode(&encode_png(&f).unwrap(), &mut g).unwrap();
        assert_eq!(g, f);
        // RGB: luma.
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, 2, 1);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().unwrap();
            w.write_image_data(&[255, 255, 255, 255, 0, 0]).unwrap();
        }
        decode(&out, &mut g).unwrap();
        assert_eq!(g.data(), &[255, luma(255, 0, 0)]);
        // 16-bit grey: the high byte.
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, 1, 1);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            let mut w = enc.write_header().unwrap();
            w.write_image_data(&[0xab, 0xcd]).unwrap();
        }
        decode(&out, &mut g).unwrap();
        assert_eq!(g.data(), &[0xab]);
    }

    #[test]
    fn corrupt_files_are_clear_errors() {
        let mut g = GrayFrame::default();
        let png = encode_png(&sample()).unwrap();
        let mut flipped = png.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 0xff;
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (b"hello".to_vec(), "not a PGM"),
            (b"P5 7".to_vec(), "height missing"),
            (b"P5 7 5 255\n".to_vec(), "0 bytes of pixels"),
            (b"P5 7 5 0\n".to_vec(), "maxval must be"),
            (b"P5 0 5 255\n".to_vec(), "0×5"),
            (b"P5 99999 99999 255\n".to_vec(), "99999×99999"),
            (b"P5 99999999999 1 255\n".to_vec(), "width"),
            (b"P2 2 1 10\n5 11\n".to_vec(), "above maxval"),
            (b"P2 2 1 10\n5\n".to_vec(), "pixel 1 of 2"),
            (png[..png.len() / 2].to_vec(), "broken PNG"),
            (flipped, "broken PNG"),
        ];
        for (bytes, needle) in cases {
            let e = decode(&bytes, &mut g).unwrap_err().to_string();
            assert!(e.contains(needle), "{needle:?} not in {e:?}");
        }
    }

    #[test]
    fn read_names_the_file() {
        let dir = std::env::temp_dir().join(format!("blob-img-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.pgm");
        std::fs::write(&p, b"P5 3 3 255\n12").unwrap();
        let e = read(&p, &mut GrayFrame::default()).unwrap_err();
        let msg = format!("{e}: {}", std::error::Error::source(&e).unwrap());
        assert!(
            msg.contains("bad.pgm") && msg.contains("2 bytes of pixels"),
            "{msg}"
        );
        let e = read(&dir.join("missing.png"), &mut GrayFrame::default()).unwrap_err();
        assert!(e.to_string().contains("missing.png"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
