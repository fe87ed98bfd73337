"""Share of the oracle-solvable episodes among the first 100 held-out ones that each way of acting
reaches, with whole-body collision: the committed student alone, the three-seed ensemble, the
student behind the one-step shield, the student planning with 32 rollouts of itself
(`crl eval --lookahead 32`) and the DAgger teacher, against the 98% target. It reads the counts
beside this script and those of sessions 31, 35 and 37; session 37's picture adds the look-ahead
with detours of up to three legs.

    python3 docs/results/session36/lookahead_figure.py   # writes docs/img/lookahead_session3{6,7}.png
"""
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

results = pathlib.Path(__file__).parent.parent
ensembles = json.loads((results / "session35" / "ensemble-evals.json").read_text())
lookahead = json.loads((results / "session36" / "lookahead-evals.json").read_text())
turning = json.loads((results / "session37" / "lookahead-evals.json").read_text())


def solvable_share(rows, **match):
    hits = [r for r in rows if all(r.get(k) == v for k, v in match.items())]
    assert len(hits) == 1, (match, len(hits))
    return 100 * hits[0]["solved_of_solvable_first_100"] / hits[0]["solvable_first_100"], hits[0]["solvable_first_100"]


def teacher_share(scenario, solvable):
    # The teacher as a controller (session 31); every success of it is a solvable episode.
    path = results / "session31" / f"teacher-{scenario}-grid0.2-margin0.003-h8-finish20.json"
    episodes = json.loads(path.read_text())["episodes"]
    return 100 * sum(e["status"] == "success" for e in episodes) / solvable


scenarios = ["easy", "medium", "hard"]
DEFAULT_37 = "detours of up to 3 legs of up to 300 steps (the default from session 37)"
values = {a: [] for a in ["student alone", "three-seed ensemble", "behind the shield", "look-ahead, 32 rollouts", "look-ahead, turning detours", "teacher"]}
for s in scenarios:
    alone, n = solvable_share(ensembles, scenario=s, members="s0", shield=None)
    values["student alone"].append(alone)
    values["three-seed ensemble"].append(solvable_share(ensembles, scenario=s, members="s0+s1+s2", shield=None)[0])
    values["behind the shield"].append(solvable_share(ensembles, scenario=s, members="s0", shield=0.0003)[0])
    values["look-ahead, 32 rollouts"].append(solvable_share(lookahead, scenario=s, variant="default (committed)")[0])
    values["look-ahead, turning detours"].append(solvable_share(turning, scenario=s, variant=DEFAULT_37)[0])
    values["teacher"].append(teacher_share(s, n))


def draw(arms, colours, title, name):
    fig, ax = plt.subplots(figsize=(9, 4.8))
    width = 0.8 / len(arms)
    for i, (arm, colour) in enumerate(zip(arms, colours)):
        xs = [g + (i - (len(arms) - 1) / 2) * width for g in range(len(scenarios))]
        bars = ax.bar(xs, values[arm], width * 0.92, color=colour, label=arm)
        for b, v in zip(bars, values[arm]):
            ax.text(b.get_x() + b.get_width() / 2, v + 0.8, f"{v:.0f}", ha="center", va="bottom", fontsize=8)
    ax.axhline(98, color="#c8553d", linestyle="--", linewidth=1)
    ax.text(2.45, 98.6, "target 98%", color="#c8553d", ha="right", fontsize=9)
    ax.set_xticks(range(len(scenarios)), scenarios)
    ax.set_ylim(50, 103)
    ax.set_ylabel("% of the oracle-solvable episodes (first 100)")
    ax.set_title(title)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), fontsize=8, ncol=len(arms) if len(arms) <= 5 else 3, frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    out = results.parent / "img" / name
    fig.savefig(out, dpi=120)
    print(out)


session36 = ["student alone", "three-seed ensemble", "behind the shield", "look-ahead, 32 rollouts", "teacher"]
colours36 = ["#9db4c8", "#6b8fb0", "#c9a35a", "#2a7ab8", "#555555"]
draw(session36, colours36, "Whole-body collision: planning with rollouts of the student nearly reaches its teacher", "lookahead_session36.png")
draw(
    session36[:4] + ["look-ahead, turning detours", "teacher"],
    colours36[:4] + ["#0b4f86", "#555555"],
    "Whole-body collision: detours that turn reach the teacher on medium and pass it on hard",
    "lookahead_session37.png",
)
