#!/usr/bin/env python3
"""The groups of CoS runs as one table (Markdown on stdout, CSV with --csv FILE).

For each run folder given (ARM=RUN_DIR, the arm's name first): the step after which the
codebook's perplexity stays below 1.1 (its collapse, '-' if never), the perplexity, the share of
env-steps all in one group and the share of an agent's steps that keep its group (means over
the last 20 updates of train.csv), the final evaluation's end step and solved share (eval.csv),
the NMI of group and destination over all agent-steps and within episodes (group_labels.csv, as
`cos-grf eval --trace` or the run's end writes it) and, when RUN_DIR/shuffled/summary.csv exists
(`cos-grf eval --checkpoint RUN_DIR --groups shuffle --out RUN_DIR/shuffled`), what shuffling
the groups cost in end steps and the mean KL it caused.

Usage: group_table.py [--csv FILE] ARM=RUN_DIR ...
"""

import csv
import os
import sys


def rows(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def number(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def measure(arm, run):
    train = rows(os.path.join(run, "train.csv"))
    evals = rows(os.path.join(run, "eval.csv"))
    labels = rows(os.path.join(run, "group_labels.csv"))
    first = labels[0] if labels else None
    shuffled = rows(os.path.join(run, "shuffled", "summary.csv"))
    episodes = rows(os.path.join(run, "shuffled", "episodes.csv"))
    perplexity = [number(r["codebook_perplexity"]) for r in train]
    collapse = "-"
    for i in range(len(perplexity) - 10):
        if all(p < 1.1 for p in perplexity[i:]):
            collapse = train[i]["step"]
            break
    last = train[-20:]
    mean = lambda key: sum(number(r[key]) for r in last) / max(len(last), 1)
    end = number(evals[-1]["end_step_mean"]) if evals else float("nan")
    cost = number(shuffled[0]["end_step_mean"]) - end if shuffled else float("nan")
    kls = [number(e["group_kl"]) for e in episodes if e.get("group_kl")]
    return {
        "arm": arm,
        "seed": seed_of(run),
        "step": train[-1]["step"] if train else "",
        "collapse_step": collapse,
        "perplexity_last20": round(mean("codebook_perplexity"), 2),
        "one_group_share_last20": round(mean("one_group_share"), 3),
        "group_keep_rate_last20": round(mean("group_keep_rate"), 3),
        "end_step": round(end, 2),
        "solved": round(number(evals[-1]["success_rate"]), 2) if evals else "",
        "nmi": rounded(first, "nmi"),
        "nmi_by_y": rounded(first, "nmi_by_y"),
        "nmi_within": rounded(first, "nmi_within"),
        "nmi_within_chance": rounded(first, "nmi_within_chance"),
        "shuffle_cost": round(cost, 2) if shuffled else "",
        "shuffle_kl": round(sum(kls) / len(kls), 3) if kls else "",
    }


def seed_of(run):
    """The seed of a run folder named `.../seedN`."""
    return run.rstrip("/").rsplit("seed", 1)[-1]


def rounded(row, key):
    """row[key] to 3 decimals, or "" where the file has no such column (older group_labels.csv)."""
    return round(number(row[key]), 3) if row and row.get(key) else ""


def print_markdown(table):
    """Rows of one shape (dicts with the same keys) as a Markdown table on stdout."""
    keys = list(table[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for row in table:
        print("| " + " | ".join(str(row[k]) for k in keys) + " |")


def main(args):
    out = None
    if args[:1] == ["--csv"]:
        out, args = args[1], args[2:]
    table = [measure(*a.split("=", 1)) for a in args]
    if not table:
        sys.exit(__doc__)
    print_markdown(table)
    keys = list(table[0])
    if out:
        with open(out, "w", newline="") as f:
            writer = csv.DictWriter(f, keys)
            writer.writeheader()
            writer.writerows(table)


if __name__ == "__main__":
    main(sys.argv[1:])
