#!/usr/bin/env python3
"""How pure each run's groups are in their labels, from its group_labels.csv (Markdown on stdout).

For each ARM=RUN_DIR: the purity (the share of agent-steps whose group's most common label is
theirs, as `purity` in group_labels.csv, recomputed from the counts so that files written
before that column existed are read too), the NMI the file records, and the NMI's ceiling for
these groups and labels (the NMI if every group held one label: sqrt(H(label) / H(group)) when
there are more groups than labels); and where the file has them, the NMI with the landmarks
named by y order, the within-episode NMI and its chance level (`nmi_within_chance`: each agent's labels given to a teammate).

Usage: group_purity.py ARM=RUN_DIR ...
"""

import collections
import csv
import math
import os
import sys

from group_table import print_markdown, rounded, seed_of


def entropy(counts):
    total = sum(counts)
    return -sum(c / total * math.log(c / total) for c in counts if c) if total else 0.0


def measure(arm, run):
    with open(os.path.join(run, "group_labels.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    by_group = collections.defaultdict(collections.Counter)
    for r in rows:
        by_group[r["group"]][r["label"]] += int(r["agent_steps"])
    total = sum(sum(c.values()) for c in by_group.values())
    majority = sum(max(c.values(), default=0) for c in by_group.values())
    per_label = collections.Counter()
    for c in by_group.values():
        per_label.update(c)
    h_group = entropy([sum(c.values()) for c in by_group.values()])
    h_label = entropy(list(per_label.values()))
    first = rows[0] if rows else None
    ceiling = math.sqrt(min(h_group, h_label) / max(h_group, h_label)) if h_group and h_label else 0.0
    return {
        "arm": arm,
        "seed": seed_of(run),
        "purity": round(majority / total, 3) if total else 1.0,
        "nmi": rounded(first, "nmi"),
        "nmi_by_y": rounded(first, "nmi_by_y"),
        "nmi_ceiling": round(ceiling, 3),
        "nmi_within": rounded(first, "nmi_within"),
        "nmi_within_chance": rounded(first, "nmi_within_chance"),
    }


def main(args):
    table = [measure(*a.split("=", 1)) for a in args]
    if not table:
        sys.exit(__doc__)
    print_markdown(table)


if __name__ == "__main__":
    main(sys.argv[1:])
