"""Peers of the native CN environment, timed the way `cos-grf bench cn` times its own.

Run by `cos-grf bench cn --peers .venv-bench/bin/python` (the script arrives on stdin); prints one
CSV row per (peer, agents, batch). Every peer gets the CN shape of cos-grf: 2n agents, n
landmarks, no agent-agent collisions, 25-step episodes, random actions drawn in advance, one
thread. Each peer keeps its own reward and observation code.

- mpe2 `simple_spread_v3` (the maintained particle world): one Python environment per
  instance, so a batch of B is B instances stepped in turn.
- VMAS `simple_spread` on CPU: natively batched in PyTorch.
"""

import argparse
import csv
import sys
import time

import numpy as np

POOL = 16  # distinct random action sets, cycled, so drawing them is not timed


def timed(step, seconds):
    """Calls step() for a tenth of `seconds` (warm-up), then for `seconds`; steps per second."""
    for duration, keep in ((seconds / 10, False), (seconds, True)):
        start, calls = time.perf_counter(), 0
        while time.perf_counter() - start < duration:
            step()
            calls += 1
        if keep:
            return calls / (time.perf_counter() - start)


def mpe2_rate(agents, batch, continuous, seconds):
    from mpe2 import simple_spread_v3

    envs = []
    for i in range(batch):
        env = simple_spread_v3.parallel_env(N=agents, max_cycles=25, continuous_actions=continuous)
        world = env.unwrapped.world
        world.landmarks = world.landmarks[: agents // 2]  # n landmarks for 2n agents, as in CN
        for agent in world.agents:
            agent.collide = False  # CN has no agent-agent collisions
        env.reset(seed=i)
        envs.append(env)
    names = envs[0].possible_agents
    rng = np.random.default_rng(0)
    if continuous:
        pool = [{a: rng.uniform(0, 1, 5).astype(np.float32) for a in names} for _ in range(POOL)]
    else:
        pool = [{a: int(rng.integers(5)) for a in names} for _ in range(POOL)]
    state = {"k": 0}

    def step():
        actions = pool[state["k"] % POOL]
        state["k"] += 1
        for env in envs:
            _, _, terminations, truncations, _ = env.step(actions)
            if not env.agents or any(truncations.values()) or any(terminations.values()):
                env.reset()

    return timed(step, seconds) * batch


def vmas_rate(agents, batch, continuous, seconds):
    import torch
    import vmas
    from vmas.scenarios.mpe.simple_spread import Scenario
    from vmas.simulator.core import Agent, Landmark, Sphere, World

    class CnShapedSpread(Scenario):
        """VMAS's simple_spread with n landmarks for 2n agents and no collisions."""

        def make_world(self, batch_dim, device, **kwargs):
            n_agents = kwargs.pop("n_agents")
            self.obs_agents = True
            world = World(batch_dim=batch_dim, device=device)
            for i in range(n_agents):
                world.add_agent(Agent(name=f"agent_{i}", collide=False, shape=Sphere(radius=0.15)))
            for i in range(n_agents // 2):
                world.add_landmark(Landmark(name=f"landmark {i}", collide=False))
            return world

    env = vmas.make_env(
        CnShapedSpread(), num_envs=batch, device="cpu", continuous_actions=continuous, max_steps=25,
        seed=0, n_agents=agents,
    )
    env.reset()
    gen = torch.Generator().manual_seed(0)
    if continuous:
        pool = [[torch.rand(batch, 2, generator=gen) * 2 - 1 for _ in range(agents)] for _ in range(POOL)]
    else:
        pool = [[torch.randint(0, 5, (batch,), generator=gen) for _ in range(agents)] for _ in range(POOL)]
    state = {"k": 0, "t": 0}

    def step():
        actions = pool[state["k"] % POOL]
        state["k"] += 1
        _, _, dones, _ = env.step([a.clone() for a in actions])
        state["t"] += 1
        if state["t"] == 25:  # every episode lasts 25 steps: the whole batch ends together
            assert bool(dones.all())
            env.reset()
            state["t"] = 0

    return timed(step, seconds) * batch, torch.__version__


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--agents", required=True)
    parser.add_argument("--batches", required=True)
    parser.add_argument("--actions", choices=["discrete", "continuous"], default="discrete")
    parser.add_argument("--seconds", type=float, default=1.0)
    args = parser.parse_args()
    import importlib.metadata as md
    import torch

    torch.set_num_threads(1)
    continuous = args.actions == "continuous"
    out = csv.writer(sys.stdout)
    out.writerow(["implementation", "agents", "batch", "env_steps_per_s", "agent_steps_per_s", "note"])
    for agents in map(int, args.agents.split(",")):
        for batch in map(int, args.batches.split(",")):
            rate = mpe2_rate(agents, batch, continuous, args.seconds)
            note = f"mpe2 {md.version('mpe2')}, one Python env per batch entry stepped in turn, 1 thread"
            out.writerow(["mpe2", agents, batch, f"{rate:.1f}", f"{rate * agents:.1f}", note])
            print(f"mpe2     agents {agents:>2} batch {batch:>4}: {rate:>12.0f} env steps/s", file=sys.stderr)
            rate, torch_version = vmas_rate(agents, batch, continuous, args.seconds)
            note = f"vmas {md.version('vmas')} on CPU, torch {torch_version}, 1 thread"
            out.writerow(["vmas", agents, batch, f"{rate:.1f}", f"{rate * agents:.1f}", note])
            print(f"vmas     agents {agents:>2} batch {batch:>4}: {rate:>12.0f} env steps/s", file=sys.stderr)
            sys.stdout.flush()


if __name__ == "__main__":
    main()
