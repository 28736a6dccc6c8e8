//! Tokenizers: HF `tokenizer.json` (through the `tokenizers` crate), the BPE tokenizer embedded in GGUF
//! files (converted into a `tokenizers::Tokenizer`), and a deterministic byte-level one for CPU-tiny presets.

use crate::error::{LmError, Result};
use crate::gguf::{GgufFile, GgufValue};
use std::path::Path as FsPath;
use tokenizers::decoders::byte_level::ByteLevel as ByteLevelDecoder;
use tokenizers::models::bpe::BPE;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::AddedToken;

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

/// Hashed words, for CPU-size scratch LMs whose instructions are short sentences: text is lower-cased and
/// split into runs of letters or digits (punctuation dropped); each word is one id, `3 + FNV-1a(word) mod
/// (vocab_size − 3)`. Ids 0, 1, 2 are `<bos>`, `<eos>`, `<pad>`. "Reach a goal position." is 4 tokens instead of
/// the byte tokenizer's 22, so the LM's sequence (and its cost) is mostly the image tokens. Two words may
/// share an id (a hash collision): pick `vocab_size` well above the number of distinct words (the
/// Meta-World suite has ~40 in 1024 buckets).
#[derive(Debug, Clone, Copy)]
pub struct WordTokenizer {
    pub vocab_size: i64,
}

impl WordTokenizer {
    pub const BOS: i64 = 0;
    pub const EOS: i64 = 1;
    pub const PAD: i64 = 2;
    const SPECIALS: i64 = 3;

    /// `vocab_size` must leave room for at least one word bucket after the 3 specials.
    pub fn new(vocab_size: i64) -> Result<Self> {
        if vocab_size <= Self::SPECIALS {
            return Err(LmError::Tokenizer {
                file: "words".into(),
                msg: format!("vocab_size {vocab_size}: need more than {} (the specials)", Self::SPECIALS),
            });
        }
        Ok(Self { vocab_size })
    }

    /// The id of one (already lower-cased) word.
    pub fn word_id(&self, word: &str) -> i64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in word.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        Self::SPECIALS + (h % (self.vocab_size - Self::SPECIALS) as u64) as i64
    }

    /// Word ids of `text`, preceded by `<bos>`.
    pub fn encode(&self, text: &str) -> Vec<i64> {
        let lower = text.to_lowercase();
        std::iter::once(Self::BOS)
            .chain(lower.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(|w| self.word_id(w)))
            .collect()
    }
}

/// Any tokenizer a wog language model uses.
#[derive(Debug, Clone)]
pub enum Tokenizer {
    Byte(ByteTokenizer),
    /// An HF fast tokenizer (from `tokenizer.json` or converted from GGUF metadata).
    Hf {
        tok: Box<tokenizers::Tokenizer>,
        source: String,
        bos: Option<i64>,
        eos: Option<i64>,
    },
}

fn tok_err(file: &str, e: impl std::fmt::Display) -> LmError {
    LmError::Tokenizer { file: file.into(), msg: e.to_string().replace('\n', " ") }
}

impl Tokenizer {
    /// Loads an HF `tokenizer.json`. BOS/EOS come from a `tokenizer_config.json` beside it when present.
    pub fn from_hf_file(path: impl AsRef<FsPath>) -> Result<Self> {
        let path = path.as_ref();
        let source = path.display().to_string();
        let tok = tokenizers::Tokenizer::from_file(path).map_err(|e| tok_err(&source, e))?;
        let cfg: Option<serde_json::Value> = path
            .parent()
            .and_then(|d| std::fs::read_to_string(d.join("tokenizer_config.json")).ok())
            .and_then(|t| serde_json::from_str(&t).ok());
        let special = |key: &str| -> Option<i64> {
            let v = cfg.as_ref()?.get(key)?;
            let s = v.as_str().or_else(|| v.get("content").and_then(|c| c.as_str()))?;
            tok.token_to_id(s).map(|i| i as i64)
        };
        let (bos, eos) = (special("bos_token"), special("eos_token"));
        Ok(Tokenizer::Hf { tok: Box::new(tok), source, bos, eos })
    }

