"""What many engines in one process cost: one plain Python loop (no Rust, no bridge) stepping K
gfootball engines of one scenario in turn with random actions, as a worker of K environments does,
against the same loop over one engine (`grf_plain.py`, the peer of `cos-grf bench grf`). For each
K it prints the env steps/s, the mean time of a step and of a reset, and the share of the time
spent in resets.

usage: python grf_engines.py ENGINE_SCENARIO PLAYERS K[,K...] [SECONDS]
e.g.   .venv/bin/python scripts/bench/grf_engines.py academy_3_vs_1_with_keeper 3 1,4,16,1 30

Run two at once to see the machine as two workers see it (the engines share the L3 cache).
"""

import random
import sys
import time

import gfootball.env as football

scenario, players = sys.argv[1], int(sys.argv[2])
counts = [int(k) for k in sys.argv[3].split(",")]
seconds = float(sys.argv[4]) if len(sys.argv) > 4 else 30.0


def make():
    return football.create_environment(
        env_name=scenario,
        representation="simple115v2",
        rewards="scoring,checkpoints",
        number_of_left_players_agent_controls=players,
        render=False,
    )


def run(engines, duration, rng):
    """Steps the engines in turn for `duration` seconds: (steps, seconds, step time, resets, reset time)."""
    steps = resets = 0
    step_s = reset_s = 0.0
    start = time.perf_counter()
    while time.perf_counter() - start < duration:
        env = engines[steps % len(engines)]
        a = time.perf_counter()
        _, _, done, _ = env.step([rng.randrange(19) for _ in range(players)])
        b = time.perf_counter()
        step_s += b - a
        steps += 1
        if done:
            env.reset()
            reset_s += time.perf_counter() - b
            resets += 1
    return steps, time.perf_counter() - start, step_s, resets, reset_s


rng = random.Random(0)
for k in counts:
    engines = [make() for _ in range(k)]
    for env in engines:
        env.reset()
    run(engines, min(5.0, seconds / 4), rng)  # warm-up: every engine past its first episode start
    steps, wall, step_s, resets, reset_s = run(engines, seconds, rng)
    print(
        f"engines {k:3d}: {steps / wall:7.1f} env steps/s, step {step_s / steps * 1e3:5.2f} ms, "
        f"reset {reset_s / max(resets, 1) * 1e3:5.1f} ms ({resets} resets, {reset_s / wall:.1%} of the time)",
        flush=True,
    )
    for env in engines:
        env.close()
