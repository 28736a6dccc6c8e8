//! Video decoding and encoding through FFmpeg's libraries (libavformat/libavcodec/libswscale).
//!
//! Decoding is frame-accurate by timestamp: seek to the key frame at or before the first wanted time, decode
//! forward, and keep the decoded frame nearest each wanted timestamp (within a tolerance, else an error).
//! h264 and AV1 (libdav1d, else libaom) decode; h264 (libx264) and AV1 (libsvtav1, else libaom) encode.

use std::path::{Path, PathBuf};
use std::sync::Once;

use ff::format::Pixel;
use ff::software::scaling::{Context as Scaler, Flags};
use ff::util::frame::video::Video as Frame;
use ff::{codec, Rational};
use ffmpeg_next as ff;

use crate::error::{file_err, Result};
use crate::image::Image;

static INIT: Once = Once::new();

/// Initialise FFmpeg once and silence its own logging (errors reach the caller as `DataError`s).
pub fn init() {
    INIT.call_once(|| {
        let _ = ff::init();
        ff::util::log::set_level(ff::util::log::Level::Fatal);
    });
}

/// Video codecs the writer can produce.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VideoCodec {
    H264,
    Av1,
}

impl VideoCodec {
    /// The name LeRobot records in `info["video.codec"]`.
    pub fn lerobot_name(self) -> &'static str {
        match self {
            VideoCodec::H264 => "h264",
            VideoCodec::Av1 => "av1",
        }
    }
}

fn copy_rgb(frame: &Frame) -> Image {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let stride = frame.stride(0);
    let src = frame.data(0);
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        data.extend_from_slice(&src[y * stride..y * stride + w * 3]);
    }
    Image { height: h, width: w, data }
}

/// Decoded-stream facts, for `dataset info`.
#[derive(Clone, Debug)]
pub struct VideoProbe {
    pub codec: String,
    pub width: u32,
    pub height: u32,
    pub pix_fmt: String,
    pub duration_s: f64,
}

/// Read the codec, size and duration of the first video stream.
pub fn probe(path: &Path) -> Result<VideoProbe> {
    init();
    if !path.exists() {
        return Err(file_err(path, "video file missing"));
    }
    let ictx = ff::format::input(&path).map_err(|e| file_err(path, format!("cannot open video: {e}")))?;
    let st = ictx.streams().best(ff::media::Type::Video).ok_or_else(|| file_err(path, "no video stream"))?;
    let ctx = codec::context::Context::from_parameters(st.parameters())
        .map_err(|e| file_err(path, format!("bad codec parameters: {e}")))?;
    let codec = ctx.id().name().to_string();
    let dec = ctx.decoder().video().map_err(|e| file_err(path, format!("cannot open decoder: {e}")))?;
    let duration_s = ictx.duration() as f64 / ff::ffi::AV_TIME_BASE as f64;
    Ok(VideoProbe {
        codec,
        width: dec.width(),
        height: dec.height(),
        pix_fmt: format!("{:?}", dec.format()).to_lowercase(),
        duration_s,
    })
}

fn open_decoder(path: &Path, st: &ff::format::stream::Stream) -> Result<ff::decoder::Video> {
    let ctx = codec::context::Context::from_parameters(st.parameters())
        .map_err(|e| file_err(path, format!("bad codec parameters: {e}")))?;
    let id = ctx.id();
    if id == codec::Id::AV1 {
        for name in ["libdav1d", "libaom-av1"] {
            if let Some(c) = ff::decoder::find_by_name(name) {
                let ctx = codec::context::Context::from_parameters(st.parameters())
                    .map_err(|e| file_err(path, format!("bad codec parameters: {e}")))?;
                if let Ok(opened) = ctx.decoder().open_as(c) {
                    if let Ok(v) = opened.video() {
                        return Ok(v);
                    }
                }
            }
        }
    }
    ctx.decoder().video().map_err(|e| file_err(path, format!("cannot open {} decoder: {e}", id.name())))
}

