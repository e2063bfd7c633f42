//! The Molmo tokenizer (Qwen2 byte-level BPE from `tokenizer.json`) and its special token ids.

use std::path::{Path, PathBuf};

use crate::{DataError, Result};

/// Image-block and control token ids, looked up by their text in the tokenizer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct SpecialTokens {
    pub im_start: u32,
    pub im_end: u32,
    pub im_patch: u32,
    pub im_col: u32,
    pub image: u32,
    /// `<|endoftext|>`: EOS and PAD; the processor also prepends it as BOS.
    pub eos: u32,
}

impl SpecialTokens {
    pub const IM_START: &'static str = "<im_start>";
    pub const IM_END: &'static str = "<im_end>";
    pub const IM_PATCH: &'static str = "<im_patch>";
    pub const IM_COL: &'static str = "<im_col>";
    pub const IMAGE: &'static str = "<|image|>";
    pub const EOS: &'static str = "<|endoftext|>";
    /// The texts that only the image block may contain.
    pub const IMAGE_TOKENS: [&'static str; 5] = [
        Self::IM_START,
        Self::IM_END,
        Self::IM_PATCH,
        Self::IM_COL,
        Self::IMAGE,
    ];

    /// BOS as the processor uses it (the tokenizer has none, so EOS).
    pub fn bos(&self) -> u32 {
        self.eos
    }
}

/// `tokenizer.json` plus the special ids Molmo needs.
#[derive(Debug, Clone)]
pub struct MolmoTokenizer {
    inner: tokenizers::Tokenizer,
    special: SpecialTokens,
    path: PathBuf,
}

impl MolmoTokenizer {
    /// Loads `tokenizer.json`; a missing file or a tokenizer without the image tokens is an error.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if !path.is_file() {
            return Err(DataError::Tokenizer {
                path,
                reason: "file not found".into(),
            });
        }
        let inner = tokenizers::Tokenizer::from_file(&path).map_err(|e| DataError::Tokenizer {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let id = |token: &str| {
            inner
                .token_to_id(token)
                .ok_or_else(|| DataError::MissingSpecialToken {
                    path: path.clone(),
                    token: token.into(),
                })
        };
        let special = SpecialTokens {
            im_start: id(SpecialTokens::IM_START)?,
            im_end: id(SpecialTokens::IM_END)?,
            im_patch: id(SpecialTokens::IM_PATCH)?,
            im_col: id(SpecialTokens::IM_COL)?,
            image: id(SpecialTokens::IMAGE)?,
            eos: id(SpecialTokens::EOS)?,
        };
        Ok(Self {
            inner,
            special,
            path,
        })
    }

    /// Loads `dir/tokenizer.json` of a model directory.
    pub fn from_dir(dir: impl AsRef<Path>) -> Result<Self> {
        Self::from_file(dir.as_ref().join("tokenizer.json"))
    }

    pub fn special(&self) -> SpecialTokens {
        self.special
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Encodes without adding special tokens (Qwen2 adds none); special-token text in `text`
    /// becomes its id, as in the reference.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| DataError::Encode(e.to_string()))?;
        Ok(enc.get_ids().to_vec())
    }

    /// The token strings of `text` (byte-level symbols such as `ĠUser`).
    pub fn tokens(&self, text: &str) -> Result<Vec<String>> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| DataError::Encode(e.to_string()))?;
        Ok(enc.get_tokens().to_vec())
    }

    /// Decodes ids; with `skip_special` the special and added tokens are left out.
    pub fn decode(&self, ids: &[u32], skip_special: bool) -> Result<String> {
        self.inner
            .decode(ids, skip_special)
            .map_err(|e| DataError::Encode(e.to_string()))
    }

    /// Vocabulary size including added tokens (152069 for Molmo).
    pub fn len(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
