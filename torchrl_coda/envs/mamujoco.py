"""MaMuJoCo (Gymnasium-Robotics ``mamujoco_v1``) as a TorchRL environment (DESIGN §7).

``make_mamujoco_env`` builds::

    mamujoco_v1.parallel_env(scenario, agent_conf, ...)
      -> PadObservationWrapper      (one observation size for all agents, e.g. HalfCheetah "6x1")
      -> ConsistentInfoWrapper      (same info keys at reset and step)
      -> EpisodeSeedWrapper         (optional: seed every reset from a counter, for resumable runs)
      -> PettingZooWrapper(return_state=True, group_map={"agent": [...]})
      -> TransformedEnv(InitTracker, DoubleToFloat, RewardSum)

Key layout (``torchrl_coda.data.keys``)::

    state                      [S]       float32 (global state, ``env.state()``)
    ("agent", "observation")   [N, O]    float32
    ("agent", "action")        [N, A]    in [-1, 1]
    ("agent", "info", k)       [N]       numeric info entries (reward components, positions, ...)
    ("agent", "episode_reward") [N, 1]   running episode return (``RewardSum``)
    ("next", "agent", "reward") [N, 1]   team reward, identical for all agents
    ("next", "done" | "terminated" | "truncated") [1] and the per-agent copies [N, 1]
    is_init                    [1]       bool, True on the first step of an episode (``InitTracker``)

``"is_init"`` (TorchRL's ``InitTracker``, first in the transform chain, as in TorchRL's recurrent
examples) is what recurrent policies read to start a new episode: the reset step carries ``True``, every
later step ``False`` (the env writes ``("next", "is_init")`` False and ``step_mdp`` moves it to the root).
A :class:`~torchrl_coda.modules.GRUActor` stepping through an episode also needs its hidden state carried:
``env.append_transform(actor.make_tensordict_primer())``; without it the actor raises at the second step
instead of silently restarting its GRU. ``is_init`` is bookkeeping, not data: the vault writer
(``transitions_to_leaves``) ignores it.

Agents of one partition may see observations of different sizes (HalfCheetah ``"6x1"``: 9, 9, 8, 9, 9, 8);
TorchRL's one-group ``[N, O]`` layout needs one size, so shorter observations are padded with trailing
zeros to the largest (``PadObservationWrapper``). Partitions with one size (``"2x3"``, ``"4x2"``) are
unchanged.

The time limit (``max_steps``, Gymnasium's ``max_episode_steps``, 1000 by default) ends an episode with
``truncated=True, terminated=False``; ``terminated`` is only set by the task itself (e.g. an unhealthy Ant).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from pettingzoo.utils import BaseParallelWrapper
from tensordict import TensorDict
from torchrl.envs import Compose, DoubleToFloat, InitTracker, PettingZooWrapper, RewardSum, TransformedEnv

from torchrl_coda.data.keys import GROUP

__all__ = [
    "MaMuJoCoConfig",
    "ConsistentInfoWrapper",
    "EpisodeSeedWrapper",
    "PadObservationWrapper",
    "make_mamujoco_env",
    "SCENARIOS",
]

#: Named scenarios of the paper: name -> (scenario, agent_conf).
SCENARIOS: dict[str, tuple[str, str]] = {
    "2halfcheetah": ("HalfCheetah", "2x3"),
    "4ant": ("Ant", "4x2"),
}


@dataclass
class MaMuJoCoConfig:
    """Settings of a MaMuJoCo environment.

    Args:
        scenario: Gymnasium MuJoCo task name, e.g. ``"HalfCheetah"`` or ``"Ant"``.
        agent_conf: agent partition, e.g. ``"2x3"`` (2HalfCheetah) or ``"4x2"`` (4Ant).
        agent_obsk: observation depth k of each agent (MaMuJoCo default 1).
        max_steps: time limit in env steps (``None``: the task default, 1000). Ends with ``truncated``.
        seed: seed of the first reset (``None``: unseeded).
        device: TorchRL device of the output tensordicts.
        episode_seeds: if ``True``, every reset without an explicit seed uses ``seed + k`` for the
            k-th reset, so a run can be resumed at an episode boundary (see ``EpisodeSeedWrapper``).
        env_kwargs: further keyword arguments for ``mamujoco_v1.parallel_env``.
    """

    scenario: str = "HalfCheetah"
    agent_conf: str = "2x3"
    agent_obsk: int = 1
    max_steps: int | None = None
    seed: int | None = None
    device: str = "cpu"
    episode_seeds: bool = False
    env_kwargs: dict[str, Any] = field(default_factory=dict)


def _is_numeric_scalar(value: Any) -> bool:
    arr = np.asarray(value)
    return arr.shape == () and (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_)


class PadObservationWrapper(BaseParallelWrapper):
    """Pads every agent's observation with trailing zeros to the largest observation size.

    MaMuJoCo partitions such as HalfCheetah ``"6x1"`` give agents observations of different sizes
    (9, 9, 8, 9, 9, 8), which TorchRL's ``PettingZooWrapper`` cannot stack into one ``[N, O]`` group
    (its reset fails on the heterogeneous ``observation``). Agent ``i``'s observation ``o_i`` of size
    ``O_i`` becomes ``[o_i, 0, ..., 0]`` of size ``O = max_i O_i``; its space is the same ``Box``
    widened with the space's own extreme bounds on the padded entries. With one size for all agents
    it changes nothing.

    Args:
        env: a PettingZoo ``ParallelEnv`` with 1-D ``Box`` observation spaces.
    """

    def __init__(self, env):
        super().__init__(env)
        from gymnasium.spaces import Box

        self._spaces = {}
        sizes = {a: int(np.prod(env.observation_space(a).shape)) for a in env.possible_agents}
        self.obs_dim = max(sizes.values())
        for agent, size in sizes.items():
            space = env.observation_space(agent)
            if len(space.shape) != 1:
                raise ValueError(f"PadObservationWrapper needs 1-D observations, agent {agent!r} has {space.shape}")
            pad = self.obs_dim - size
            if pad == 0:
                self._spaces[agent] = space
                continue
            # the padded entries get the space's widest bounds (MaMuJoCo's are all infinite), so every
            # agent's space keeps one kind (TorchRL cannot stack a bounded spec with an unbounded one)
            low = np.concatenate([space.low, np.full(pad, space.low.min(), space.dtype)])
            high = np.concatenate([space.high, np.full(pad, space.high.max(), space.dtype)])
            self._spaces[agent] = Box(low=low, high=high, dtype=space.dtype)
        self.padded = any(s < self.obs_dim for s in sizes.values())

    def observation_space(self, agent):
        return self._spaces[agent]

    def _pad(self, obs: dict) -> dict:
        if not self.padded:
            return obs
        out = {}
        for agent, o in obs.items():
            o = np.asarray(o)
            pad = self.obs_dim - o.shape[-1]
            out[agent] = np.concatenate([o, np.zeros(pad, o.dtype)]) if pad else o
        return out

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._pad(obs), infos

    def step(self, actions):
        obs, rew, term, trunc, infos = self.env.step(actions)
        return self._pad(obs), rew, term, trunc, infos

    def state(self):
        return self.env.state()


class ConsistentInfoWrapper(BaseParallelWrapper):
    """Gives every agent the same numeric info keys at reset and at step.

    MaMuJoCo returns fewer info entries at reset (e.g. ``x_position``) than at step (``x_velocity``,
    ``reward_forward``, ``reward_ctrl``, ...), which makes TorchRL's ``PettingZooWrapper`` build its info
    spec from the reset keys and then fail on the step keys. This wrapper fixes the key set to the union of
    the numeric scalar entries seen at a reset and the following step (probed once, on the first reset,
    with a zero action, after which the env is reset again with the same seed so the probe leaves no
    trace); missing entries are filled with ``0.0`` and non-numeric ones are dropped.

    Args:
        env: a PettingZoo ``ParallelEnv``.
        info_keys: the key set to use; ``None`` probes it as described above.
    """

    def __init__(self, env, info_keys: Sequence[str] | None = None):
        super().__init__(env)
        self.info_keys: tuple[str, ...] | None = tuple(info_keys) if info_keys is not None else None

    def _probe_keys(self, seed, options) -> None:
        _, infos = self.env.reset(seed=seed, options=options)
        keys = {k for info in infos.values() for k, v in info.items() if _is_numeric_scalar(v)}
        zero = {a: np.zeros(self.env.action_space(a).shape, self.env.action_space(a).dtype)
                for a in self.env.agents}
        _, _, _, _, infos = self.env.step(zero)
        keys |= {k for info in infos.values() for k, v in info.items() if _is_numeric_scalar(v)}
        self.info_keys = tuple(sorted(keys))

    def _fix(self, infos: dict[str, dict]) -> dict[str, dict]:
        return {
            agent: {k: float(infos.get(agent, {}).get(k, 0.0)) for k in self.info_keys}
            for agent in self.possible_agents
            if agent in infos or agent in self.env.agents
        }

    def reset(self, seed=None, options=None):
        if self.info_keys is None:
            self._probe_keys(seed, options)
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, self._fix(infos)

    def step(self, actions):
        obs, rew, term, trunc, infos = self.env.step(actions)
        return obs, rew, term, trunc, self._fix(infos)

    def state(self):
        return self.env.state()


class EpisodeSeedWrapper(BaseParallelWrapper):
    """Seeds every reset from a counter: the k-th reset without a seed uses ``base_seed + k``.

    An explicit ``reset(seed=s)`` sets ``base_seed = s`` and the counter to 0 (that reset uses ``s``).
    With the counter saved in a checkpoint (``episode``), a run can be resumed at an episode boundary and
    reproduce the uninterrupted run exactly. Unseeded (``base_seed is None``) it is a no-op.

    Args:
        env: a PettingZoo ``ParallelEnv``.
        base_seed: the seed of reset 0.
    """

    def __init__(self, env, base_seed: int | None = None):
        super().__init__(env)
        self.base_seed = base_seed
        self.episode = 0

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.base_seed, self.episode = int(seed), 0
        use = None if self.base_seed is None else self.base_seed + self.episode
        self.episode += 1
        return self.env.reset(seed=use, options=options)

    def step(self, actions):
        return self.env.step(actions)

    def state(self):
        return self.env.state()


def _make_parallel_env(config: MaMuJoCoConfig):
    from gymnasium_robotics import mamujoco_v1  # optional dependency (extra "mamujoco")

    kwargs = dict(config.env_kwargs)
    if config.max_steps is not None:
        kwargs["max_episode_steps"] = int(config.max_steps)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = mamujoco_v1.parallel_env(
            config.scenario, config.agent_conf, agent_obsk=config.agent_obsk, **kwargs
        )
    env = ConsistentInfoWrapper(PadObservationWrapper(env))
    if config.episode_seeds:
        env = EpisodeSeedWrapper(env, base_seed=config.seed)
    return env


class _PettingZooWrapper(PettingZooWrapper):
    """TorchRL's ``PettingZooWrapper`` specialised to MaMuJoCo's fixed team.

    * ``agents`` and ``state()`` are forwarded to the PettingZoo env. The wrapper reads both on every
      step; neither is an attribute of the wrapper, so each went through ``EnvBase.__getattr__``, which
      lists the class's attributes (``dir``) twice before forwarding.
    * ``_step`` builds the step's output directly when the env is what MaMuJoCo always is: parallel, one
      group, no action masks, no dead-agent mask. TorchRL's general ``_step`` clones a zeroed output,
      deep-copies the observation and info dicts (for action masks), indexes the observation spec once
      per agent and fills every agent's reward, done flags and info entries one ``torch.tensor`` at a
      time; here each field is one stacked tensor. The output is the same TensorDict, field for field
      (``tests/test_mamujoco_env.py`` steps both side by side); any other configuration runs TorchRL's.
    """

    @property
    def agents(self):
        return self._env.agents

    def state(self):
        return self._env.state()

    def _init_env(self) -> None:
        super()._init_env()  # (it completes the specs: info entries, action masks, the state)
        self._team = None
        if not self.parallel or self.use_mask or len(self.group_map) != 1:
            return
        (group, names), = self.group_map.items()
        zero = self.cached_step_output_zero
        info = zero.get((group, "info"), None)
        flat_info = info is None or all(isinstance(v, torch.Tensor) and v.shape == (len(names),) for v in info.values())
        if self.has_action_mask[group] or not flat_info:  # (one scalar per agent per info entry, as MaMuJoCo's)
            return
        self._team = {"group": group, "names": list(names),
                      "obs_dtype": self.observation_spec[group, "observation"].dtype,
                      "info": None if info is None else {k: v.dtype for k, v in info.items()}}

    def _step(self, tensordict):
        team = self._team
        if team is None:
            return super()._step(tensordict)
        obs, rewards, terms, truncs, infos = self._step_parallel(tensordict)
        names, group, device = team["names"], team["group"], self.device
        missing = [a for a in names if a not in obs]
        if missing:  # as TorchRL's _step: without use_mask every agent must be live
            raise ValueError(f"Dead agents {missing} found in the environment, you need to set use_mask=True "
                             "to allow this.")
        term = torch.tensor([[bool(terms[a])] for a in names], device=device)
        trunc = torch.tensor([[bool(truncs[a])] for a in names], device=device)
        agent = {
            "observation": torch.as_tensor(np.stack([obs[a] for a in names]), dtype=team["obs_dtype"],
                                           device=device),
            "reward": torch.tensor([[float(rewards[a])] for a in names], dtype=torch.float32, device=device),
            "done": term | trunc, "terminated": term, "truncated": trunc,
        }
        if team["info"] is not None:
            agent["info"] = TensorDict(
                {k: torch.tensor([infos[a][k] for a in names], dtype=dtype, device=device)
                 for k, dtype in team["info"].items()}, batch_size=[len(names)], device=device)
        out = {group: TensorDict(agent, batch_size=[len(names)], device=device)}
        if self.done_on_any:  # the env-level flags: any agent's (TorchRL's _aggregate_done)
            out.update(done=agent["done"].any().reshape(1), terminated=term.any().reshape(1),
                       truncated=trunc.any().reshape(1))
        else:
            out.update(done=agent["done"].all().reshape(1), terminated=term.all().reshape(1),
                       truncated=trunc.all().reshape(1))
        if self.return_state:
            out["state"] = self.observation_spec["state"].encode(self.state())
        return TensorDict(out, batch_size=[], device=device)


def make_mamujoco_env(
    scenario: str = "HalfCheetah",
    agent_conf: str = "2x3",
    *,
    agent_obsk: int = 1,
    seed: int | None = None,
    device: str = "cpu",
    max_steps: int | None = None,
    episode_seeds: bool = False,
    config: MaMuJoCoConfig | None = None,
    **kwargs,
) -> TransformedEnv:
    """Builds a MaMuJoCo TorchRL env with float32 observations/state and an episode-return counter.

    Args:
        scenario: MuJoCo task, e.g. ``"HalfCheetah"`` (2HalfCheetah with ``"2x3"``, 6HalfCheetah with
            ``"6x1"``) or ``"Ant"`` (4Ant with ``"4x2"``).
        agent_conf: MaMuJoCo agent partition.
        agent_obsk: observation depth per agent.
        seed: if given, the env is seeded with it (``env.set_seed``, i.e. ``reset(seed=seed)``).
        device: TorchRL device.
        max_steps: time limit (``None``: the task default, 1000 steps); it sets ``truncated``, never
            ``terminated``.
        episode_seeds: seed every later reset with ``seed + k`` (see ``EpisodeSeedWrapper``).
        config: a full ``MaMuJoCoConfig``; overrides all the arguments above when given.
        **kwargs: forwarded to ``mamujoco_v1.parallel_env``.

    Returns:
        A ``TransformedEnv`` (``PettingZooWrapper`` + ``InitTracker`` + ``DoubleToFloat`` + ``RewardSum``),
        batch size ``[]``, one agent group ``"agent"``; see the module docstring for the keys and shapes.
    """
    if config is None:
        config = MaMuJoCoConfig(
            scenario=scenario, agent_conf=agent_conf, agent_obsk=agent_obsk, max_steps=max_steps,
            seed=seed, device=device, episode_seeds=episode_seeds, env_kwargs=kwargs,
        )
    penv = _make_parallel_env(config)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*PettingZoo in TorchRL is tested.*")
        base = _PettingZooWrapper(
            penv,
            return_state=True,
            group_map={GROUP: list(penv.possible_agents)},
            device=config.device,
            seed=config.seed,
        )
    # InitTracker first (TorchRL's recurrent examples): "is_init" True at every reset, False after a step
    env = TransformedEnv(base, Compose(InitTracker(), DoubleToFloat()))
    env.append_transform(RewardSum(in_keys=[(GROUP, "reward")], out_keys=[(GROUP, "episode_reward")]))
    return env
