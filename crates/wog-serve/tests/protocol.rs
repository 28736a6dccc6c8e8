//! The request decoder and reply encoder: round trips, every documented error, and a property test that no
//! input (random, truncated or mutated) makes the decoder panic.

mod common;

use proptest::prelude::*;
use wog_serve::msgpack::Writer;
use wog_serve::ndarray::write_array;
use wog_serve::{
    decode_observation, decode_reply, encode_observation, encode_reply, ActionChunk, ReplyTiming, ServeConfig,
};

fn cfg() -> ServeConfig {
    ServeConfig::default()
}

/// A request map with str keys; `image` writes the value of `observation/image`.
fn request(image: impl FnOnce(&mut Writer), prompt: bool) -> Vec<u8> {
    let mut w = Writer::new();
    w.map_len(1 + prompt as usize);
    w.str("observation/image");
    image(&mut w);
    if prompt {
        w.str("prompt");
        w.str("go");
    }
    w.into_bytes()
}

#[test]
fn observation_round_trip() {
    for wrist in [false, true] {
        let o = common::obs(3, 16, wrist);
        let back = decode_observation(&encode_observation(&o), &cfg()).unwrap();
        assert_eq!(back, o);
    }
}

#[test]
fn reply_round_trip_and_layout() {
    let c = ActionChunk::new(16, 7, (0..112).map(|i| i as f32 * 0.5).collect()).unwrap();
    let t = ReplyTiming { infer_ms: 1.25, prev_total_ms: Some(3.5), policy_infer_ms: Some(1.0) };
    let bytes = encode_reply(&c, &t);
    let r = decode_reply(&bytes).unwrap();
    assert_eq!(r.actions, c);
    assert_eq!(r.timing, t);
    // Exactly msgpack-python's `Packer(default=pack_array)` for {"actions": arr, ...}: fixmap 3, fixstr "actions",
    // fixmap 4 with bin8 keys.
    assert_eq!(&bytes[..10], b"\x83\xa7actions\x84");
    assert_eq!(&bytes[10..23], b"\xc4\x0b__ndarray__");
}

#[test]
fn errors_name_key_and_expectation() {
    let c = cfg();
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (vec![0x92, 0x01, 0x02], "expected a msgpack map"),
        (vec![0xde, 0x00], "truncated"),
        (request(|w| write_array(w, "|u1", &[4, 4, 3], &[0; 48]), false), "missing key 'prompt'"),
        (
            {
                let mut w = Writer::new();
                w.map_len(1);
                w.str("prompt");
                w.str("x");
                w.into_bytes()
            },
            "missing key 'observation/image'",
        ),
        (request(|w| write_array(w, "<f4", &[4, 4, 3], &[0; 192]), true), "expected dtype |u1"),
        (request(|w| write_array(w, "|u1", &[4, 4], &[0; 16]), true), "expected shape [H, W, 3]"),
        (request(|w| write_array(w, "|u1", &[3, 4, 5], &[0; 60]), true), "CHW"),
        (request(|w| write_array(w, "|u1", &[4, 4, 3], &[0; 47]), true), "needs 48 data bytes, got 47"),
        (request(|w| write_array(w, "|O", &[1], &[0; 8]), true), "object dtype '|O'"),
        (request(|w| w.str("not an array"), true), "expected an ndarray"),
        (
            request(
                |w| {
                    // The array map with str keys instead of openpi's binary keys.
                    w.map_len(4);
                    for (k, v) in [("__ndarray__", None), ("data", Some(())), ("dtype", None), ("shape", None)] {
                        w.str(k);
                        match (k, v) {
                            ("__ndarray__", _) => w.bool(true),
                            ("data", _) => w.bin(&[0; 12]),
                            ("dtype", _) => w.str("|u1"),
                            _ => {
                                w.array_len(3);
                                [2, 2, 3].iter().for_each(|&d| w.uint(d));
                            }
                        }
                    }
                },
                true,
            ),
            "str keys",
        ),
    ];
    for (frame, want) in cases {
        let e = decode_observation(&frame, &c).unwrap_err().to_string();
        assert!(e.contains(want), "error {e:?} should contain {want:?}");
        assert!(!e.contains('\n'));
    }
}

#[test]
fn image_size_is_checked_or_resized() {
    let o = common::obs(1, 8, true);
    let frame = encode_observation(&o);
    let strict = ServeConfig { expected_image: Some((4, 4)), ..cfg() };
    let e = decode_observation(&frame, &strict).unwrap_err().to_string();
    assert!(e.contains("expected image size 4x4 (HxW), got 8x8"), "{e}");
    let resize = ServeConfig { resize_images: true, ..strict };
    let back = decode_observation(&frame, &resize).unwrap();
    assert_eq!((back.image.height, back.image.width), (4, 4));
    assert_eq!(back.wrist_image.unwrap().data.len(), 4 * 4 * 3);
}

#[test]
fn resize_with_pad_keeps_aspect_ratio_like_openpi() {
    // A 2x4 white image into 4x4: resized to 2x4 (ratio 1), padded with one zero row above and below.
    let img = wog_serve::ImageU8::new(2, 4, vec![255; 24]).unwrap();
    let out = img.resize_with_pad(4, 4);
    let rows: Vec<u8> = (0..4).map(|y| out.data[y * 12]).collect();
    assert_eq!(rows, vec![0, 255, 255, 0]);
}

#[test]
fn state_dtypes_convert_and_state_dim_is_checked() {
    let mut w = Writer::new();
    w.map_len(3);
    w.str("observation/image");
    write_array(&mut w, "|u1", &[1, 1, 3], &[1, 2, 3]);
    w.str("observation/state");
    let f64s: Vec<u8> = [1.5f64, -2.0].iter().flat_map(|x| x.to_le_bytes()).collect();
    write_array(&mut w, "<f8", &[2], &f64s);
    w.str("prompt");
    w.str("p");
    let frame = w.into_bytes();
    assert_eq!(decode_observation(&frame, &cfg()).unwrap().state, Some(vec![1.5, -2.0]));
    let e = decode_observation(&frame, &ServeConfig { expected_state_dim: Some(8), ..cfg() }).unwrap_err();
    assert!(e.to_string().contains("expected shape [8], got [2]"), "{e}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, .. ProptestConfig::default() })]

    #[test]
    fn decoder_never_panics_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode_observation(&bytes, &cfg());
        let _ = decode_reply(&bytes);
    }

    #[test]
    fn decoder_never_panics_on_mutated_or_truncated_frames(
        seed in 0u64..1000, cut in 0usize..2000, flips in proptest::collection::vec((0usize..2000, any::<u8>()), 0..8)
    ) {
        let mut frame = encode_observation(&common::obs(seed, 6, seed % 2 == 0));
        for (i, b) in flips {
            let n = frame.len();
            frame[i % n] = b;
        }
        frame.truncate(cut.min(frame.len()));
        let c = ServeConfig { expected_image: Some((6, 6)), resize_images: seed % 3 == 0, ..cfg() };
        if let Err(e) = decode_observation(&frame, &c) {
            prop_assert!(!e.to_string().contains('\n'));
        }
    }
}
