//! File-system helpers: atomic writes, fsync of files and directories, PNG
//! encode/decode with errors that name the path.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder, RgbImage, RgbaImage};

use crate::error::{DataError, Result};

/// Reads a whole file as UTF-8 text.
pub(crate) fn read_string(path: &Path) -> Result<String> {
    fs::read_to_string(path).map_err(|e| DataError::io("read", path, e))
}

/// Reads and parses a JSON file.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = read_string(path)?;
    serde_json::from_str(&text).map_err(|error| DataError::Json {
        path: path.to_owned(),
        error,
    })
}

/// Serialises `value` as pretty JSON and writes it atomically to `path`.
pub(crate) fn write_json_atomic<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value).map_err(|error| DataError::Json {
        path: path.to_owned(),
        error,
    })?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)
}

/// The temporary name used while `path` is being written.
pub(crate) fn tmp_path(path: &Path) -> PathBuf {
    let mut name = std::ffi::OsString::from(".");
    name.push(path.file_name().unwrap_or_default());
    name.push(".tmp");
    path.with_file_name(name)
}

/// Writes `bytes` to a temporary sibling of `path`, fsyncs it, renames it
/// over `path` and fsyncs the directory: readers see the old or the new
/// content, never a mix, whenever the process dies.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_path(path);
    write_synced(&tmp, bytes)?;
    rename_synced(&tmp, path)
}

/// Writes `bytes` to `path` (truncating) and fsyncs the file.
pub(crate) fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).map_err(|e| DataError::io("create", path, e))?;
    f.write_all(bytes)
        .map_err(|e| DataError::io("write", path, e))?;
    f.sync_all().map_err(|e| DataError::io("fsync", path, e))
}

/// Renames `from` to `to` and fsyncs the directory holding `to` (and the one
/// holding `from`, if different).
pub(crate) fn rename_synced(from: &Path, to: &Path) -> Result<()> {
    fs::rename(from, to).map_err(|e| DataError::io("rename into place", to, e))?;
    let to_parent = parent(to);
    sync_dir(to_parent)?;
    let from_parent = parent(from);
    if from_parent != to_parent {
        sync_dir(from_parent)?;
    }
    Ok(())
}

fn parent(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Fsyncs a directory so that entries created or renamed in it are durable.
pub(crate) fn sync_dir(dir: &Path) -> Result<()> {
    let f = File::open(dir).map_err(|e| DataError::io("open directory", dir, e))?;
    f.sync_all()
        .map_err(|e| DataError::io("fsync directory", dir, e))
}

/// Fsyncs a file that was written earlier.
pub(crate) fn sync_file(path: &Path) -> Result<()> {
    let f = File::open(path).map_err(|e| DataError::io("open", path, e))?;
    f.sync_all().map_err(|e| DataError::io("fsync", path, e))
}

/// Creates a directory and its parents.
pub(crate) fn create_dir_all(dir: &Path) -> Result<()> {
    fs::create_dir_all(dir).map_err(|e| DataError::io("create directory", dir, e))
}

/// Removes a directory tree if it exists.
pub(crate) fn remove_dir_all_if_exists(dir: &Path) -> Result<()> {
    match fs::remove_dir_all(dir) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(DataError::io("remove", dir, e)),
    }
}

/// Removes a file if it exists.
pub(crate) fn remove_file_if_exists(path: &Path) -> Result<()> {
    match fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(DataError::io("remove", path, e)),
    }
}

/// Prepares `dir` for a new dataset: it may be missing or empty, anything
/// else is refused. The directory exists afterwards, and its creation is
/// durable.
pub(crate) fn create_empty_dir(dir: &Path) -> Result<()> {
    match fs::read_dir(dir) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(DataError::NotEmpty {
                    path: dir.to_owned(),
                });
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            create_dir_all(dir)?;
            if let Some(p) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
                sync_dir(p)?;
            }
        }
        Err(e) => return Err(DataError::io("list", dir, e)),
    }
    Ok(())
}

