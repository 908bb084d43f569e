//! Media for the labeling page, served so that nothing but the pictures tells the two sides
//! apart: no `ETag` or `Last-Modified` (they carried the files' write times, and trajectory
//! a's files are written before b's), and each assignment's files padded by a length drawn
//! from a server secret and the assignment, so a repeat of a pair (same videos) does not come
//! back byte for byte and its byte length does not identify it. The padding is a container
//! no player shows: an MP4 `free` box appended after the last box, or a private ancillary PNG
//! chunk before `IEND`. Range requests (video seeking) are answered on the padded bytes.

use std::path::Path;

use axum::body::Body;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::Response;
use sha2::{Digest, Sha256};

use super::error::ApiError;
use crate::data::objects::Objects;

/// The candidate for the project's padding secret (kept in the database,
/// `store::secrets::media_key`): the data dir's `media.key` where an older pairlab made one (so
/// its assignments keep their padding), else 32 fresh random bytes. Nothing is written here.
pub fn key_candidate(data: &Path) -> std::io::Result<[u8; 32]> {
    let path = data.join("media.key");
    match std::fs::read(&path) {
        Ok(b) if b.len() == 32 => {
            let mut k = [0u8; 32];
            k.copy_from_slice(&b);
            Ok(k)
        }
        Ok(_) => Err(std::io::Error::other(format!(
            "{} is not 32 bytes; delete it to make a new one",
            path.display()
        ))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(rand::random()),
        Err(e) => Err(e),
    }
}

/// Padding bytes for `file` of `assignment`: 16 to 4,111, fixed for the pair (secret,
/// assignment, file), unpredictable without the secret.
pub fn pad_len(secret: &[u8; 32], assignment: &str, file: &str) -> usize {
    let mut h = Sha256::new();
    h.update(secret);
    h.update(assignment.as_bytes());
    h.update([0]);
    h.update(file.as_bytes());
    let d = h.finalize();
    16 + (u16::from_le_bytes([d[0], d[1]]) as usize % 4096)
}

/// CRC-32 (ISO-HDLC, as PNG uses it).
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// `bytes` with `n` bytes of padding that players and decoders skip (see the module doc).
/// Files that are not MP4 or PNG, or too short, are returned as they are.
pub fn padded(mut bytes: Vec<u8>, kind: &str, n: usize) -> Vec<u8> {
    match kind {
        "mp4" if n >= 8 => {
            bytes.extend_from_slice(&(n as u32).to_be_bytes());
            bytes.extend_from_slice(b"free");
            bytes.resize(bytes.len() + n - 8, 0);
            bytes
        }
        "png" if bytes.len() >= 12 && bytes[bytes.len() - 8..bytes.len() - 4] == *b"IEND" => {
            let iend = bytes.split_off(bytes.len() - 12);
            // A private (2nd letter lower case), ancillary (1st lower case), safe-to-copy
            // chunk: decoders skip it.
            let mut chunk = Vec::with_capacity(n + 4);
            chunk.extend_from_slice(b"prVt");
            chunk.resize(4 + n, 0);
            bytes.extend_from_slice(&(n as u32).to_be_bytes());
            bytes.extend_from_slice(&chunk);
            bytes.extend_from_slice(&crc32(&chunk).to_be_bytes());
            bytes.extend_from_slice(&iend);
            bytes
        }
        _ => bytes,
    }
}

/// A single `bytes=` range of a body of `len` bytes: `Ok(None)` for none (or several, which
/// are answered whole), `Err(())` for one that cannot be satisfied.
fn range(headers: &HeaderMap, len: usize) -> Result<Option<(usize, usize)>, ()> {
    let Some(v) = headers.get(header::RANGE).and_then(|v| v.to_str().ok()) else {
        return Ok(None);
    };
    let Some(spec) = v.trim().strip_prefix("bytes=") else {
        return Ok(None);
    };
    if spec.contains(',') {
        return Ok(None);
    }
    let (a, b) = spec.split_once('-').ok_or(())?;
    let (a, b) = (a.trim(), b.trim());
    let (start, end) = if a.is_empty() {
        let n: usize = b.parse().map_err(|_| ())?;
        if n == 0 {
            return Err(());
        }
        (len.saturating_sub(n), len.checked_sub(1).ok_or(())?)
    } else {
        let start: usize = a.parse().map_err(|_| ())?;
        let end = if b.is_empty() {
            len.checked_sub(1).ok_or(())?
        } else {
            b.parse::<usize>()
                .map_err(|_| ())?
                .min(len.saturating_sub(1))
        };
        (start, end)
    };
    if start > end || start >= len {
        return Err(());
    }
    Ok(Some((start, end)))
}

/// One of a rendered trajectory's two files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MediaFile {
    Video,
    Poster,
}

impl MediaFile {
    /// From a file name, `video.mp4` or `poster.png` (the admin's and the examples' names).
    pub fn named(file: &str) -> Result<MediaFile, ApiError> {
        match file {
            "video.mp4" => Ok(MediaFile::Video),
            "poster.png" => Ok(MediaFile::Poster),
            _ => Err(ApiError::not_found(format!("no media {file:?}"))),
        }
    }

    /// From a file extension, `mp4` or `png`.
    pub fn with_extension(ext: &str) -> Option<MediaFile> {
        match ext {
            "mp4" => Some(MediaFile::Video),
            "png" => Some(MediaFile::Poster),
            _ => None,
        }
    }

