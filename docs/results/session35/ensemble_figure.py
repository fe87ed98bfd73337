"""Outcomes over 500 held-out episodes (success, collision, timeout) of the whole-body students
alone and as ensembles (`crl eval --policy A B`: the mean of their actions), with each one's
success behind the one-step shield (`--shield 0.0003`) marked, from ensemble-evals.json beside
this script.

    python3 docs/results/session35/ensemble_figure.py   # writes docs/img/ensemble_session35.png
"""
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

here = pathlib.Path(__file__).parent
rows = json.loads((here / "ensemble-evals.json").read_text())


def find(scenario, members, shield):
    hits = [r for r in rows if r["scenario"] == scenario and r["members"] == members and r["shield"] == shield]
    assert len(hits) == 1, (scenario, members, shield, len(hits))
    return hits[0]


arms = [(s, m) for s in ["easy", "medium", "hard"] for m in dict.fromkeys(r["members"] for r in rows if r["scenario"] == s)]
fig, ax = plt.subplots(figsize=(12, 4.6))
colours = [("success", "#2a7ab8"), ("collision", "#c8553d"), ("timeout", "#c9ced6")]
xs = []
group, x = None, -1.0
for i, (scenario, members) in enumerate(arms):
    x += 1.0 if scenario == group else 1.6
    group = scenario
    xs.append(x)
    alone = find(scenario, members, None)
    bottom = 0.0
    for name, colour in colours:
        v = alone[f"{name}_500"] / 5
        ax.bar(x, v, 0.8, bottom=bottom, color=colour, label=name if i == 0 else None)
        if v >= 4:
            ax.text(x, bottom + v / 2, f"{v:.1f}", ha="center", va="center", fontsize=7)
        bottom += v
    shielded = find(scenario, members, 0.0003)["success_500"] / 5
    ax.plot([x - 0.4, x + 0.4], [shielded, shielded], color="black", lw=1.5,
            label="success behind the shield" if i == 0 else None)
ax.set_xticks(xs, [s + "\n" + m for s, m in arms], fontsize=7)
ax.set_ylabel("% of 500 held-out episodes")
ax.set_ylim(0, 115)
ax.set_yticks(range(0, 101, 20))
ax.set_title("Whole-body students of seeds 0, 1, 2 alone and as ensembles (mean action), whole body checked")
ax.title.set_fontsize(9)
ax.legend(loc="upper center", fontsize=8, ncol=4, frameon=False)
fig.tight_layout()
out = here.parent.parent / "img" / "ensemble_session35.png"
fig.savefig(out, dpi=110)
print("wrote", out)
