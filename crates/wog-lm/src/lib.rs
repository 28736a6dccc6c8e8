//! Causal language models for wog's VLM backbone: Llama-family decoders (Llama, SmolLM2, Qwen2) loaded
//! from HF safetensors + `config.json` or from GGUF files, and their tokenizers.

pub mod config;
pub mod error;
pub mod gguf;
pub mod llama;
pub mod pretrained;
pub mod tokenizer;

pub use config::{LlamaConfig, ModelType, RopeScaling};
pub use error::{LmError, Result};
pub use llama::{KvCache, LlamaForCausalLM, LlamaModel, LmOutput};
pub use pretrained::{find_smollm2_gguf, load_gguf, load_hf_dir, PretrainedLm};
pub use tokenizer::{ByteTokenizer, Tokenizer, WordTokenizer};
