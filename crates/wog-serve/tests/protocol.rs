//! The request decoder and reply encoder: round trips, every documented error, and property tests that no input
//! (random bytes, truncated or mutated frames, adversarial array maps: str keys, object/unicode/void dtypes, huge or
//! negative shapes) makes the decoder panic and that every refusal is one line. The 100 MB frame is refused by the
//! server before decoding (`tests/server.rs`).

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

#[test]
fn noise_seed_is_optional_and_read_as_int_or_numpy_scalar() {
    let o = wog_serve::Observation { noise_seed: Some(u64::MAX - 5), ..common::obs(3, 4, false) };
    assert_eq!(decode_observation(&encode_observation(&o), &cfg()).unwrap(), o);
    assert_eq!(decode_observation(&encode_observation(&common::obs(3, 4, false)), &cfg()).unwrap().noise_seed, None);
    let with_seed = |seed: &dyn Fn(&mut Writer)| {
        let mut w = Writer::new();
        w.map_len(3);
        w.str("observation/image");
        write_array(&mut w, "|u1", &[1, 1, 3], &[1, 2, 3]);
        w.str("prompt");
        w.str("p");
        w.str("noise_seed");
        seed(&mut w);
        decode_observation(&w.into_bytes(), &cfg()).map(|o| o.noise_seed)
    };
    // np.int64(42) under openpi's msgpack_numpy: {b"__npgeneric__": True, b"data": 42, b"dtype": "<i8"}.
    let np = with_seed(&|w| {
        w.map_len(3);
        w.bin(b"__npgeneric__");
        w.bool(true);
        w.bin(b"data");
        w.int(42);
        w.bin(b"dtype");
        w.str("<i8");
    });
    assert_eq!(np, Ok(Some(42)));
    assert_eq!(with_seed(&|w| w.nil()), Ok(None));
    for (bad, want) in [(&(|w: &mut Writer| w.int(-1)) as &dyn Fn(&mut Writer), "got -1"), (&|w| w.str("7"), "got str")]
    {
        let e = with_seed(bad).unwrap_err().to_string();
        assert!(e.contains("'noise_seed': expected a non-negative integer") && e.contains(want), "{e}");
    }
}

/// One adversarial `observation/image` value: an array map whose keys are randomly str or bin, entries randomly
/// missing or duplicated, with arbitrary dtype strings (object, unicode, void, big-endian, garbage) and shapes.
fn adversarial_array(
    w: &mut Writer,
    keys_bin: [bool; 4],
    present: [bool; 4],
    dtype: &str,
    shape: &[u64],
    negative_dim: bool,
    data_len: usize,
) {
    let n = present.iter().filter(|&&p| p).count();
    w.map_len(n);
    let key = |w: &mut Writer, bin: bool, k: &str| if bin { w.bin(k.as_bytes()) } else { w.str(k) };
    if present[0] {
        key(w, keys_bin[0], "__ndarray__");
        w.bool(true);
    }
    if present[1] {
        key(w, keys_bin[1], "data");
        w.bin(&vec![9u8; data_len]);
    }
    if present[2] {
        key(w, keys_bin[2], "dtype");
        w.str(dtype);
    }
    if present[3] {
        key(w, keys_bin[3], "shape");
        w.array_len(shape.len() + negative_dim as usize);
        shape.iter().for_each(|&d| w.uint(d));
        if negative_dim {
            w.int(-2);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, failure_persistence: None, .. ProptestConfig::default() })]

    #[test]
    fn decoder_never_panics_on_adversarial_array_maps(
        keys_bin in any::<[bool; 4]>(),
        present in any::<[bool; 4]>(),
        dtype in prop::sample::select(vec![
            "|u1", "|O", "O", "<U4", "|V8", "|S3", ">f4", "<f4", "<f8", "<i8", ">u2", "<c8", "|b1", "<M8[ns]", "", "zz",
        ]),
        shape in proptest::collection::vec(prop::sample::select(vec![0u64, 1, 2, 3, 4, 255, 1 << 31, u64::MAX]), 0..5),
        negative_dim in any::<bool>(),
        data_len in prop::sample::select(vec![0usize, 1, 3, 12, 48, 96, 300]),
        expected in prop::option::of((1usize..5, 1usize..5)),
        resize in any::<bool>(),
    ) {
        let frame = request(|w| adversarial_array(w, keys_bin, present, dtype, &shape, negative_dim, data_len), true);
        let c = ServeConfig { expected_image: expected, resize_images: resize, ..cfg() };
        match decode_observation(&frame, &c) {
            Ok(o) => {
                // Only a well-formed, binary-keyed uint8 HWC array can pass, and its pixels are all there.
                prop_assert!(keys_bin.iter().zip(&present).all(|(b, p)| *b || !*p));
                prop_assert_eq!(dtype, "|u1");
                prop_assert_eq!(o.image.data.len(), o.image.height * o.image.width * 3);
                if let Some((h, w)) = expected {
                    prop_assert_eq!((o.image.height, o.image.width), (h, w));
                }
            }
            Err(e) => {
                let line = e.to_string();
                prop_assert!(!line.contains('\n') && line.starts_with("bad request"), "{}", line);
                if dtype.contains('O') && keys_bin.iter().all(|&b| b) && present.iter().all(|&p| p) {
                    prop_assert!(line.contains("object dtype"), "{}", line);
                }
            }
        }
    }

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

#[test]
fn a_bare_object_dtype_is_refused_as_an_object_dtype() {
    // numpy accepts "O" as well as "|O"; both are refused by name (found by the property test above).
    for dtype in ["O", "|O"] {
        let frame = request(|w| adversarial_array(w, [true; 4], [true; 4], dtype, &[2, 2, 3], false, 12), true);
        let line = decode_observation(&frame, &cfg()).unwrap_err().to_string();
        assert!(line.starts_with("bad request") && line.contains("object dtype"), "{dtype}: {line}");
    }
}
