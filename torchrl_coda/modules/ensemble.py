"""Independent networks evaluated together: ``K`` affine maps in one batched matmul (:class:`EnsembleLinear`)
and ``N`` per-agent MLPs built from them (:class:`AgentMLP`).

The twin critics (``K`` = 2, :class:`~torchrl_coda.modules.critics.TwinCritic`) and the per-agent
actors of the MATD3 dataset generator (``K`` = the number of agents) are both ensembles: one
``baddbmm`` per layer replaces a Python loop over networks (or ``vmap`` over their parameters), each
network keeping its own weights and ``torch.nn.Linear``'s initialisation.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["EnsembleLinear", "AgentMLP"]


class EnsembleLinear(nn.Module):
    """K independent affine maps evaluated in one batched matmul: ``[K, M, I] -> [K, M, O]``.

    ``weight`` is ``[K, I, O]`` (``nn.Linear``'s ``[O, I]``, transposed, per network) and ``bias``
    ``[K, 1, O]``; both start as ``nn.Linear``'s default, ``U(-1/sqrt(I), 1/sqrt(I))``. A 2-D input
    ``[M, I]`` is shared by all K maps (expanded, not copied; the output stays contiguous, where one
    ``[M, I] @ [I, K*O]`` matmul left it transposed and cost later copies).
    """

    def __init__(self, k: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / in_features**0.5  # torch.nn.Linear's default init, per network
        self.weight = nn.Parameter(torch.empty(k, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(k, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor, first: int | None = None) -> torch.Tensor:
        """``[K, M, I]`` (or a shared ``[M, I]``) to ``[K, M, O]``; ``first=k``: the first k networks only."""
        weight, bias = (self.weight, self.bias) if first is None else (self.weight[:first], self.bias[:first])
        if x.dim() == 2:  # [M, I] shared by all networks: a stride-0 view, so the output is a contiguous [K, M, O]
            x = x.expand(weight.shape[0], *x.shape)
        return torch.baddbmm(bias, x, weight)


class AgentMLP(nn.Module):
    """One MLP per agent on that agent's input, all agents in one batched call: ``[*B, N, I] -> [*B, N, O]``.

    Layers ``I -> num_cells... -> O`` with ReLU between them and ``tanh`` on the output (actions in
    ``[-1, 1]``). :meth:`agent_state_dict` / :meth:`from_agent_state_dicts` convert to and from one
    ``nn.Sequential(Linear, ReLU, ..., Linear, Tanh)`` state dict per agent, the format of the
    behaviour actors stored beside the vaults.

    Args:
        n_agents: N.
        in_features: per-agent input size I.
        out_features: per-agent output size O.
        num_cells: hidden widths.
    """

    def __init__(self, n_agents: int, in_features: int, out_features: int, num_cells: Sequence[int] = (128, 128)):
        super().__init__()
        widths = [in_features, *num_cells, out_features]
        self.n_agents = n_agents
        self.layers = nn.ModuleList(EnsembleLinear(n_agents, i, o) for i, o in zip(widths[:-1], widths[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() < 2 or x.shape[-2] != self.n_agents:
            got = x.shape[-2] if x.dim() >= 2 else "no"
            raise ValueError(f"AgentMLP: the input {list(x.shape)} has {got} agents, the MLPs are for {self.n_agents} "
                             f"(expected [*B, {self.n_agents}, {self.layers[0].weight.shape[1]}], one row per agent)")
        lead, n = x.shape[:-2], self.n_agents
        h = x.reshape(-1, n, x.shape[-1]).transpose(0, 1)  # [N, M, I]: the agents are the ensemble
        *hidden, last = self.layers  # (iterated, not sliced: a slice builds a new ModuleList every call)
        for layer in hidden:
            h = torch.relu_(layer(h))  # (in place: the layer output is not needed for its backward)
        h = torch.tanh(last(h))
        return h.transpose(0, 1).reshape(*lead, n, h.shape[-1])

    def agent_state_dict(self, i: int) -> dict[str, torch.Tensor]:
        """Agent ``i``'s MLP as an ``nn.Sequential(Linear, ReLU, ..., Linear, Tanh)`` state dict (a copy)."""
        out = {}
        for j, layer in enumerate(self.layers):
            out[f"{2 * j}.weight"] = layer.weight[i].detach().t().clone()
            out[f"{2 * j}.bias"] = layer.bias[i, 0].detach().clone()
        return out

    @classmethod
    def from_agent_state_dicts(cls, states: Sequence[dict[str, torch.Tensor]]) -> AgentMLP:
        """The inverse of :meth:`agent_state_dict`: one state dict per agent, all of the same shapes."""
        keys = sorted((k for k in states[0] if k.endswith(".weight")), key=lambda k: int(k.split(".")[0]))
        shapes = [tuple(states[0][k].shape) for k in keys]  # nn.Linear weights [O, I]
        for s in states[1:]:
            if [tuple(s[k].shape) for k in keys if k in s] != shapes:
                raise ValueError("the agents' MLPs differ in shape; AgentMLP needs one shape for all agents")
        net = cls(len(states), shapes[0][1], shapes[-1][0], [o for o, _ in shapes[:-1]])
        with torch.no_grad():
            for j, (layer, key) in enumerate(zip(net.layers, keys)):
                layer.weight.copy_(torch.stack([s[key].t() for s in states]))
                layer.bias.copy_(torch.stack([s[key.replace("weight", "bias")] for s in states])[:, None, :])
        return net
