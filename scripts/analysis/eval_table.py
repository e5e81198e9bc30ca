#!/usr/bin/env python3
"""Per-evaluation table of a scenario's runs: the mean end step and the solved share of every
evaluation of every run, one row per evaluation step and one column per run, as Markdown (the
tables in results/cn/*/*/README.md).

    python3 scripts/analysis/eval_table.py RUNS/SCENARIO [--variants cos,mappo] [--greedy]

RUNS/SCENARIO holds VARIANT/seedS/eval.csv (what `cos-grf sweep` and `train` write). Steps are
rounded to the nearest 100k (an evaluation falls on the first update past its interval). Sampled
evaluations unless --greedy (runs with `eval_both` record both).
"""
import argparse
import csv
import os
import re


def step_name(step):
    return f"{step / 1e6:g}M" if step >= 1_000_000 else f"{step // 1000}k"


def runs(root, variants):
    for variant in variants or sorted(os.listdir(root)):
        folder = os.path.join(root, variant)
        if not os.path.isdir(folder):
            continue
        seeds = sorted(int(m.group(1)) for m in map(re.compile(r"seed(\d+)$").match, os.listdir(folder)) if m)
        for seed in seeds:
            path = os.path.join(folder, f"seed{seed}", "eval.csv")
            if os.path.exists(path):
                yield f"{variant} seed {seed}", path


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="RUNS/SCENARIO: the folder holding VARIANT/seedS/")
    parser.add_argument("--variants", help="comma-separated, in this order (default: every folder, sorted)")
    parser.add_argument("--greedy", action="store_true", help="the greedy evaluations instead of the sampled")
    args = parser.parse_args()
    variants = args.variants.split(",") if args.variants else None
    columns, cells = [], {}
    for name, path in runs(args.root, variants):
        columns.append(name)
        with open(path) as f:
            for row in csv.DictReader(f):
                if (row.get("greedy", "false") == "true") != args.greedy:
                    continue
                key = round(int(row["step"]) / 100_000) * 100_000
                solved = 100 * float(row["success_rate"])
                cells.setdefault(key, {})[name] = f"{float(row['end_step_mean']):.2f} ({solved:.0f}%)"
    if not columns:
        raise SystemExit(f"no VARIANT/seedS/eval.csv under {args.root}")
    print("| step | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for key in sorted(cells):
        print(f"| {step_name(key)} | " + " | ".join(cells[key].get(c, "-") for c in columns) + " |")


if __name__ == "__main__":
    main()
