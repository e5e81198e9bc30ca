#!/usr/bin/env python3
"""The per-update group measures of CoS runs as one CSV on stdout (`groups_per_update.csv`).

For each ARM=RUN_DIR: one row per update of RUN_DIR/train.csv with the arm, the seed (from the
folder's `seedN` name) and the columns that say what the codebook does: its perplexity, the
share of env-steps whose agents are all in one group, the share of an agent's steps that keep
its group, the spread of z_e, the smallest gap between entries and the dead-entry restarts.
--no-header leaves out the header line, to append to a file that has one.

Usage: groups_per_update.py [--no-header] ARM=RUN_DIR ...
"""

import csv
import os
import sys

from group_table import rows, seed_of

COLUMNS = ["codebook_perplexity", "one_group_share", "group_keep_rate", "z_spread", "entry_gap_min", "vq_restarts"]


def short(text):
    """Four significant digits, as the committed tables hold them."""
    try:
        value = float(text)
    except ValueError:
        return text
    return str(int(value)) if value == int(value) and abs(value) >= 1 else f"{value:.4g}"


def main(args):
    header = True
    if args[:1] == ["--no-header"]:
        header, args = False, args[1:]
    if not args:
        sys.exit(__doc__)
    out = csv.writer(sys.stdout, lineterminator="\n")
    if header:
        out.writerow(["arm", "seed", "step"] + COLUMNS)
    for arg in args:
        arm, run = arg.split("=", 1)
        seed = seed_of(run)
        for r in rows(os.path.join(run, "train.csv")):
            out.writerow([arm, seed, r["step"]] + [short(r[c]) for c in COLUMNS])


if __name__ == "__main__":
    main(sys.argv[1:])