/// Lists the names of the entries of `dir`.
pub(crate) fn list_names(dir: &Path) -> Result<Vec<String>> {
    let entries = fs::read_dir(dir).map_err(|e| DataError::io("list", dir, e))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io("list", dir, e))?;
        match entry.file_name().into_string() {
            Ok(name) => names.push(name),
            Err(raw) => {
                return Err(DataError::invalid(
                    dir,
                    format!("entry {raw:?} is not valid UTF-8"),
                ));
            }
        }
    }
    Ok(names)
}

fn png_bytes(
    width: u32,
    height: u32,
    data: &[u8],
    colour: ExtendedColorType,
    path: &Path,
) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(data.len() / 2 + 1024);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(data, width, height, colour)
        .map_err(|error| DataError::Image {
            path: path.to_owned(),
            error,
        })?;
    Ok(out)
}

/// Encodes an RGB image as PNG into `path` (not synced; not atomic).
pub(crate) fn write_png_rgb(path: &Path, img: &RgbImage) -> Result<()> {
    let bytes = png_bytes(
        img.width(),
        img.height(),
        img.as_raw(),
        ExtendedColorType::Rgb8,
        path,
    )?;
    fs::write(path, bytes).map_err(|e| DataError::io("write", path, e))
}

/// Encodes an RGB image as PNG and puts it at `path` atomically and durably.
pub(crate) fn write_png_rgb_atomic(path: &Path, img: &RgbImage) -> Result<()> {
    let bytes = png_bytes(
        img.width(),
        img.height(),
        img.as_raw(),
        ExtendedColorType::Rgb8,
        path,
    )?;
    write_atomic(path, &bytes)
}

/// Encodes an RGBA image as PNG and puts it at `path` atomically and durably.
pub(crate) fn write_png_rgba_atomic(path: &Path, img: &RgbaImage) -> Result<()> {
    let bytes = png_bytes(
        img.width(),
        img.height(),
        img.as_raw(),
        ExtendedColorType::Rgba8,
        path,
    )?;
    write_atomic(path, &bytes)
}

fn decode(path: &Path) -> Result<image::DynamicImage> {
    let reader = image::ImageReader::open(path)
        .map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => DataError::MissingFrame {
                path: path.to_owned(),
            },
            _ => DataError::io("open", path, e),
        })?
        .with_guessed_format()
        .map_err(|e| DataError::io("read", path, e))?;
    reader.decode().map_err(|error| DataError::Image {
        path: path.to_owned(),
        error,
    })
}

/// Decodes any supported image file as 8-bit RGB.
pub(crate) fn read_rgb(path: &Path) -> Result<RgbImage> {
    Ok(decode(path)?.to_rgb8())
}

/// Decodes an image as 8-bit RGB and checks its size.
pub(crate) fn read_rgb_sized(path: &Path, expected: (u32, u32)) -> Result<RgbImage> {
    let img = read_rgb(path)?;
    check_size(path, expected, img.dimensions())?;
    Ok(img)
}

/// Decodes any supported image file as 8-bit RGBA.
pub(crate) fn read_rgba(path: &Path) -> Result<RgbaImage> {
    Ok(decode(path)?.to_rgba8())
}

/// Reads only the header of an image file for its size.
pub(crate) fn image_size(path: &Path) -> Result<(u32, u32)> {
    image::image_dimensions(path).map_err(|error| match error {
        image::ImageError::IoError(e) if e.kind() == std::io::ErrorKind::NotFound => {
            DataError::MissingFrame {
                path: path.to_owned(),
            }
        }
        error => DataError::Image {
            path: path.to_owned(),
            error,
        },
    })
}

/// Errors unless `found == expected`.
pub(crate) fn check_size(path: &Path, expected: (u32, u32), found: (u32, u32)) -> Result<()> {
    if found == expected {
        Ok(())
    } else {
        Err(DataError::ImageSize {
            path: path.to_owned(),
            expected,
            found,
        })
    }
}
