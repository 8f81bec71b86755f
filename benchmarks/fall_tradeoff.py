"""What a fall costs (issue 27, item 2): goal rate against fall rate over several fall penalties.

Each folder is one sweep of the same blocks at one penalty (`evaluate.py run --fall-penalty P`,
which keeps the tables' names, so trial i of a table is the same block in every folder). For each
table and planner it prints the goal and fall rates with their counts, and draws one line per
(table, planner) through the penalties, fall rate on x, goal rate on y, each point labelled by
its penalty: the trade-off Eq. 1's -100 picks one point of.

  python evaluate.py run --preset lookahead --maps strip sim/tables_json/bend.json --planners oracle npt \\
      --fall-penalty 1000 --out docs/fall_penalty_seed0/p1000          # one folder per penalty
  python benchmarks/fall_tradeoff.py docs/fall_penalty_seed0/p* --plot docs/fall_penalty_seed0/tradeoff.png
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from npdpw.experiment.folder import FolderError, latest_by_trial, read_config, read_records  # noqa: E402


def penalty_of(config: dict) -> float:
    """The fall penalty a folder's sweep ran with (``fall_penalty``; absent: Eq. 1's 100)."""
    from sim.tables import FALL_PENALTY

    v = config["experiment"].get("fall_penalty")
    return FALL_PENALTY if v is None else float(v)


def rates(folders: list[str]) -> list[dict]:
    """Rows {penalty, table, planner, trials, goal, fell} (rates in [0, 1]) of each folder."""
    rows, seeds = [], set()
    for f in folders:
        cfg = read_config(f)
        seeds.add(cfg["experiment"]["seed"])
        recs = [r for r in latest_by_trial(read_records(f)).values() if not r.get("failed")]
        for t, p in sorted({(r["table"], r["planner"]) for r in recs}):
            sel = [r for r in recs if r["table"] == t and r["planner"] == p]
            rows.append({"penalty": penalty_of(cfg), "table": t, "planner": p, "trials": len(sel),
                         "goal": sum(r["goal"] for r in sel) / len(sel), "fell": sum(r["fell"] for r in sel) / len(sel),
                         "folder": f})
    if len(seeds) > 1:
        raise FolderError(f"the folders hold different seeds' blocks ({sorted(seeds)}): they are not the same blocks")
    return sorted(rows, key=lambda r: (r["table"], r["planner"], r["penalty"]))


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tables = sorted({r["table"] for r in rows})
    fig, axes = plt.subplots(1, len(tables), figsize=(5 * len(tables), 4.2), squeeze=False)
    for ax, t in zip(axes[0], tables):
        for p in sorted({r["planner"] for r in rows if r["table"] == t}):
            sel = [r for r in rows if r["table"] == t and r["planner"] == p]
            x, y = [100 * r["fell"] for r in sel], [100 * r["goal"] for r in sel]
            line, = ax.plot(x, y, "o-", label=p)
            at: dict[tuple, list[str]] = {}  # penalties that land on one point share one label
            for r, xi, yi in zip(sel, x, y):
                at.setdefault((xi, yi), []).append(f"{r['penalty']:g}")
            for (xi, yi), labels in at.items():
                ax.annotate(", ".join(labels), (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=8,
                            color=line.get_color())
        n = max(r["trials"] for r in rows if r["table"] == t)
        ax.set(title=f"{t} ({n} blocks per point)", xlabel="fell, % of trials", ylabel="goal, % of trials")
        ax.set_xlim(-3, max(30, ax.get_xlim()[1]))
        ax.set_ylim(min(40, ax.get_ylim()[0]), 105)
        ax.grid(alpha=0.3)
        ax.legend(title="planner (labels: fall penalty)")
    fig.suptitle("What a fall costs: goal rate against fall rate over fall penalties (Eq. 1: 100)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", help="results folders, one per fall penalty, of the same blocks")
    p.add_argument("--plot", help="write the figure here (PNG)")
    args = p.parse_args(argv)
    try:
        rows = rates(args.folders)
    except FolderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("| table | planner | fall penalty | trials | goal % | fell % |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['table']} | {r['planner']} | {r['penalty']:g} | {r['trials']} | {100 * r['goal']:.0f} "
              f"| {100 * r['fell']:.0f} |")
    if args.plot:
        plot(rows, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
