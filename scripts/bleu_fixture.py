"""Writes model/tests/fixtures/bleu_nltk.json: random corpora of instruction-like word
sequences with NLTK's corpus_bleu (BLEU-4, no smoothing) as the reference values that
model::bleu (ReferenceLength::Closest) must reproduce. Run once with nltk installed:
python3 scripts/bleu_fixture.py"""
import json
import random
import warnings

from nltk.translate.bleu_score import corpus_bleu

warnings.filterwarnings("ignore")
random.seed(2019)
WORDS = "walk turn left right past the sofa and stop at door kitchen into go".split()


def sentence(base=None):
    if base is None or random.random() < 0.3:
        return [random.choice(WORDS) for _ in range(random.randint(3, 14))]
    out = list(base)
    for _ in range(random.randint(0, 4)):
        op = random.random()
        i = random.randrange(len(out) + 1)
        if op < 0.4 and out:
            out[min(i, len(out) - 1)] = random.choice(WORDS)
        elif op < 0.7:
            out.insert(i, random.choice(WORDS))
        elif out and len(out) > 2:
            del out[min(i, len(out) - 1)]
    return out


corpora = []
for _ in range(40):
    candidates, references = [], []
    for _ in range(random.randint(1, 12)):
        ref0 = sentence()
        refs = [ref0] + [sentence(ref0) for _ in range(random.randint(0, 2))]
        candidates.append(sentence(ref0))
        references.append(refs)
    corpora.append({
        "candidates": candidates,
        "references": references,
        "bleu": corpus_bleu(references, candidates),
    })
print(sum(len(c["candidates"]) for c in corpora), "pairs")
with open("model/tests/fixtures/bleu_nltk.json", "w") as f:
    json.dump(corpora, f)
