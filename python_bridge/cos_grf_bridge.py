"""The Python side of cos-grf: the gfootball engine and nothing else.

The Rust binary embeds this file (src/python) and calls into it; everything it hands back is
plain data. Keep it thin: no learning, no bookkeeping.
"""

import importlib.metadata
import sys


def describe():
    """Facts about the embedded interpreter and the engine, for `cos-grf doctor`."""
    facts = {
        "executable": sys.executable,
        "version": sys.version.split()[0],
        "prefix": sys.prefix,
    }
    for package in ("numpy", "gym", "gfootball"):
        try:
            facts[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            facts[package] = "missing"
    try:
        import gfootball.env  # noqa: F401  (imports the compiled engine)

        facts["engine"] = "ok"
    except Exception as exc:  # reported, not raised: doctor prints it with the fix
        facts["engine"] = f"{type(exc).__name__}: {exc}"
    return facts


class Engine:
    """One gfootball environment: simple115v2 observations, one reward per controlled player.

    Seeding: gfootball draws a fresh engine seed from Python's global `random` at every reset
    unless `game_engine_random_seed` is set in its config, and fixes `reverse_team_processing`
    (the order in which the engine processes the teams) for the environment's lifetime from the
    parity of the first seed it drew. Setting both before each reset, the second from the seed's
    parity as gfootball itself does, makes an episode a function of the seed the caller passes
    (and of the actions), whichever process or batch the environment lives in.
    """

    def __init__(self, scenario, players, representation, rewards, dump_dir=None):
        import gfootball.env as football

        options = {}
        if dump_dir:
            options = dict(write_full_episode_dumps=True, write_goal_dumps=True, logdir=dump_dir)
        self._env = football.create_environment(
            env_name=scenario,
            representation=representation,
            rewards=rewards,
            number_of_left_players_agent_controls=players,
            render=False,
            **options,
        )
        self._config = self._env.unwrapped._config
        self.players = players

    def reset(self, seed):
        """Starts an episode from engine seed `seed`; returns obs, float32 (players, 115)."""
        self._config._values["game_engine_random_seed"] = int(seed)
        self._config._values["reverse_team_processing"] = bool(seed % 2)
        return _float32(self._env.reset(), (self.players, -1))

    def step(self, actions):
        """One step: (obs float32 (players, 115), reward float32 (players,), done, score_reward)."""
        obs, reward, done, info = self._env.step(actions)
        return (
            _float32(obs, (self.players, -1)),
            _float32(reward, (self.players,)),
            bool(done),
            float(info["score_reward"]),
        )


def _float32(array, shape):
    """C-contiguous float32 of `shape` (one controlled player gets no leading axis otherwise)."""
    import numpy as np

    return np.ascontiguousarray(np.reshape(array, shape), dtype=np.float32)
