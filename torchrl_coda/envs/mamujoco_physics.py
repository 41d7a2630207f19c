"""MaMuJoCo's simulator as a judge: its observation map and exact one-step re-simulation.

MaMuJoCo's global state is the single-agent Gymnasium task's observation. For the locomotion
tasks it is the simulator state with the root's planar position left out, then (Ant) the
contact forces::

    HalfCheetah-v5   state [17] = qpos[1:9] (root z, root angle, 6 joints) | qvel[0:9]
    Ant-v5           state [105] = qpos[2:15] (root z, quaternion, 8 joints) | qvel[0:14]
                     | cfrc_ext[1:14] (13 bodies x 6 contact-force entries, 78)

The left-out root position does not enter the dynamics (it is translation invariant), so
``set_state(qpos=[0, state[:nq-1]], qvel=state[...])`` (Ant: two zeros) puts the simulator in
the state a window claims; stepping it with the window's joint action gives the true next state
and reward. Contact forces are outputs of a step, not inputs: they are recomputed by the step,
never set. HalfCheetah's reward is reproduced exactly (its forward term reads ``qpos[0]``); Ant's
forward term reads the torso's body position, which MuJoCo leaves one substep behind ``qpos``
after a step, while ``set_state`` recomputes it: its re-simulated reward differs from the env's by
that lag (about 0.03 on random rollouts), its next state does not. Each agent's observation is a fixed subset of the state
(:func:`mamujoco_observation_index`; with ``agent_obsk = 1`` and the tasks above, for every row).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["MuJoCoSimulator", "SIMULATOR_LAYOUTS", "mamujoco_observation_index"]

#: scenario -> number of leading ``qpos`` entries the state leaves out (the root's planar position).
SIMULATOR_LAYOUTS: dict[str, int] = {"HalfCheetah": 1, "Ant": 2}


def _parallel_env(scenario: str, agent_conf: str, agent_obsk: int = 1):
    from gymnasium_robotics import mamujoco_v1  # optional dependency (extra "mamujoco")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=agent_obsk)


def mamujoco_observation_index(scenario: str = "HalfCheetah", agent_conf: str = "2x3",
                               agent_obsk: int = 1) -> list[list[int]]:
    """MaMuJoCo's observation map: ``index[i][j]`` is the state entry of agent i's entry j.

    Read from the env's own ``observation_factorization``; agents with shorter observations are
    padded with ``-1`` (zeros), as :class:`~torchrl_coda.envs.mamujoco.PadObservationWrapper`
    pads them. 2HalfCheetah: ``agent_0 = state[[4, 13, 3, 12, 2, 11, 5, 0, 1, 8, 9, 10]]``,
    ``agent_1 = state[[7, 16, 6, 15, 5, 14, 2, 0, 1, 8, 9, 10]]``. Pass it to
    ``TrajectoryDiffusion.from_data(..., observation_index=...)`` to derive observations from
    the generated state.
    """
    env = _parallel_env(scenario, agent_conf, agent_obsk)
    parts = [[int(v) for v in env.observation_factorization[a]] for a in env.possible_agents]
    env.close()
    width = max(len(p) for p in parts)
    return [p + [-1] * (width - len(p)) for p in parts]


@dataclass
class StepResult:
    """What the simulator says of transitions: ``next_state [n, S]`` and ``reward [n]`` (float64)."""

    next_state: np.ndarray
    reward: np.ndarray


class MuJoCoSimulator:
    """One-step re-simulation of MaMuJoCo transitions (see the module docstring).

    Args:
        scenario: the MuJoCo task (a key of :data:`SIMULATOR_LAYOUTS`).
        agent_conf: the agent partition (maps per-agent actions to the task's actuators).
        agent_obsk: observation depth (only for the partition's bookkeeping).

    Raises:
        ValueError: a scenario whose simulator state cannot be set from its global state.
    """

    def __init__(self, scenario: str = "HalfCheetah", agent_conf: str = "2x3", agent_obsk: int = 1):
        if scenario not in SIMULATOR_LAYOUTS:
            raise ValueError(
                f"cannot set the simulator state of MaMuJoCo scenario {scenario!r} from its global "
                f"state (known layouts: {sorted(SIMULATOR_LAYOUTS)}); physics re-simulation is not "
                "available for it (run the report without a simulator)"
            )
        self.scenario, self.agent_conf = scenario, agent_conf
        self._penv = _parallel_env(scenario, agent_conf, agent_obsk)
        self._penv.reset(seed=0)
        self.env = self._penv.single_agent_env.unwrapped
        self.agents = list(self._penv.possible_agents)
        model = self.env.model
        self.nq, self.nv, self.skip = model.nq, model.nv, SIMULATOR_LAYOUTS[scenario]
        self.state_dim = int(np.prod(self.env.observation_space.shape))
        #: leading state entries that are qpos / qvel (the rest, Ant's contact forces, are outputs)
        self.kinematic_dim = self.nq - self.skip + self.nv
        self.action_sizes = [int(np.prod(self._penv.action_space(a).shape)) for a in self.agents]
        self.action_dim = max(self.action_sizes)

    @classmethod
    def from_env(cls, env) -> "MuJoCoSimulator":
        """The simulator behind a TorchRL env of :func:`~torchrl_coda.envs.make_mamujoco_env`.

        Raises:
            ValueError: ``env`` is not backed by a MaMuJoCo simulator whose state can be set.
        """
        penv = getattr(getattr(env, "base_env", env), "_env", None)
        while penv is not None and not hasattr(penv, "single_agent_env"):
            penv = getattr(penv, "env", None)
        if penv is None:
            raise ValueError(
                f"{type(env).__name__} is not a MaMuJoCo env (no single_agent_env behind it): its "
                "simulator state cannot be set; run the realism report without physics"
            )
        scenario = type(penv.single_agent_env.unwrapped).__name__.removesuffix("Env")
        conf = getattr(penv, "agent_conf", None) or _partition_name(penv)
        return cls(scenario, conf, getattr(penv, "agent_obsk", 1) or 1)

    def close(self) -> None:
        self._penv.close()

    def step(self, state: torch.Tensor | np.ndarray, action: torch.Tensor | np.ndarray) -> StepResult:
        """Re-simulate transitions: ``state [n, S]``, joint ``action [n, N, A]`` -> next states, rewards.

        Actions are clipped to the task's control range, as the env does.
        """
        state = np.asarray(torch.as_tensor(state).double().cpu())
        action = np.asarray(torch.as_tensor(action).double().cpu())
        n = state.shape[0]
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"state must be [n, {self.state_dim}] for {self.scenario}, got {list(state.shape)}")
        if action.shape[:2] != (n, len(self.agents)):
            raise ValueError(f"action must be [n={n}, N={len(self.agents)}, A], got {list(action.shape)}")
        npos = self.nq - self.skip
        out, rew = np.empty((n, self.state_dim)), np.empty(n)
        zeros = np.zeros(self.skip)
        for i in range(n):
            local = {a: action[i, j, :size] for j, (a, size) in enumerate(zip(self.agents, self.action_sizes))}
            joint = self._penv.map_local_actions_to_global_action(local)
            qpos = np.concatenate([zeros, state[i, :npos]])
            qvel = state[i, npos : npos + self.nv]
            if self.scenario == "Ant":  # the quaternion must be a unit one for the simulator
                q = qpos[3:7]
                qpos[3:7] = q / max(np.linalg.norm(q), 1e-12)
            self.env.set_state(qpos, qvel)
            obs, reward, *_ = self.env.step(joint)
            out[i], rew[i] = obs, reward
        return StepResult(out, rew)


def _partition_name(penv) -> str:
    n = len(penv.possible_agents)
    sizes = {int(np.prod(penv.action_space(a).shape)) for a in penv.possible_agents}
    return f"{n}x{sizes.pop()}" if len(sizes) == 1 else f"{n}x?"