    /// Builds the tokenizer stored in a GGUF file's metadata (`tokenizer.ggml.model` = `gpt2`: byte-level BPE
    /// from `tokens` + `merges`; `token_type` 3 = special/control tokens; BOS prepended if `add_bos_token`).
    pub fn from_gguf(g: &GgufFile) -> Result<Self> {
        let source = g.path.display().to_string();
        let err = |msg: String| LmError::Tokenizer { file: source.clone(), msg };
        let model = g.meta("tokenizer.ggml.model").and_then(|v| v.as_str()).unwrap_or("<none>");
        if model != "gpt2" {
            return Err(err(format!(
                "tokenizer.ggml.model `{model}` is not supported: expected gpt2 (byte-level BPE)"
            )));
        }
        let strings = |key: &str| -> Result<Vec<String>> {
            let arr = g.meta(key).and_then(|v| v.as_array()).ok_or_else(|| err(format!("metadata `{key}` missing")))?;
            arr.iter()
                .map(|v| v.as_str().map(String::from).ok_or_else(|| err(format!("`{key}` holds a non-string"))))
                .collect()
        };
        let tokens = strings("tokenizer.ggml.tokens")?;
        let merges: Vec<(String, String)> = strings("tokenizer.ggml.merges")?
            .into_iter()
            .map(|m| {
                m.split_once(' ')
                    .map(|(a, b)| (a.to_string(), b.to_string()))
                    .ok_or_else(|| err(format!("bad merge `{m}`")))
            })
            .collect::<Result<_>>()?;
        let vocab: tokenizers::models::bpe::Vocab =
            tokens.iter().enumerate().map(|(i, t)| (t.clone(), i as u32)).collect();
        let bpe = BPE::builder().vocab_and_merges(vocab, merges).build().map_err(|e| err(e.to_string()))?;
        let mut tok = tokenizers::Tokenizer::new(bpe);
        tok.with_pre_tokenizer(Some(ByteLevel::new(false, false, true)));
        tok.with_decoder(Some(ByteLevelDecoder::default()));
        let types: Vec<i64> = match g.meta("tokenizer.ggml.token_type").and_then(|v| v.as_array()) {
            Some(a) => {
                a.iter().map(|v| if let GgufValue::I64(i) = v { *i } else { v.as_u64().unwrap_or(1) as i64 }).collect()
            }
            None => vec![],
        };
        let special: Vec<AddedToken> = types
            .iter()
            .enumerate()
            .filter(|(_, &t)| t == 3)
            .map(|(i, _)| AddedToken::from(tokens[i].clone(), true).normalized(false))
            .collect();
        tok.add_special_tokens(special).map_err(|e| err(e.to_string()))?;
        let user: Vec<AddedToken> = types
            .iter()
            .enumerate()
            .filter(|(_, &t)| t == 4)
            .map(|(i, _)| AddedToken::from(tokens[i].clone(), false).normalized(false))
            .collect();
        tok.add_tokens(user).map_err(|e| err(e.to_string()))?;
        let id = |key: &str| g.meta(key).and_then(|v| v.as_u64()).map(|v| v as i64);
        let (bos, eos) = (id("tokenizer.ggml.bos_token_id"), id("tokenizer.ggml.eos_token_id"));
        let add_bos = matches!(g.meta("tokenizer.ggml.add_bos_token"), Some(GgufValue::Bool(true)));
        if let (true, Some(b)) = (add_bos, bos) {
            let bos_tok =
                tokens.get(b as usize).ok_or_else(|| err(format!("bos_token_id {b} is out of the vocabulary")))?;
            let tp = TemplateProcessing::builder()
                .try_single(format!("{bos_tok}:0 $A:0"))
                .and_then(|t| t.try_pair(format!("{bos_tok}:0 $A:0 {bos_tok}:1 $B:1")))
                .map_err(|e| err(e.to_string()))?
                .special_tokens(vec![(bos_tok.clone(), b as u32)])
                .build()
                .map_err(|e| err(e.to_string()))?;
            tok.with_post_processor(Some(tp));
        }
        Ok(Tokenizer::Hf { tok: Box::new(tok), source, bos, eos })
    }

    /// Token ids of `text`, special tokens (BOS where the tokenizer adds one) included.
    pub fn encode(&self, text: &str) -> Result<Vec<i64>> {
        match self {
            Tokenizer::Byte(b) => Ok(b.encode(text)),
            Tokenizer::Hf { tok, source, .. } => {
                let enc = tok.encode(text, true).map_err(|e| tok_err(source, e))?;
                Ok(enc.get_ids().iter().map(|&i| i as i64).collect())
            }
        }
    }

    /// Text of `ids`, special tokens skipped.
    pub fn decode(&self, ids: &[i64]) -> Result<String> {
        match self {
            Tokenizer::Byte(b) => Ok(b.decode(ids)),
            Tokenizer::Hf { tok, source, .. } => {
                let v = tok.get_vocab_size(true) as i64;
                if let Some(bad) = ids.iter().find(|&&i| i < 0 || i >= v) {
                    return Err(tok_err(source, format!("cannot decode id {bad}: vocabulary has {v} tokens")));
                }
                let ids: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
                tok.decode(&ids, true).map_err(|e| tok_err(source, e))
            }
        }
    }

    /// Number of ids, added tokens included.
    pub fn vocab_size(&self) -> i64 {
        match self {
            Tokenizer::Byte(_) => ByteTokenizer::VOCAB_SIZE,
            Tokenizer::Hf { tok, .. } => tok.get_vocab_size(true) as i64,
        }
    }

    pub fn bos_id(&self) -> Option<i64> {
        match self {
            Tokenizer::Byte(_) => Some(ByteTokenizer::BOS),
            Tokenizer::Hf { bos, .. } => *bos,
        }
    }

    pub fn eos_id(&self) -> Option<i64> {
        match self {
            Tokenizer::Byte(_) => Some(ByteTokenizer::EOS),
            Tokenizer::Hf { eos, .. } => *eos,
        }
    }

    /// The id of a token's text (e.g. `<|im_end|>`), if the vocabulary has it.
    pub fn token_to_id(&self, token: &str) -> Option<i64> {
        match self {
            Tokenizer::Byte(_) => None,
            Tokenizer::Hf { tok, .. } => tok.token_to_id(token).map(|i| i as i64),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::WordTokenizer;

    #[test]
    fn words_are_one_id_each_case_and_punctuation_insensitive() {
        let t = WordTokenizer::new(1024).unwrap();
        let a = t.encode("Reach a goal position.");
        assert_eq!(a.len(), 5, "<bos> + 4 words: {a:?}");
        assert_eq!(a[0], WordTokenizer::BOS);
        assert_eq!(a, t.encode("reach  A goal, position"));
        assert_ne!(t.word_id("open"), t.word_id("close"));
        assert!(a[1..].iter().all(|&i| (3..1024).contains(&i)));
        assert!(WordTokenizer::new(3).is_err());
    }
}
