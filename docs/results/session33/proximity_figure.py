"""Outcomes over 500 held-out episodes (success, collision, timeout; mean of seeds 0 and 1) of
the whole-body students of session 32's recipe, with and without DAgger labels weighted by
proximity to the obstacles (G = 3, R = 2 cm), from the evaluation files beside this script and
in ../session32.

    python3 docs/results/session33/proximity_figure.py   # writes docs/img/proximity_session33.png
"""
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

here = pathlib.Path(__file__).parent
weighted = json.loads((here / "label-proximity-evals.json").read_text())
plain = json.loads((here.parent / "session32" / "shield-evals.json").read_text())


def find(rows, policy_start, scenario):
    hits = [r for r in rows if r["policy"].startswith(policy_start) and r["scenario"] == scenario and r["shield"] is None]
    assert len(hits) == 1, (policy_start, scenario, len(hits))
    return hits[0]


def outcomes(rows):
    """Success, collision and timeout as percentages of 500, averaged over the rows."""
    n = len(rows)
    return [sum(r[k] for r in rows) / 5 / n for k in ("success_500", "collision_500", "timeout_500")]


arms = []
for s in ["easy", "medium", "hard"]:
    arms.append((s, "unweighted", outcomes([find(plain, f"policies/{s}-body.safetensors (session 32)", s),
                                            find(plain, f"{s}-body-shield-seed1", s)])))
    arms.append((s, "G = 3", outcomes([find(weighted, f"runs/{s}-s33-near3-{s}-s0", s),
                                       find(weighted, f"runs/{s}-s33-near3-{s}1-s1", s)])))

fig, ax = plt.subplots(figsize=(8, 4.2))
colours = [("success", "#2a7ab8"), ("collision", "#c8553d"), ("timeout", "#c9ced6")]
xs = []
for i, (scenario, arm, values) in enumerate(arms):
    x = i + (i // 2) * 0.6
    xs.append(x)
    bottom = 0.0
    for (name, colour), v in zip(colours, values):
        ax.bar(x, v, 0.8, bottom=bottom, color=colour, label=name if i == 0 else None)
        if v >= 4:
            ax.text(x, bottom + v / 2, f"{v:.1f}", ha="center", va="center", fontsize=8)
        bottom += v
ax.set_xticks(xs, [f"{s}\n{a}" for s, a, _ in arms])
ax.set_ylabel("% of 500 held-out episodes")
ax.set_ylim(0, 112)
ax.set_yticks(range(0, 101, 20))
ax.set_title("Whole-body students, mean of seeds 0 and 1: labels weighted near obstacles (G = 3, R = 2 cm)")
ax.title.set_fontsize(9)
ax.legend(loc="upper center", fontsize=8, ncol=3, frameon=False)
fig.tight_layout()
out = here.parent.parent / "img" / "proximity_session33.png"
fig.savefig(out, dpi=110)
print("wrote", out)