    /// The object's kind in the store (its extension).
    pub fn kind(self) -> &'static str {
        match self {
            MediaFile::Video => "mp4",
            MediaFile::Poster => "png",
        }
    }

    pub fn mime(self) -> &'static str {
        match self {
            MediaFile::Video => "video/mp4",
            MediaFile::Poster => "image/png",
        }
    }

    /// Of a trajectory's (video, poster) objects, this file's.
    pub fn of(self, (video, poster): (String, String)) -> String {
        match self {
            MediaFile::Video => video,
            MediaFile::Poster => poster,
        }
    }
}

/// Serves stored media `object`: read off the async runtime's threads, with `padding` bytes
/// of padding when given (a labeler's assignment), a Range request answered, none of the
/// file's times in the headers. Every media route ends here.
pub async fn serve(
    objects: &Objects,
    object: &str,
    file: MediaFile,
    padding: Option<usize>,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    // From a bucket: a verified copy cached in this server's data dir, fetched once.
    let path = objects.fetch(object, file.kind()).await?;
    let bytes = tokio::fs::read(&path).await.map_err(ApiError::internal)?;
    let body = match padding {
        Some(n) => padded(bytes, file.kind(), n),
        None => bytes,
    };
    Ok(respond(body, file.mime(), headers))
}

/// The response for `body` (already padded) of content type `mime`, honouring a Range.
fn respond(body: Vec<u8>, mime: &'static str, headers: &HeaderMap) -> Response {
    let len = body.len();
    let mut r = match range(headers, len) {
        Ok(None) => {
            let mut r = Response::new(Body::from(body));
            r.headers_mut()
                .insert(header::CONTENT_LENGTH, HeaderValue::from(len));
            r
        }
        Ok(Some((a, b))) => {
            let mut r = Response::new(Body::from(body[a..=b].to_vec()));
            *r.status_mut() = StatusCode::PARTIAL_CONTENT;
            let h = r.headers_mut();
            h.insert(header::CONTENT_LENGTH, HeaderValue::from(b - a + 1));
            if let Ok(v) = HeaderValue::from_str(&format!("bytes {a}-{b}/{len}")) {
                h.insert(header::CONTENT_RANGE, v);
            }
            r
        }
        Err(()) => {
            let mut r = Response::new(Body::empty());
            *r.status_mut() = StatusCode::RANGE_NOT_SATISFIABLE;
            if let Ok(v) = HeaderValue::from_str(&format!("bytes */{len}")) {
                r.headers_mut().insert(header::CONTENT_RANGE, v);
            }
            r
        }
    };
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(mime));
    h.insert(header::ACCEPT_RANGES, HeaderValue::from_static("bytes"));
    h.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("private, max-age=86400"),
    );
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_png_reference() {
        // The CRC of an IEND chunk's type, as every PNG ends: AE 42 60 82.
        assert_eq!(crc32(b"IEND"), 0xAE42_6082);
    }

    #[test]
    fn padding_keeps_files_valid_and_varies_by_assignment() {
        let k = [7u8; 32];
        let (a, b) = (
            pad_len(&k, "aaaa", "left.mp4"),
            pad_len(&k, "bbbb", "left.mp4"),
        );
        assert!((16..4112).contains(&a) && (16..4112).contains(&b));
        assert_eq!(a, pad_len(&k, "aaaa", "left.mp4"), "fixed per assignment");
        assert_ne!(
            pad_len(&[8u8; 32], "aaaa", "left.mp4"),
            a,
            "depends on the secret"
        );
        let mp4 = padded(vec![1, 2, 3], "mp4", 20);
        assert_eq!(mp4.len(), 23);
        assert_eq!(&mp4[3..11], &[0, 0, 0, 20, b'f', b'r', b'e', b'e']);
        // A real PNG stays decodable with the chunk in.
        let mut png = std::io::Cursor::new(Vec::new());
        image::RgbImage::from_raw(2, 1, vec![1, 2, 3, 4, 5, 6])
            .unwrap()
            .write_to(&mut png, image::ImageFormat::Png)
            .unwrap();
        let png = png.into_inner();
        let p = padded(png.clone(), "png", 100);
        assert_eq!(p.len(), png.len() + 112);
        let back = image::load_from_memory_with_format(&p, image::ImageFormat::Png).unwrap();
        assert_eq!(back.to_rgb8().into_raw(), [1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn ranges() {
        let h = |v: &str| {
            let mut m = HeaderMap::new();
            m.insert(header::RANGE, HeaderValue::from_str(v).unwrap());
            m
        };
        assert_eq!(range(&HeaderMap::new(), 10), Ok(None));
        assert_eq!(range(&h("bytes=0-99"), 1000), Ok(Some((0, 99))));
        assert_eq!(range(&h("bytes=5-"), 10), Ok(Some((5, 9))));
        assert_eq!(range(&h("bytes=-3"), 10), Ok(Some((7, 9))));
        assert_eq!(range(&h("bytes=0-99"), 10), Ok(Some((0, 9))));
        assert_eq!(range(&h("bytes=10-"), 10), Err(()));
        assert_eq!(range(&h("bytes=0-1,3-4"), 10), Ok(None));
        let r = respond(vec![0; 10], "video/mp4", &h("bytes=2-4"));
        assert_eq!(r.status(), 206);
        assert_eq!(r.headers()["content-range"], "bytes 2-4/10");
        assert!(r.headers().get("etag").is_none() && r.headers().get("last-modified").is_none());
    }
}
