"""The behaviour actors stored beside the shared vaults, as one TorchRL actor over the agent group.

``<vault>/policies/<uid>_actor_<i>.pt`` holds agent i's deterministic MATD3 actor (an
``nn.Sequential`` MLP ``O -> W -> W -> A`` with ReLU and a tanh output; DESIGN §7 / the vaults'
README; ``python -m torchrl_coda.train.dataset_generator.collect`` writes the same files). :func:`load_behaviour_actors`
stacks them into one ``TensorDictModule`` that reads ``("agent", "observation") [*B, N, O]`` and
writes ``("agent", "action") [*B, N, A]``: the shape ``PolicyGuidance`` and the learner's evaluation
expect. Agents whose MLPs have one shape run batched (:class:`~torchrl_coda.modules.AgentMLP`);
otherwise one after the other (:class:`PerAgentMLP`).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_coda.data.keys import GROUP
from torchrl_coda.modules.ensemble import AgentMLP


class PerAgentMLP(nn.Module):
    """One MLP per agent, applied to that agent's observation: ``[*B, N, O] -> [*B, N, A]``."""

    def __init__(self, nets: list[nn.Module]):
        super().__init__()
        self.actors = nn.ModuleList(nets)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[-2] != len(self.actors):
            raise ValueError(f"observations have {obs.shape[-2]} agents, the behaviour actors {len(self.actors)}")
        return torch.stack([a(obs[..., i, :]) for i, a in enumerate(self.actors)], -2)


def _mlp_from_state_dict(state: dict) -> nn.Sequential:
    weights = [state[k] for k in sorted((k for k in state if k.endswith(".weight")), key=lambda k: int(k.split(".")[0]))]
    layers: list[nn.Module] = []
    for j, w in enumerate(weights):
        layers.append(nn.Linear(w.shape[1], w.shape[0]))
        layers.append(nn.ReLU() if j < len(weights) - 1 else nn.Tanh())
    net = nn.Sequential(*layers)
    net.load_state_dict(state)
    return net


def load_behaviour_actors(folder: str | Path, uid: str = "Good") -> TensorDictModule:
    """The behaviour actors of vault ``uid`` (``<folder>/<uid>_actor_<i>.pt``, i = 0, 1, ...).

    Raises:
        FileNotFoundError: no ``<uid>_actor_0.pt`` in ``folder`` (naming what is there).
        ValueError: a file that is not an MLP state dict of the expected form.
    """
    folder = Path(folder)
    files = []
    while (folder / f"{uid}_actor_{len(files)}.pt").exists():
        files.append(folder / f"{uid}_actor_{len(files)}.pt")
    if not files:
        there = sorted(p.name for p in folder.glob("*_actor_*.pt")) if folder.exists() else []
        raise FileNotFoundError(f"no behaviour actors {uid!r} in {folder} ({uid}_actor_0.pt missing); "
                                f"found: {there or 'nothing'}")
    nets, states = [], []
    for f in files:
        try:
            states.append(torch.load(f, weights_only=True, map_location="cpu"))
            nets.append(_mlp_from_state_dict(states[-1]))
        except (RuntimeError, KeyError, ValueError, AttributeError, pickle.UnpicklingError) as err:
            raise ValueError(f"{f} is not a behaviour actor (an MLP state dict): {err}") from err
    shapes = {tuple(tuple(v.shape) for _, v in sorted(s.items())) for s in states}
    net = AgentMLP.from_agent_state_dicts(states) if len(shapes) == 1 else PerAgentMLP(nets)
    return TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "action")])
