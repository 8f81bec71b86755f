"""Rewrite the summaries of committed results folders from their records, with today's statistics.

    python benchmarks/resummarize.py docs            # every results folder under docs/
    python benchmarks/resummarize.py docs/paper_1s_seed0 --figures

For each folder (a directory with config.json and results.jsonl): summary.md, summary.csv and
paired.csv from the records (`npdpw.experiment.summarize`, `paired_differences`,
`claim_verdicts`: the intervals and tests of the code as it is now); report.md again where the
folder has one; with ``--figures`` also results.png, paired.png and sims.png (time budgets) where
they can be drawn. The records are only read, never rewritten, and no trial runs.
"""

from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def folders(paths: list[str]) -> list[str]:
    out = []
    for p in paths:
        if not os.path.isdir(p):
            raise SystemExit(f"resummarize: {p} is not a directory")
        for d, _, files in os.walk(p):
            if "config.json" in files and "results.jsonl" in files:
                out.append(d)
    return sorted(out)


def resummarize(path: str, figures: bool) -> str:
    from npdpw import experiment as ex
    from npdpw.analysis import report

    if os.path.exists(os.path.join(path, "report.md")):
        report.write_report(path, figures=False)  # the summaries and report.md
        if not figures:
            return path
    doc = ex.read_config(path)
    cfg = ex.ExperimentConfig.from_dict(doc["experiment"])
    records = list(ex.latest_by_trial(ex.read_records(path)).values())
    rows = ex.summarize(records, cfg)
    paired = ex.paired_differences(records, cfg)
    if not os.path.exists(os.path.join(path, "report.md")):
        ex.write_summary(path, rows, paired, ex.claim_verdicts(records, cfg, paired=paired))
    if figures:
        report.plot_results(rows, os.path.join(path, "results.png"), records)
        report.plot_paired(paired, os.path.join(path, "paired.png"))
        report.plot_sims(records, os.path.join(path, "sims.png"))
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("paths", nargs="+", help="results folders, or folders to search for them")
    p.add_argument("--figures", action="store_true", help="also redraw results.png, paired.png and sims.png")
    args = p.parse_args(argv)
    todo = folders(args.paths)
    if not todo:
        print("resummarize: no results folders found", file=sys.stderr)
        return 2
    from tqdm import tqdm

    for d in tqdm(todo, unit="folder", file=sys.stderr):
        resummarize(d, args.figures)
    print(f"rewrote the summaries of {len(todo)} folders")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
