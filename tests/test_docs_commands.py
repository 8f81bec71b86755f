"""Every `evaluate.py run ... --out docs/X` command on the docs pages and the README is accepted by
its committed folder: parsed as the command line parses it and checked as `evaluate.py run`
checks it before it runs (`npdpw.experiment.prepare_sweep`, which only reads), so a change of a
preset or a default that would refuse a committed folder's own command fails here, as a dead link
fails the link test. Nothing is simulated or written."""

from __future__ import annotations

import glob
import os
import re
import shlex

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def commands() -> list[tuple[str, str]]:
    """(page, command) of each `python evaluate.py run ...` that writes a folder under docs/ that exists."""
    out = []
    for page in sorted(glob.glob(os.path.join(ROOT, "docs", "*.md"))) + [os.path.join(ROOT, "README.md")]:
        text = open(page).read()
        # an inline code span, which may wrap across the paragraph's lines, ends at its backtick; a
        # line of a code block ends at the line's end, unless a backslash continues it (a block may
        # hold several commands, one a line)
        found = [(m.start(), m.group(1)) for m in re.finditer(r"`python evaluate\.py run\b([^`]*)`", text)]
        found += [(m.start(), m.group(1)) for m in
                  re.finditer(r"^[ \t]{4,}python evaluate\.py run\b((?:[^\n]*\\\n)*[^\n]*)", text, re.M)]
        for _, cmd in sorted(found):
            cmd = re.sub(r"\\\s*\n", " ", cmd)
            cmd = " ".join(cmd.split())
            out_m = re.search(r"--out (docs/[\w./-]+)", cmd)
            if out_m and os.path.isdir(os.path.join(ROOT, out_m.group(1))):
                out.append((os.path.relpath(page, ROOT), cmd))
    return out


COMMANDS = commands()


def test_the_pages_have_folder_commands():
    assert len(COMMANDS) >= 50  # 55 on 2026-12-25


@pytest.fixture(scope="module")
def check():
    import functools

    import evaluate
    from npdpw import experiment, pushing

    # every command of a checkpoint reads the same models: load each run once (read-only)
    load = functools.lru_cache(maxsize=None)(pushing.load_models)
    patch = pytest.MonkeyPatch()
    patch.setattr(pushing, "load_models", load)

    def run(cmd: str):
        args = evaluate.build_parser("run").parse_args(["run", *shlex.split(cmd)])
        if args.preset is None:
            args.preset = "shapes" if args.object else "quick"
        user_object = evaluate._object_file(args.object) if args.object else None
        cfg = experiment.preset(args.preset, tables=args.maps, planners=args.planners, budgets=args.budgets,
                                budget_unit=args.budget_unit, trials=args.trials, seed=args.seed,
                                max_steps=args.max_steps, engine=args.engine, checkpoint=args.checkpoint,
                                search=dict(args.search) if args.search else None, fall_test=args.fall_test,
                                fall_penalty=args.fall_penalty, user_object=user_object)
        experiment.prepare_sweep(cfg, args.out, preset=args.preset)

    cwd = os.getcwd()
    os.chdir(ROOT)
    yield run
    os.chdir(cwd)
    patch.undo()


@pytest.mark.parametrize("page,cmd", COMMANDS, ids=[f"{p}:{c.split('--out ')[-1].split()[0]}" for p, c in COMMANDS])
def test_a_committed_folders_command_is_accepted_by_its_folder(check, page, cmd):
    check(cmd)
