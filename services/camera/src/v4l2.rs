//! A Video4Linux2 camera (cargo feature `v4l2`): captured on a blocking
//! thread, converted to RGB, preprocessed by the core.

use anyhow::Context as _;
use asor_runtime::wall_ns;
use image::RgbImage;
use std::path::Path;

fn open(
    device: &Path,
    res: (u32, u32),
    fps: f64,
) -> anyhow::Result<(rscam::Camera, &'static [u8])> {
    let path = device.to_str().context("the device path is not UTF-8")?;
    let mut cam = rscam::new(path).with_context(|| format!("opening {path}"))?;
    let interval = (1000, (fps * 1000.0).round().max(1.0) as u32);
    let mut last = None;
    for format in [b"YUYV" as &'static [u8], b"MJPG", b"RGB3"] {
        match cam.start(&rscam::Config {
            interval,
            resolution: res,
            format,
            ..Default::default()
        }) {
            Ok(()) => return Ok((cam, format)),
            Err(e) => last = Some(e),
        }
    }
    Err(anyhow::anyhow!(
        "{path} offers none of YUYV, MJPG, RGB3 at {}x{}: {}",
        res.0,
        res.1,
        last.map_or_else(String::new, |e| e.to_string())
    ))
}

fn to_rgb(frame: &rscam::Frame, format: &[u8]) -> Option<RgbImage> {
    let (w, h) = frame.resolution;
    match format {
        b"YUYV" => crate::yuyv_to_rgb(frame, w, h),
        b"RGB3" => RgbImage::from_raw(w, h, frame.to_vec()),
        _ => image::load_from_memory_with_format(frame, image::ImageFormat::Jpeg)
            .ok()
            .map(|i| i.to_rgb8()),
    }
}

/// Starts the capture thread; its frames (and their capture times) come
/// over the receiver until it is dropped.
pub(crate) async fn start(
    device: &Path,
    res: (u32, u32),
    fps: f64,
) -> anyhow::Result<tokio::sync::mpsc::Receiver<(RgbImage, u64)>> {
    // The camera lives on its own thread (capture blocks; the handle may
    // not be Send); frames come over a small queue, and a full queue drops
    // the frame (latest wins). The thread ends with the receiver.
    let (tx, rx) = tokio::sync::mpsc::channel::<(RgbImage, u64)>(2);
    let (opened_tx, opened) = tokio::sync::oneshot::channel::<anyhow::Result<&'static [u8]>>();
    let dev = device.to_owned();
    std::thread::spawn(move || {
        let (cam, format) = match open(&dev, res, fps) {
            Ok(c) => c,
            Err(e) => {
                opened_tx.send(Err(e)).ok();
                return;
            }
        };
        opened_tx.send(Ok(format)).ok();
        while !tx.is_closed() {
            match cam.capture() {
                Ok(f) => {
                    let t = wall_ns();
                    match to_rgb(&f, format) {
                        Some(img) => {
                            if let Err(tokio::sync::mpsc::error::TrySendError::Closed(_)) =
                                tx.try_send((img, t))
                            {
                                break;
                            }
                        }
                        None => tracing::warn!("a camera frame did not convert"),
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "capture failed");
                    std::thread::sleep(std::time::Duration::from_millis(100));
                }
            }
        }
    });
    let format = opened.await.context("the capture thread ended")??;
    tracing::info!(device = %device.display(), format = %String::from_utf8_lossy(format), "camera started");
    Ok(rx)
}
