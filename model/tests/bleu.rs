//! model::bleu against NLTK's corpus_bleu (BLEU-4, no smoothing, NLTK's conventions
//! of reference length and short candidates) on 260 candidate–reference sets in 40 corpora, written by
//! scripts/bleu_fixture.py into fixtures/bleu_nltk.json.

use model::bleu::{Convention, corpus_bleu};

#[derive(serde::Deserialize)]
struct Corpus {
    candidates: Vec<Vec<String>>,
    references: Vec<Vec<Vec<String>>>,
    bleu: f64,
}

#[test]
fn corpus_bleu_matches_nltk() {
    let text = include_str!("fixtures/bleu_nltk.json");
    let corpora: Vec<Corpus> = serde_json::from_str(text).unwrap();
    assert_eq!(corpora.iter().map(|c| c.candidates.len()).sum::<usize>(), 260);
    for (i, c) in corpora.iter().enumerate() {
        let ours = corpus_bleu(&c.candidates, &c.references, Convention::Nltk).bleu;
        assert!(
            (ours - c.bleu).abs() < 1e-12,
            "corpus {i}: {ours} vs NLTK {}",
            c.bleu
        );
    }
}
