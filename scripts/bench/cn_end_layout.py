"""Where the agents are at the end of each traced CN evaluation episode, by how they started.

Reads the `groups.csv` that `cos-grf eval --trace --out DIR` writes on a CN scenario and prints,
for each starting split over the nearest landmarks (as `splits.csv` names them), how the unsolved
episodes end (`episodes.csv` beside it says which were solved): the occupants of each landmark at
the last traced step (largest first; an agent occupies its nearest landmark within 0.1, the CN
rule) and, for the agents that occupy nothing, how far they are from their nearest landmark. This is what told us that the unsolved 3-1 starts end with two
agents holding one landmark, one the other, and the fourth hovering just outside the first.

    python3 scripts/bench/cn_end_layout.py DIR
"""

import collections
import csv
import math
import sys

OCCUPY_RADIUS = 0.1


def load(path):
    """Positions by episode, step, kind ("agent" or "landmark") and index."""
    episodes = collections.defaultdict(lambda: collections.defaultdict(lambda: {"agent": {}, "landmark": {}}))
    with open(path) as f:
        for row in csv.DictReader(f):
            episodes[int(row["episode"])][int(row["step"])][row["kind"]][int(row["index"])] = (
                float(row["x"]),
                float(row["y"]),
            )
    return episodes


def nearest(point, landmarks):
    return min(landmarks, key=lambda k: math.dist(point, landmarks[k]))


def split_name(counts, landmarks):
    return "-".join(str(c) for c in sorted((counts.get(k, 0) for k in landmarks), reverse=True))


def solved_episodes(path):
    with open(path) as f:
        return {int(row["episode"]) for row in csv.DictReader(f) if row["success"] == "true"}


def main(trace_dir):
    solved = solved_episodes(f"{trace_dir}/episodes.csv")
    starts = collections.Counter()
    layouts = collections.defaultdict(collections.Counter)
    idle_distances = collections.defaultdict(list)
    for episode, steps in load(f"{trace_dir}/groups.csv").items():
        first, last = steps[min(steps)], steps[max(steps)]
        landmarks = first["landmark"]
        split = split_name(collections.Counter(nearest(p, landmarks) for p in first["agent"].values()), landmarks)
        starts[split] += 1
        if episode in solved:
            continue
        occupants = collections.Counter()
        for p in last["agent"].values():
            k = nearest(p, landmarks)
            d = math.dist(p, landmarks[k])
            if d <= OCCUPY_RADIUS:
                occupants[k] += 1
            else:
                idle_distances[split].append(d)
        layouts[split][split_name(occupants, landmarks)] += 1
    for split in sorted(starts, key=lambda s: [-int(c) for c in s.split("-")]):
        ends = ", ".join(f"{layout} x{n}" for layout, n in layouts[split].most_common())
        idle = sorted(idle_distances[split])
        if idle:
            median = idle[len(idle) // 2]
            within = sum(d <= 0.25 for d in idle) / len(idle)
            idle_text = f"; agents on no landmark: {len(idle)}, median {median:.2f} from the nearest, {within:.0%} within 0.25"
        else:
            idle_text = ""
        unsolved = sum(layouts[split].values())
        print(f"start {split}: {unsolved} of {starts[split]} unsolved; their last step's occupants {ends or '-'}{idle_text}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: cn_end_layout.py DIR (written by cos-grf eval --trace --out DIR on a CN scenario)")
    main(sys.argv[1])