/// Decode the frames nearest each of `wanted` (seconds, ascending) within `tol` seconds.
/// Returns one RGB image per wanted timestamp.
pub fn decode_at(path: &Path, wanted: &[f64], tol: f64) -> Result<Vec<Image>> {
    init();
    if wanted.is_empty() {
        return Ok(Vec::new());
    }
    if !path.exists() {
        return Err(file_err(path, "video file missing"));
    }
    let key = file_key(path);
    let mut open = match OPEN.with(|o| {
        let mut o = o.borrow_mut();
        o.iter().position(|(k, _)| *k == key).map(|i| o.remove(i).1)
    }) {
        Some(mut v) => {
            // Reused: back to the start of the wanted range, with the decoder's state dropped.
            v.fresh = false;
            v
        }
        None => OpenVideo::open(path)?,
    };
    let images = decode_with(&mut open, path, wanted, tol)?;
    OPEN.with(|o| {
        let mut o = o.borrow_mut();
        o.insert(0, (key, open));
        o.truncate(OPEN_PER_THREAD);
    });
    Ok(images)
}

/// Opened files kept per thread: opening an mp4 parses its whole sample table (for a 35k-frame file that costs
/// more than decoding a sample's frames), so each decoding thread keeps its last few files open, as LeRobot's
/// decoder cache does.
const OPEN_PER_THREAD: usize = 4;

thread_local! {
    static OPEN: std::cell::RefCell<Vec<(FileKey, OpenVideo)>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// (path, size, modification time): a file rewritten in place is opened afresh.
type FileKey = (PathBuf, u64, Option<std::time::SystemTime>);

fn file_key(path: &Path) -> FileKey {
    let m = std::fs::metadata(path).ok();
    (path.to_path_buf(), m.as_ref().map_or(0, |m| m.len()), m.and_then(|m| m.modified().ok()))
}

struct OpenVideo {
    ictx: ff::format::context::Input,
    idx: usize,
    tb: f64,
    decoder: ff::decoder::Video,
    /// True right after opening (read position at the start); a reused file is always seeked first.
    fresh: bool,
}

impl OpenVideo {
    fn open(path: &Path) -> Result<Self> {
        let ictx = ff::format::input(&path).map_err(|e| file_err(path, format!("cannot open video: {e}")))?;
        let (idx, tb, decoder) = {
            let st = ictx.streams().best(ff::media::Type::Video).ok_or_else(|| file_err(path, "no video stream"))?;
            (st.index(), st.time_base(), open_decoder(path, &st)?)
        };
        Ok(Self { ictx, idx, tb: f64::from(tb), decoder, fresh: true })
    }
}

fn decode_with(v: &mut OpenVideo, path: &Path, wanted: &[f64], tol: f64) -> Result<Vec<Image>> {
    let (idx, tb) = (v.idx, v.tb);
    let (ictx, decoder) = (&mut v.ictx, &mut v.decoder);
    let first = wanted[0];
    let last = *wanted.last().unwrap_or(&first);
    if first - tol > 0.0 || !v.fresh {
        let ts = ((first - tol).max(0.0) * ff::ffi::AV_TIME_BASE as f64) as i64;
        ictx.seek(ts, ..ts).map_err(|e| file_err(path, format!("cannot seek to {first:.4}s: {e}")))?;
        decoder.flush();
    }
    let mut out: Vec<Option<(f64, Image)>> = vec![None; wanted.len()];
    let mut scaler: Option<Scaler> = None;
    let mut decoded = Frame::empty();
    let mut rgb = Frame::empty();
    let mut span = (f64::INFINITY, f64::NEG_INFINITY);
    let mut done = false;
    let mut handle = |decoded: &Frame, done: &mut bool| -> Result<()> {
        let Some(pts) = decoded.timestamp().or(decoded.pts()) else { return Ok(()) };
        let t = pts as f64 * tb;
        span = (span.0.min(t), span.1.max(t));
        if t > last + tol {
            *done = true;
            return Ok(());
        }
        if t < first - tol {
            return Ok(());
        }
        let mut img: Option<Image> = None;
        for (j, w) in wanted.iter().enumerate() {
            let d = (w - t).abs();
            if d <= tol && out[j].as_ref().is_none_or(|(bd, _)| d < *bd) {
                if img.is_none() {
                    if scaler.is_none() {
                        scaler = Some(
                            Scaler::get(
                                decoded.format(),
                                decoded.width(),
                                decoded.height(),
                                Pixel::RGB24,
                                decoded.width(),
                                decoded.height(),
                                Flags::BILINEAR,
                            )
                            .map_err(|e| file_err(path, format!("cannot convert pixels: {e}")))?,
                        );
                    }
                    let sc = scaler.as_mut().expect("scaler set above");
                    sc.run(decoded, &mut rgb).map_err(|e| file_err(path, format!("cannot convert pixels: {e}")))?;
                    img = Some(copy_rgb(&rgb));
                }
                out[j] = Some((d, img.clone().expect("image set above")));
            }
        }
        Ok(())
    };
    let mut packet = ff::Packet::empty();
    let mut read_errors = 0;
    while !done {
        match packet.read(ictx) {
            Ok(()) => {}
            Err(ff::Error::Eof) => break,
            Err(e) => {
                read_errors += 1;
                if read_errors > 16 {
                    return Err(file_err(path, format!("corrupt video: {e}")));
                }
                continue;
            }
        }
        if packet.stream() != idx {
            continue;
        }
        decoder.send_packet(&packet).map_err(|e| file_err(path, format!("corrupt video packet: {e}")))?;
        while !done && decoder.receive_frame(&mut decoded).is_ok() {
            handle(&decoded, &mut done)?;
        }
    }
    if !done {
        let _ = decoder.send_eof();
        while !done && decoder.receive_frame(&mut decoded).is_ok() {
            handle(&decoded, &mut done)?;
        }
    }
    let mut images = Vec::with_capacity(wanted.len());
    for (j, o) in out.into_iter().enumerate() {
        match o {
            Some((_, img)) => images.push(img),
            None => {
                return Err(file_err(
                    path,
                    format!(
                        "no frame within {:.4}s of timestamp {:.4}s (decoded frames span {:.4}..{:.4}s)",
                        tol, wanted[j], span.0, span.1
                    ),
                ))
            }
        }
    }
    Ok(images)
}

/// Quality settings for the encoder.
#[derive(Clone, Debug)]
pub struct EncodeOptions {
    pub codec: VideoCodec,
    /// Constant rate factor (lower = better); LeRobot uses 30.
    pub crf: u32,
    /// Key-frame interval; LeRobot uses 2 (cheap seeking).
    pub gop: u32,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        Self { codec: VideoCodec::H264, crf: 23, gop: 2 }
    }
}

