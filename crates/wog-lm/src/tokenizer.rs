//! Tokenizers: a deterministic byte-level one for CPU-tiny presets.

/// Bytes 0..=255 are their own ids; then `<bos>` = 256, `<eos>` = 257, `<pad>` = 258.
#[derive(Debug, Clone, Copy, Default)]
pub struct ByteTokenizer;

impl ByteTokenizer {
    pub const BOS: i64 = 256;
    pub const EOS: i64 = 257;
    pub const PAD: i64 = 258;
    pub const VOCAB_SIZE: i64 = 259;

    /// UTF-8 bytes of `text`, preceded by `<bos>`.
    pub fn encode(&self, text: &str) -> Vec<i64> {
        std::iter::once(Self::BOS).chain(text.bytes().map(|b| b as i64)).collect()
    }

    /// Bytes back to text (lossy UTF-8); special ids are dropped.
    pub fn decode(&self, ids: &[i64]) -> String {
        let bytes: Vec<u8> = ids.iter().filter(|&&i| (0..256).contains(&i)).map(|&i| i as u8).collect();
        String::from_utf8_lossy(&bytes).into_owned()
    }
}
