"""Markdown tables of the issue-25 search folders: `python reports/evolve_search/make_tables.py <world> ...`.

Reads `<world>/search.json` (noise pilot, fitness curve, held-out finalists) and `<world>/proof.json` (test
scenarios: the winner against Ada's rule, the best constant and ART-IQN, paired bootstrap intervals), and prints
the tables the README quotes. Also writes `<world>/table2.md` (the winner's α in the hand-made situations).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from sb3_guider.evolution.compare import ADA_PROGRAM, per_call_microseconds, situation_alphas
from sb3_guider.evolution.search import paired_bootstrap
from sb3_guider.evolution.validation import deploy_unchecked

HERE = Path(__file__).resolve().parent


def pct(x: float) -> str:
    """A share as a percentage."""
    return f"{100 * x:.1f}%"


def world_tables(world: str) -> str:
    """The Markdown of one world's folder."""
    folder = HERE / world
    lines = [f"## {world}", ""]
    search = json.loads((folder / "search.json").read_text())
    noise = search["noise"]
    lines += [
        f"Search: {search['candidates_played']} candidates played, discarded share {100 * search['discarded_share']:.1f} %, "
        f"search {search['search_seconds']:.0f} s, with the held-out re-score {search['total_seconds']:.0f} s (wall).",
        f"Noise pilot ({noise['pilot_episodes']} episodes): per-episode SD {noise['episode_sd']:.3f}, paired-difference SD "
        f"{noise['paired_difference_sd']:.3f}; SE of a candidate's score {noise['se_of_a_score']:.3f}, of a paired "
        f"difference {noise['se_of_a_paired_difference']:.3f} with the {noise['episodes_used']} episodes used "
        f"({noise['episodes_needed']} needed for SE {noise['target_se']}).",
        "",
        "| generation | best | mean | worst |",
        "|---|---|---|---|",
    ]
    for k, row in enumerate(search["fitness_per_generation"]):
        lines.append(f"| {k} | {row['best']:.3f} | {row['mean']:.3f} | {row['worst']:.3f} |")
    finals = search["finalists"]
    lines += ["", f"Held-out re-score (winner: **{finals['winner']}**):", ""]
    lines += [
        "| finalist | search F | held-out F ± SE | TSR | CR | ACT (s) | vs Ada: mean [95 % CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    paired = finals.get("paired_vs_reference", {})
    for f in finals["finalists"]:
        h = f["heldout"]
        search_f = "–" if f["search_fitness"] is None else f"{f['search_fitness']:.3f}"
        vs = paired.get(f["name"])
        vs_text = "reference" if vs is None else f"{vs['mean']:+.3f} [{vs['low']:+.3f}, {vs['high']:+.3f}]"
        lines.append(
            f"| {f['name']} | {search_f} | {h['fitness']:.3f} ± {h['se']:.3f} | {pct(h['tsr'])} | {pct(h['cr'])} | "
            f"{h['act']:.1f} | {vs_text} |"
        )
    proof_path = folder / "proof.json"
    if proof_path.exists():
        proof = json.loads(proof_path.read_text())
        n = proof["episodes_per_method"]
        lines += [
            "",
            f"Proof on the test scenarios ({n} episodes per method: {len(proof['checkpoints'])} checkpoints x "
            f"{len(proof['scenarios']['robots'])} robot counts x {proof['scenarios']['trials']} seeds; "
            "mean ± SD over checkpoints):",
            "",
            "| method | F | TSR | CR | ACT (s) | evolved minus this: mean [95 % CI] |",
            "|---|---|---|---|---|---|",
        ]
        for name, row in proof["table"].items():
            diff = proof["evolved_minus"].get(name)
            d = "–" if diff is None else f"{diff['mean']:+.3f} [{diff['low']:+.3f}, {diff['high']:+.3f}]"
            lines.append(
                f"| {name} | {row['fitness']['mean']:.3f} ± {row['fitness']['sd']:.3f} | {pct(row['tsr']['mean'])} ± "
                f"{pct(row['tsr']['sd'])} | {pct(row['cr']['mean'])} ± {pct(row['cr']['sd'])} | "
                f"{row['act']['mean']:.1f} ± {row['act']['sd']:.1f} | {d} |"
            )
    first = folder / "proof_seeds01.json"
    if not first.exists() and proof_path.exists() and "episode_scores" in json.loads(proof_path.read_text()):
        first = proof_path  # the proof kept its per-episode scores itself
    parts = [first, folder / "proof_replication.json"]
    if all(p.exists() for p in parts):
        runs = [json.loads(p.read_text()) for p in parts]
        names = [n for n in runs[0]["episode_scores"] if n != "evolved" and all(n in r["episode_scores"] for r in runs)]
        pooled = {n: [x for r in runs for x in r["episode_scores"][n]] for n in ["evolved", *names]}
        lines += ["", f"Pooled test seeds 0–5 ({len(pooled['evolved'])} paired episodes per comparison; seeds 0–1 from "
                  f"`{first.name}`, seeds 2–5 from `proof_replication.json`):", "", "| evolved minus | mean [95 % CI] | SE |",
                  "|---|---|---|"]  # fmt: skip
        for n in names:
            ci = paired_bootstrap(pooled["evolved"], pooled[n])
            lines.append(f"| {n} | {ci['mean']:+.3f} [{ci['low']:+.3f}, {ci['high']:+.3f}] | {ci['se']:.3f} |")
    winner = next(f for f in finals["finalists"] if f["name"] == finals["winner"])["source"]
    evolved, ada = deploy_unchecked(winner), deploy_unchecked(ADA_PROGRAM)
    a, b = situation_alphas(evolved), situation_alphas(ada)
    table2 = ["| Situation | α winner | α Ada |", "|---|---|---|"]
    table2 += [f"| {k} | {a[k]:.3f} | {b[k]:.3f} |" for k in a]
    table2 += ["", f"Winner: {per_call_microseconds(evolved, 2000):.1f} µs per call (one thread, in-process)."]
    (folder / "table2.md").write_text("\n".join(table2) + "\n")
    lines += ["", "Table 2 of the winner:", "", *table2, "", "```text", winner.strip(), "```", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    print("\n".join(world_tables(w) for w in (sys.argv[1:] or ["maritime", "terrestrial"])))