/// A streaming mp4 encoder: push RGB frames, then `finish`.
pub struct VideoEncoder {
    path: PathBuf,
    octx: ff::format::context::Output,
    encoder: ff::codec::encoder::video::Encoder,
    scaler: Scaler,
    enc_tb: Rational,
    ost_tb: Rational,
    width: u32,
    height: u32,
    frames: i64,
    bytes: u64,
    yuv: Frame,
    src: Frame,
}

impl VideoEncoder {
    pub fn create(path: &Path, width: u32, height: u32, fps: u32, opts: &EncodeOptions) -> Result<Self> {
        init();
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| file_err(dir, format!("cannot create directory: {e}")))?;
        }
        let mut octx = ff::format::output(&path).map_err(|e| file_err(path, format!("cannot create video: {e}")))?;
        let names: &[&str] = match opts.codec {
            VideoCodec::H264 => &["libx264"],
            VideoCodec::Av1 => &["libsvtav1", "libaom-av1"],
        };
        let global_header = octx.format().flags().contains(ff::format::Flags::GLOBAL_HEADER);
        let enc_tb = Rational(1, fps as i32);
        let mut opened = None;
        let mut why = Vec::new();
        for name in names {
            let Some(enc_codec) = ff::encoder::find_by_name(name) else {
                why.push(format!("{name}: not in this FFmpeg"));
                continue;
            };
            let mut enc = codec::context::Context::new_with_codec(enc_codec)
                .encoder()
                .video()
                .map_err(|e| file_err(path, format!("cannot create encoder: {e}")))?;
            enc.set_width(width);
            enc.set_height(height);
            enc.set_format(Pixel::YUV420P);
            enc.set_time_base(enc_tb);
            enc.set_frame_rate(Some(Rational(fps as i32, 1)));
            enc.set_gop(opts.gop);
            if global_header {
                enc.set_flags(codec::Flags::GLOBAL_HEADER);
            }
            let mut dict = ff::Dictionary::new();
            dict.set("crf", &opts.crf.to_string());
            match *name {
                // No B-frames: with g=2, x264's B-frames sit between two key frames in decode order, and
                // LeRobot's torchcodec reader (approximate seek mode, frame index = round(t * fps)) then lands
                // on the next key frame and returns the frame after the one asked for (caught by
                // tools/lerobot/check_compat.py: "query timestamps violate the tolerance").
                "libx264" => {
                    dict.set("preset", "veryfast");
                    dict.set("bf", "0");
                }
                "libsvtav1" => dict.set("preset", "10"),
                _ => dict.set("cpu-used", "8"),
            }
            match enc.open_with(dict) {
                Ok(e) => {
                    opened = Some((enc_codec, e));
                    break;
                }
                Err(e) => why.push(format!("{name}: {e}")),
            }
        }
        let (enc_codec, encoder) =
            opened.ok_or_else(|| file_err(path, format!("cannot open an encoder ({})", why.join("; "))))?;
        let mut ost = octx.add_stream(enc_codec).map_err(|e| file_err(path, format!("cannot add stream: {e}")))?;
        ost.set_parameters(&encoder);
        ost.set_time_base(enc_tb);
        octx.write_header().map_err(|e| file_err(path, format!("cannot write header: {e}")))?;
        let ost_tb = octx.stream(0).map(|s| s.time_base()).unwrap_or(enc_tb);
        let scaler = Scaler::get(Pixel::RGB24, width, height, Pixel::YUV420P, width, height, Flags::BILINEAR)
            .map_err(|e| file_err(path, format!("cannot create pixel converter: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            octx,
            encoder,
            scaler,
            enc_tb,
            ost_tb,
            width,
            height,
            frames: 0,
            bytes: 0,
            yuv: Frame::empty(),
            src: Frame::new(Pixel::RGB24, width, height),
        })
    }

    /// Frames pushed so far (the next frame's index in this file).
    pub fn frames(&self) -> i64 {
        self.frames
    }

    /// Encoded bytes so far (packet payloads; the file on disk lags behind by FFmpeg's I/O buffer).
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn push(&mut self, img: &Image) -> Result<()> {
        if img.width != self.width as usize || img.height != self.height as usize {
            return Err(file_err(
                &self.path,
                format!("frame is {}x{}, video is {}x{}", img.height, img.width, self.height, self.width),
            ));
        }
        let stride = self.src.stride(0);
        let w3 = self.width as usize * 3;
        let dst = self.src.data_mut(0);
        for y in 0..img.height {
            dst[y * stride..y * stride + w3].copy_from_slice(&img.data[y * w3..(y + 1) * w3]);
        }
        self.scaler
            .run(&self.src, &mut self.yuv)
            .map_err(|e| file_err(&self.path, format!("cannot convert pixels: {e}")))?;
        self.yuv.set_pts(Some(self.frames));
        self.frames += 1;
        self.encoder.send_frame(&self.yuv).map_err(|e| file_err(&self.path, format!("encode failed: {e}")))?;
        self.drain()
    }

    fn drain(&mut self) -> Result<()> {
        let mut pkt = ff::Packet::empty();
        while self.encoder.receive_packet(&mut pkt).is_ok() {
            pkt.set_stream(0);
            pkt.set_duration(1);
            self.bytes += pkt.size() as u64;
            pkt.rescale_ts(self.enc_tb, self.ost_tb);
            pkt.write_interleaved(&mut self.octx).map_err(|e| file_err(&self.path, format!("write failed: {e}")))?;
        }
        Ok(())
    }

    pub fn finish(mut self) -> Result<()> {
        self.encoder.send_eof().map_err(|e| file_err(&self.path, format!("encode failed: {e}")))?;
        self.drain()?;
        self.octx.write_trailer().map_err(|e| file_err(&self.path, format!("cannot finish video: {e}")))?;
        Ok(())
    }
}
