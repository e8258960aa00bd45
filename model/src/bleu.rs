//! Corpus BLEU-4 as the R2R community computes a speaker's score: n-grams up to 4, each
//! candidate's counts clipped by the most any one of its references has, precisions summed
//! over the corpus before dividing, their geometric mean with no smoothing (0 when any
//! precision is 0), and a brevity penalty exp(1 − r/c) over the corpus when the candidate
//! length c is below the reference length r.
//!
//! Two conventions differ in details. The released code (the TensorFlow NMT `compute_bleu`
//! it vendors) takes r as the sum of each candidate's *shortest* reference. NLTK's
//! `corpus_bleu` takes the reference *closest* in length (ties to the shorter), and counts
//! at least one possible n-gram per candidate even when it is shorter than n.
//! [`Convention`] chooses; the project's scores use the released code's.

use std::collections::HashMap;

/// Whose BLEU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Convention {
    /// The released code's (TensorFlow NMT): shortest reference length.
    Released,
    /// NLTK's: closest reference length, at least one possible n-gram per candidate.
    Nltk,
}

/// A corpus BLEU score and its parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bleu {
    pub bleu: f64,
    /// Modified n-gram precisions, n = 1..4.
    pub precisions: [f64; 4],
    pub brevity_penalty: f64,
    pub candidate_length: usize,
    pub reference_length: usize,
}

fn ngrams(words: &[String], n: usize) -> HashMap<&[String], usize> {
    let mut counts = HashMap::new();
    if words.len() >= n {
        for w in words.windows(n) {
            *counts.entry(w).or_insert(0) += 1;
        }
    }
    counts
}

/// BLEU-4 of `candidates` against their `references` (one list per candidate; every list
/// must be non-empty).
pub fn corpus_bleu(
    candidates: &[Vec<String>],
    references: &[Vec<Vec<String>>],
    convention: Convention,
) -> Bleu {
    assert_eq!(
        candidates.len(),
        references.len(),
        "one reference list per candidate"
    );
    let mut matches = [0usize; 4];
    let mut possible = [0usize; 4];
    let (mut c_len, mut r_len) = (0usize, 0usize);
    for (candidate, refs) in candidates.iter().zip(references) {
        assert!(!refs.is_empty(), "a candidate without references");
        c_len += candidate.len();
        r_len += match convention {
            Convention::Released => refs.iter().map(Vec::len).min().unwrap_or(0),
            Convention::Nltk => refs
                .iter()
                .map(Vec::len)
                .min_by_key(|&l| (l.abs_diff(candidate.len()), l))
                .unwrap_or(0),
        };
        for n in 1..=4 {
            let mut most: HashMap<&[String], usize> = HashMap::new();
            for r in refs {
                for (gram, count) in ngrams(r, n) {
                    let slot = most.entry(gram).or_insert(0);
                    *slot = (*slot).max(count);
                }
            }
            for (gram, count) in ngrams(candidate, n) {
                matches[n - 1] += count.min(most.get(gram).copied().unwrap_or(0));
            }
            let grams = candidate.len().saturating_sub(n - 1);
            possible[n - 1] += match convention {
                Convention::Released => grams,
                Convention::Nltk => grams.max(1),
            };
        }
    }
    let precisions: [f64; 4] = std::array::from_fn(|i| {
        if possible[i] == 0 {
            0.0
        } else {
            matches[i] as f64 / possible[i] as f64
        }
    });
    let geometric = if precisions.iter().all(|&p| p > 0.0) {
        (precisions.iter().map(|p| p.ln()).sum::<f64>() / 4.0).exp()
    } else {
        0.0
    };
    let brevity_penalty = if c_len == 0 {
        0.0
    } else if c_len >= r_len {
        1.0
    } else {
        (1.0 - r_len as f64 / c_len as f64).exp()
    };
    Bleu {
        bleu: geometric * brevity_penalty,
        precisions,
        brevity_penalty,
        candidate_length: c_len,
        reference_length: r_len,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn words(s: &str) -> Vec<String> {
        s.split_whitespace().map(str::to_owned).collect()
    }

    /// A candidate equal to one of its references scores 1.
    #[test]
    fn an_exact_match_scores_one() {
        let c = vec![words("walk past the sofa and stop at the door")];
        let r = vec![vec![
            words("turn left"),
            words("walk past the sofa and stop at the door"),
        ]];
        let b = corpus_bleu(&c, &r, Convention::Nltk);
        assert_eq!(b.bleu, 1.0);
        // The shortest reference is 2 words: no penalty for a longer candidate either.
        assert_eq!(corpus_bleu(&c, &r, Convention::Released).bleu, 1.0);
    }

    /// Worked by hand. Candidate "the the the the sofa" (5 words) against "the sofa is
    /// here" and "a sofa": unigrams clipped the ×1 + sofa ×1 = 2/5; bigrams "the the" ×0,
    /// "the sofa" ×1 = 1/4; trigrams 0/3 → BLEU 0. Candidate 2 "walk to the door now"
    /// against itself and against "walk to the door": all n-grams match, 5 words.
    /// Corpus: p1 = (2 + 5)/(5 + 5) = 0.7, p2 = (1 + 4)/(4 + 4) = 0.625,
    /// p3 = (0 + 3)/(3 + 3) = 0.5, p4 = (0 + 2)/(2 + 2) = 0.5.
    #[test]
    fn corpus_precisions_and_brevity_by_hand() {
        let c = vec![words("the the the the sofa"), words("walk to the door now")];
        let r = vec![
            vec![words("the sofa is here"), words("a sofa")],
            vec![words("walk to the door now"), words("walk to the door")],
        ];
        let b = corpus_bleu(&c, &r, Convention::Released);
        assert_eq!(b.precisions, [0.7, 0.625, 0.5, 0.5]);
        // Shortest references: 2 + 4 = 6 ≤ 10 candidate words: no penalty.
        assert_eq!((b.candidate_length, b.reference_length), (10, 6));
        let want = (0.7f64 * 0.625 * 0.5 * 0.5).powf(0.25);
        assert!((b.bleu - want).abs() < 1e-12);
        // One short candidate: "walk to" (2 words) against "walk to the door" (4):
        // precisions 1, 1, and no trigram at all → 0.
        let short = corpus_bleu(
            &[words("walk to")],
            &[vec![words("walk to the door")]],
            Convention::Released,
        );
        assert_eq!(short.bleu, 0.0);
        // "walk to the door" (4) against a 6-word reference: precisions 1, BP = e^(1 − 6/4).
        let bp = corpus_bleu(
            &[words("walk to the door")],
            &[vec![words("walk to the door and stop")]],
            Convention::Released,
        );
        assert!((bp.bleu - (1.0f64 - 6.0 / 4.0).exp()).abs() < 1e-12);
    }
}
