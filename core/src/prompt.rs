//! Prompt templates and the text/token formats of inference (" User: ... Assistant:") and training
//! (prompt + target with the loss mask, `docs/design/molmo-model.md` §12).

use crate::{DataError, MolmoTokenizer, Result, SpecialTokens};

/// Named ways of asking for a grasp point.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PromptTemplate {
    /// GraspMolmo's prompt: "Point to the grasp that would accomplish the following task: <task>".
    #[default]
    GraspMolmo,
    /// Plain Molmo pointing (the paper's Molmo baseline): "Point to <task>".
    MolmoPoint,
    /// The text as given.
    Raw,
}

impl PromptTemplate {
    /// The user message for `task`.
    pub fn render(&self, task: &str) -> String {
        match self {
            PromptTemplate::GraspMolmo => {
                format!("Point to the grasp that would accomplish the following task: {task}")
            }
            PromptTemplate::MolmoPoint => format!("Point to {task}"),
            PromptTemplate::Raw => task.to_string(),
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "graspmolmo" | "grasp-molmo" => Some(Self::GraspMolmo),
            "molmo-point" | "molmo" => Some(Self::MolmoPoint),
            "raw" => Some(Self::Raw),
            _ => None,
        }
    }
}

/// The user turn exactly as the HF processor tokenizes it (leading space, no newline).
pub fn user_turn(message: &str) -> String {
    format!(" User: {message} Assistant:")
}

/// Rejects text holding an image-block token: it would be read as part of the image layout.
pub fn check_no_image_tokens(text: &str) -> Result<()> {
    for token in SpecialTokens::IMAGE_TOKENS {
        if text.contains(token) {
            return Err(DataError::ImageTokenInPrompt {
                token: token.into(),
            });
        }
    }
    Ok(())
}

/// Token ids of the user turn for `message` (no BOS, no image block).
pub fn encode_user_turn(tok: &MolmoTokenizer, message: &str) -> Result<Vec<u32>> {
    check_no_image_tokens(message)?;
    tok.encode(&user_turn(message))
}

/// One training sequence: `input_ids` = [BOS] + tokens[..-1], `labels` = tokens, and the loss
/// mask (1 on the target tokens and the final EOS), aligned so that position t predicts labels[t].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrainingTokens {
    pub input_ids: Vec<u32>,
    pub labels: Vec<u32>,
    pub loss_mask: Vec<u8>,
}

/// Formats `prefix` (the image block, possibly empty) + user turn + " " + target + EOS.
pub fn training_tokens(
    tok: &MolmoTokenizer,
    prefix: &[u32],
    message: &str,
    target: &str,
) -> Result<TrainingTokens> {
    training_tokens_multi(tok, prefix, &[(message, target)])
}

/// Several turns after one image block: each user turn (no loss) then " " + its target + EOS
/// (loss). With one turn this is exactly the original's format; for several it follows the same
/// per-message rule (UNCONFIRMED against the reference, which the fixtures cover for one turn).
pub fn training_tokens_multi(
    tok: &MolmoTokenizer,
    prefix: &[u32],
    turns: &[(&str, &str)],
) -> Result<TrainingTokens> {
    if turns.is_empty() {
        return Err(DataError::Empty {
            what: "training example (no messages)",
        });
    }
    let mut tokens = prefix.to_vec();
    let mut in_loss = vec![false; tokens.len()];
    for (message, target) in turns {
        let user = encode_user_turn(tok, message)?;
        check_no_image_tokens(target)?;
        if target.trim().is_empty() {
            return Err(DataError::Empty {
                what: "training target",
            });
        }
        let mut answer = tok.encode(&format!(" {target}"))?;
        answer.push(tok.special().eos);
        in_loss.extend(std::iter::repeat_n(false, user.len()));
        tokens.extend(&user);
        in_loss.extend(std::iter::repeat_n(true, answer.len()));
        tokens.extend(&answer);
    }
    let mut input_ids = vec![tok.special().bos()];
    input_ids.extend(&tokens[..tokens.len() - 1]);
    Ok(TrainingTokens {
        input_ids,
        labels: tokens,
        loss_mask: in_loss.into_iter().map(u8::from).collect(),
    })
}
