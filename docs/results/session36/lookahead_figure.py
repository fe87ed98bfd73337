"""Share of the oracle-solvable episodes among the first 100 held-out ones that each way of acting
reaches, with whole-body collision: the committed student alone, the three-seed ensemble, the
student behind the one-step shield, the student planning with 32 rollouts of itself
(`crl eval --lookahead 32`) and the DAgger teacher, against the 98% target. It reads the counts
beside this script and those of sessions 31, 35, 37 and 38; session 37's picture adds the
look-ahead with detours of up to three legs, session 38's its gains and kept incumbent, with 32
and 64 rollouts, session 39's a look-ahead per student of three seeds (the best episode).

    python3 docs/results/session36/lookahead_figure.py   # writes docs/img/lookahead_session3{6,7,8,9}.png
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
incumbent = json.loads((results / "session38" / "lookahead-evals.json").read_text())
each = json.loads((results / "session39" / "lookahead-evals.json").read_text())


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
DEFAULT_38 = "gain up to 4 and the incumbent kept (the default from session 38)"
WIDE_38 = "the session 38 default with 64 rollouts"
EACH_39 = "a look-ahead per student of the three seeds, the best episode (--lookahead-each, session 39)"
arms = ["student alone", "three-seed ensemble", "behind the shield", "look-ahead, 32 rollouts", "look-ahead, turning detours"]
arms += ["look-ahead, gains and incumbent", "the same, 64 rollouts", "a look-ahead per student", "teacher"]
values = {a: [] for a in arms}
for s in scenarios:
    alone, n = solvable_share(ensembles, scenario=s, members="s0", shield=None)
    values["student alone"].append(alone)
    values["three-seed ensemble"].append(solvable_share(ensembles, scenario=s, members="s0+s1+s2", shield=None)[0])
    values["behind the shield"].append(solvable_share(ensembles, scenario=s, members="s0", shield=0.0003)[0])
    values["look-ahead, 32 rollouts"].append(solvable_share(lookahead, scenario=s, variant="default (committed)")[0])
    values["look-ahead, turning detours"].append(solvable_share(turning, scenario=s, variant=DEFAULT_37)[0])
    values["look-ahead, gains and incumbent"].append(solvable_share(incumbent, scenario=s, variant=DEFAULT_38)[0])
    values["the same, 64 rollouts"].append(solvable_share(incumbent, scenario=s, variant=WIDE_38)[0])
    values["a look-ahead per student"].append(solvable_share(each, scenario=s, variant=EACH_39)[0])
    values["teacher"].append(teacher_share(s, n))


def draw(arms, colours, title, name, labels=None):
    fig, ax = plt.subplots(figsize=(9, 4.8))
    width = 0.8 / len(arms)
    for i, (arm, colour, label) in enumerate(zip(arms, colours, labels or arms)):
        xs = [g + (i - (len(arms) - 1) / 2) * width for g in range(len(scenarios))]
        bars = ax.bar(xs, values[arm], width * 0.92, color=colour, label=label)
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
draw(
    ["student alone", "look-ahead, 32 rollouts", "look-ahead, turning detours", "look-ahead, gains and incumbent", "the same, 64 rollouts", "teacher"],
    ["#9db4c8", "#2a7ab8", "#0b4f86", "#3c8d5a", "#1f5e36", "#555555"],
    "Whole-body collision: faster detours and the kept plan pass the teacher on medium and hard",
    "lookahead_session38.png",
    ["student alone", "look-ahead (session 36)", "turning detours (session 37)", "gains, incumbent (session 38)", "the same, 64 rollouts", "teacher"],
)
draw(
    ["student alone", "look-ahead, gains and incumbent", "the same, 64 rollouts", "a look-ahead per student", "teacher"],
    ["#9db4c8", "#3c8d5a", "#1f5e36", "#7a3e9d", "#555555"],
    "Whole-body collision: a look-ahead per student of three seeds reaches 98% on easy and medium",
    "lookahead_session39.png",
    ["student alone", "look-ahead (session 38)", "the same, 64 rollouts", "per student, 3 seeds (session 39)", "teacher"],
)
