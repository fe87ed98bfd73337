"""Bar chart of success over 500 held-out episodes, each policy alone and behind the one-step
shield (crl eval --shield 0.0003), from shield-evals.json beside this script.

    python3 docs/results/session32/shield_figure.py   # writes docs/img/shield_session32.png
"""
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

here = pathlib.Path(__file__).parent
rows = json.loads((here / "shield-evals.json").read_text())
cases = [
    ("policies/easy-body.safetensors (session 32)", "easy", "easy-body"),
    ("policies/medium-body.safetensors (session 32)", "medium", "medium-body"),
    ("policies/hard-body.safetensors (session 32)", "hard", "hard-body"),
    ("policies/hard.safetensors", "hard", "hard (tip)"),
    ("policies/easy.safetensors", "easy-moving", "easy on\neasy-moving"),
    ("policies/medium-moving.safetensors", "medium-moving", "medium-moving"),
    ("policies/hard.safetensors", "hard-moving", "hard on\nhard-moving"),
]


def find(policy, scenario, shield):
    for r in rows:
        if r["policy"] == policy and r["scenario"] == scenario and r["shield"] == shield:
            return r
    raise KeyError((policy, scenario, shield))


fig, ax = plt.subplots(figsize=(10, 4.2))
width = 0.38
for i, (policy, scenario, label) in enumerate(cases):
    for k, (shield, colour, name) in enumerate([(None, "#9aa5b1", "alone"), (0.0003, "#2a7ab8", "shielded")]):
        r = find(policy, scenario, shield)
        success, collision = r["success_500"] / 5, r["collision_500"] / 5
        x = i + (k - 0.5) * width
        ax.bar(x, success, width, color=colour, label=name if i == 0 else None)
        ax.text(x, success + 1, f"{success:.1f}", ha="center", fontsize=7)
        if collision > 0:
            ax.text(x, 3, f"col\n{collision:.1f}", ha="center", fontsize=6, color="white")
ax.set_xticks(range(len(cases)), [c[2] for c in cases], fontsize=8)
ax.set_ylabel("success over 500 held-out episodes (%)")
ax.set_ylim(0, 105)
ax.set_title("A one-step safety shield: success (bar) and collisions (col, %), alone and shielded")
ax.legend(loc="upper left", fontsize=8)
fig.tight_layout()
out = here.parent.parent / "img" / "shield_session32.png"
fig.savefig(out, dpi=110)
print(out)
