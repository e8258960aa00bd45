//! Tokenizer and vocabulary with the R2R conventions: lower-case, words and punctuation
//! split (`sim::dataset::words`), vocabulary from the training split with a minimum
//! count, `<PAD> <UNK> <BOS> <EOS>` first, instructions cut to 80 tokens.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub const PAD: i64 = 0;
pub const UNK: i64 = 1;
pub const BOS: i64 = 2;
pub const EOS: i64 = 3;
const SPECIALS: [&str; 4] = ["<PAD>", "<UNK>", "<BOS>", "<EOS>"];
/// The released code's maximum instruction length (tokens, `<EOS>` included).
pub const MAX_INSTRUCTION_LEN: usize = 80;

/// Word ↔ index table, saved with every checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Vocab {
    words: Vec<String>,
    #[serde(skip)]
    index: BTreeMap<String, i64>,
}

/// An instruction as indices, with how many of its words were unknown.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Encoded {
    pub tokens: Vec<i64>,
    pub unknown: usize,
}

impl Vocab {
    /// Builds the vocabulary of `instructions`: words seen at least `min_count` times,
    /// most frequent first (ties alphabetical), after the four specials.
    pub fn build<'a>(instructions: impl IntoIterator<Item = &'a str>, min_count: usize) -> Vocab {
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        for text in instructions {
            for w in sim::dataset::words(text) {
                *counts.entry(w).or_default() += 1;
            }
        }
        let mut kept: Vec<(String, usize)> = counts.into_iter().filter(|(_, c)| *c >= min_count).collect();
        kept.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        let words = SPECIALS
            .iter()
            .map(|s| (*s).to_owned())
            .chain(kept.into_iter().map(|(w, _)| w))
            .collect();
        Vocab::from_words(words)
    }

    pub fn from_words(words: Vec<String>) -> Vocab {
        let index = words
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as i64))
            .collect();
        Vocab { words, index }
    }

    /// Restores the lookup table after deserialising.
    pub fn reindex(mut self) -> Vocab {
        self.index = self
            .words
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), i as i64))
            .collect();
        self
    }

    pub fn len(&self) -> usize {
        self.words.len()
    }
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }
    pub fn word(&self, index: i64) -> &str {
        &self.words[index as usize]
    }
    pub fn words(&self) -> &[String] {
        &self.words
    }
    /// The index of `word`, if it is in the vocabulary.
    pub fn index_of(&self, word: &str) -> Option<i64> {
        self.index.get(word).copied()
    }

    /// Encodes an instruction: its words (unknown ones as `<UNK>`, counted), cut so that
    /// with the final `<EOS>` it has at most [`MAX_INSTRUCTION_LEN`] tokens.
    pub fn encode(&self, text: &str) -> Encoded {
        let mut tokens = Vec::new();
        let mut unknown = 0;
        for w in sim::dataset::words(text).take(MAX_INSTRUCTION_LEN - 1) {
            match self.index.get(&w) {
                Some(&i) => tokens.push(i),
                None => {
                    tokens.push(UNK);
                    unknown += 1;
                }
            }
        }
        tokens.push(EOS);
        Encoded { tokens, unknown }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn build_and_encode_follow_r2r_conventions() {
        let v = Vocab::build(["Walk past the sofa.", "walk to the SOFA, then stop.", "stop"], 2);
        assert_eq!(&v.words()[..4], &SPECIALS);
        // Counts: the 2, walk 2, sofa 2, stop 2, "." 2; "past", "to", ",", "then" once.
        assert_eq!(&v.words()[4..], &[".", "sofa", "stop", "the", "walk"]);
        let e = v.encode("Walk to the sofa.");
        assert_eq!(e.tokens, vec![8, UNK, 7, 5, 4, EOS]);
        assert_eq!(e.unknown, 1);
        let long = "walk ".repeat(200);
        assert_eq!(v.encode(&long).tokens.len(), MAX_INSTRUCTION_LEN);
        let json = serde_json::to_string(&v).unwrap();
        let back: Vocab = serde_json::from_str::<Vocab>(&json).unwrap().reindex();
        assert_eq!(back, v);
        assert_eq!(back.encode("stop").tokens, vec![6, EOS]);
    }
}
