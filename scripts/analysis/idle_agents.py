#!/usr/bin/env python3
"""Where the CN agents that occupy no landmark are when an unsolved episode ends.

Reads a `cos-grf eval --checkpoint RUN --trace --out DIR` folder (its groups.csv and
episodes.csv). For every unsolved episode, at its last step, each agent farther than the
occupation radius (0.1) from its nearest landmark is counted by how many agents occupy that
landmark (0: empty, 1: single, 2: double, 3+: crowded), with the median of their distances.
Near an empty or single landmark such an agent forgoes an immediate +3 or +7 a step by staying
out; near a double one it keeps a third agent from crowding it. Each class also says how many
of its agents are in a crowd: three or more agents within twice the radius of that landmark,
jostling at its edge (an "empty" landmark with three agents at 0.11-0.13 around it is a crowd
that pushes itself out, not an agent that stops short).

usage: python3 scripts/analysis/idle_agents.py TRACE_DIR [TRACE_DIR ...]
"""
import collections
import csv
import math
import sys

RADIUS = 0.1  # src/env/cn/rules.rs, OCCUPY_RADIUS
CROWD = 3  # agents within 2 * RADIUS of a landmark that make a crowd around it


def last_positions(trace):
    """{episode: (agents, landmarks)} at each episode's last step."""
    last = {}
    for r in csv.DictReader(open(f"{trace}/groups.csv")):
        e, step = int(r["episode"]), int(r["step"])
        if e not in last or step > last[e][0]:
            last[e] = (step, [], [])
        if step == last[e][0]:
            (last[e][1] if r["kind"] == "agent" else last[e][2]).append((float(r["x"]), float(r["y"])))
    return {e: (agents, landmarks) for e, (_, agents, landmarks) in last.items()}


def main(traces):
    for trace in traces:
        solved = {int(r["episode"]): r["success"] == "true" for r in csv.DictReader(open(f"{trace}/episodes.csv"))}
        idle = collections.defaultdict(list)
        unsolved = 0
        for e, (agents, landmarks) in last_positions(trace).items():
            if solved[e]:
                continue
            unsolved += 1
            near = [min(range(len(landmarks)), key=lambda j: math.dist(a, landmarks[j])) for a in agents]
            inside = [math.dist(a, landmarks[j]) <= RADIUS for a, j in zip(agents, near)]
            occupants = collections.Counter(j for j, i in zip(near, inside) if i)
            around = [sum(math.dist(b, landmarks[j]) <= 2 * RADIUS for b in agents) for j in range(len(landmarks))]
            for a, j, i in zip(agents, near, inside):
                if not i:
                    idle[min(occupants[j], 3)].append((math.dist(a, landmarks[j]), around[j] >= CROWD))
        total = sum(len(d) for d in idle.values())
        print(f"{trace}: {unsolved} unsolved episodes, {total} agents on no landmark at their end")
        for k, name in enumerate(["empty", "single", "double", "crowded (3+)"]):
            d = sorted(x for x, _ in idle[k])
            crowded = sum(c for _, c in idle[k])
            if d:
                print(
                    f"  nearest landmark {name}: {len(d)} ({len(d) / total:.0%}), median distance {d[len(d) // 2]:.3f},"
                    f" in a crowd of {CROWD}+ within {2 * RADIUS:g}: {crowded} ({crowded / len(d):.0%})"
                )


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__.strip())
        sys.exit(0 if len(sys.argv) > 1 else 2)
    main(sys.argv[1:])
