# Usage: python3 scripts/lookahead_overlap.py DATA_DIR
# Of each navigable neighbour's object classes (mpcat40, within 3 m of it), how many are
# already among the current viewpoint's; and how alike two candidates' lookahead vectors are.
import json, csv, glob, os, math, itertools, sys
D = sys.argv[1]
def norm(name):
    """A category name as the objects store matches it: '#' as space, spaces collapsed, lower case."""
    return " ".join(name.replace("#", " ").split()).lower()
m = {}
with open(f"{D}/semantics/category_mapping.tsv") as f:
    for r in csv.DictReader(f, delimiter="\t"):
        m[norm(r["raw_category"])] = r["mpcat40"]
def classes(scan, vp):
    p = f"{D}/semantics/reverie_bbox/{scan}_{vp}.json"
    if not os.path.exists(p): return set()
    d = json.load(open(p)).get(vp, {})
    return {m.get(norm(o["name"]), "void") for o in d.values()}
new_share, jacc, n_same = [], [], 0
scans = sorted(os.path.basename(p)[:-len("_connectivity.json")] for p in glob.glob(f"{D}/connectivity/*_connectivity.json"))
for scan in scans:
    ents = json.load(open(f"{D}/connectivity/{scan}_connectivity.json"))
    inc = [e for e in ents if e["included"]]
    cls = {e["image_id"]: classes(scan, e["image_id"]) for e in inc}
    for i, e in enumerate(ents):
        if not e["included"]: continue
        here = cls[e["image_id"]]
        nb = [ents[j]["image_id"] for j, u in enumerate(e["unobstructed"]) if u and ents[j]["included"] and j != i]
        for q in nb:
            if cls[q]: new_share.append(len(cls[q] - here) / len(cls[q]))
        for a, b in itertools.combinations(nb, 2):
            A, B = cls[a], cls[b]
            if A or B: jacc.append(len(A & B) / len(A | B))
print(f"neighbour pairs {len(new_share)}: mean share of a neighbour's classes not seen here {sum(new_share)/len(new_share):.3f}; "
      f"share of neighbours with no new class {sum(1 for x in new_share if x == 0)/len(new_share):.3f}")
print(f"candidate pairs {len(jacc)}: mean Jaccard of two candidates' class sets {sum(jacc)/len(jacc):.3f}; identical {sum(1 for x in jacc if x == 1)/len(jacc):.3f}")
