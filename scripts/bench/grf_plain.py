"""The peer of `cos-grf bench grf`: the same gfootball scenario stepped with random actions in a
plain Python loop (no Rust, no bridge). Prints one line: the steps and the seconds measured.

usage: python grf_plain.py ENGINE_SCENARIO PLAYERS WARMUP_S SECONDS
"""

import random
import sys
import time

import gfootball.env as football

scenario, players, warmup, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
env = football.create_environment(
    env_name=scenario,
    representation="simple115v2",
    rewards="scoring,checkpoints",
    number_of_left_players_agent_controls=players,
    render=False,
)
rng = random.Random(0)
env.reset()


def run(duration):
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < duration:
        _, _, done, _ = env.step([rng.randrange(19) for _ in range(players)])
        steps += 1
        if done:
            env.reset()
    return steps, time.perf_counter() - start


run(warmup)
steps, elapsed = run(seconds)
print(steps, elapsed, flush=True)
