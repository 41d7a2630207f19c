"""Joint trajectories: TorchRL transition TensorDicts <-> ``[B, C, H]`` diffusion channels.

One :class:`TrajectoryLayout` owns the mapping. Per time step the channels are, in order::

    state [S] | obs agent 0 [O] ... obs agent N-1 [O] | act agent 0 [A] ... act agent N-1 [A]
    | team reward [1] | terminated [1]

so 2HalfCheetah has C = 17 + 2*12 + 2*3 + 1 + 1 = 49. The layout records which channels are
actions (guidance needs them) and which are bounded. Windows of H consecutive steps are cut
from episodes and never cross an episode end.

Where every observation entry is a copy of a state entry (MaMuJoCo's observation map, e.g.
2HalfCheetah's ``obs_0 = state[[4, 13, 3, ...]]``), the layout can hold that map as
``observation_index`` ``[N][O]`` (state channel per observation entry, ``-1`` for a zero pad):
the observation channels are then not generated at all (2HalfCheetah: C = 17 + 6 + 1 + 1 = 25)
and :meth:`TrajectoryLayout.from_channels` derives each agent's observation from the generated
state, so observations and state agree by construction.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_coda.data.keys import SYNTHETIC, TransitionKeys

KINDS = ("state", "observation", "action", "reward", "terminated")
MASK = "mask"


@dataclass
class TrajectoryLayout:
    """Channel layout of joint trajectories for one agent group.

    Attributes:
        n_agents: N.
        obs_dim: O, per-agent observation size.
        action_dim: A, per-agent action size.
        state_dim: S, global state size (0 when the data have no state).
        action_low: lower action bound (scalar, applied to every action channel).
        action_high: upper action bound.
        group: agent group name.
        state_key: global state key (ignored when ``state_dim == 0``).
        observation_index: ``None`` (observations are channels of their own) or the env's
            observation map ``[N][O]``: agent i's entry j is ``state[observation_index[i][j]]``
            (``-1``: a zero pad). Then observations are derived from the state, not generated.
    """

    n_agents: int
    obs_dim: int
    action_dim: int
    state_dim: int = 0
    action_low: float = -1.0
    action_high: float = 1.0
    group: str = "agent"
    state_key: str = "state"
    observation_index: list | None = None
    _slices: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for name in ("n_agents", "obs_dim", "action_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrajectoryLayout.{name} must be >= 1, got {getattr(self, name)}")
        if self.state_dim < 0:
            raise ValueError(f"TrajectoryLayout.state_dim must be >= 0, got {self.state_dim}")
        if not self.action_low < self.action_high:
            raise ValueError(
                f"action bounds must satisfy low < high, got [{self.action_low}, {self.action_high}]"
            )
        n, o, a, s = self.n_agents, self.obs_dim, self.action_dim, self.state_dim
        if self.observation_index is not None:
            self.observation_index = _check_observation_index(self.observation_index, n, o, s)
        no = 0 if self.derives_observations else n * o
        bounds = [0, s, s + no, s + no + n * a, s + no + n * a + 1, s + no + n * a + 2]
        self._slices = {k: slice(bounds[i], bounds[i + 1]) for i, k in enumerate(KINDS)}

    @property
    def derives_observations(self) -> bool:
        """Whether observations are derived from the state (no observation channels)."""
        return self.observation_index is not None

    # ----------------------------------------------------------------- construction
    @property
    def keys(self) -> TransitionKeys:
        return TransitionKeys(group=self.group, state=self.state_key if self.state_dim else None)

    @classmethod
    def from_tensordict(
        cls, td: TensorDictBase, keys: TransitionKeys | None = None,
        observation_index: list | None = None, **bounds: float
    ) -> "TrajectoryLayout":
        """Infer the layout from transitions with batch ``[T]`` or ``[B, H]``.

        Args:
            td: transitions in the DESIGN §3 layout.
            keys: field names (default group ``"agent"``, state ``"state"``; a missing state
                key means a stateless layout).
            observation_index: the env's observation map (see the class docstring); it is
                checked against ``td`` (every observation must equal its state entries).
            **bounds: ``action_low`` / ``action_high`` overrides (default ``[-1, 1]``).
        """
        keys = keys or TransitionKeys()
        nb = td.batch_dims
        for key in (keys.observation, keys.action, keys.reward):
            if key not in td.keys(True):
                raise KeyError(f"transitions are missing the key {key!r} (DESIGN §3 layout)")
        obs, act = td.get(keys.observation), td.get(keys.action)
        for key, value in ((keys.observation, obs), (keys.action, act)):
            if value.ndim != nb + 2:
                raise ValueError(
                    f"field {key!r} has shape {list(value.shape)}; it must be [*batch, N, D] "
                    f"(agents, features) for batch {list(td.batch_size)}: add the agent "
                    "dimension (e.g. unsqueeze(-2) for one agent)"
                )
        if obs.shape[nb] != act.shape[nb]:
            raise ValueError(
                f"agent count differs: {keys.observation!r} has {obs.shape[nb]} agents, "
                f"{keys.action!r} has {act.shape[nb]}"
            )
        state_dim = 0
        if keys.state is not None and keys.state in td.keys():
            state = td.get(keys.state)
            if state.ndim != nb + 1:
                raise ValueError(
                    f"{keys.state!r} must be [*batch, S], got shape {list(state.shape)}"
                )
            state_dim = state.shape[-1]
        return cls(
            n_agents=obs.shape[nb],
            obs_dim=obs.shape[-1],
            action_dim=act.shape[-1],
            state_dim=state_dim,
            group=keys.group,
            state_key=keys.state or "state",
            observation_index=observation_index,
            **bounds,
        )

    @classmethod
    def from_specs(cls, observation_spec, action_spec, group: str = "agent", state_key="state"):
        """Layout from a TorchRL env's ``full_observation_spec`` and ``full_action_spec``."""
        obs = observation_spec[group, "observation"]
        act = action_spec[group, "action"]
        state_dim = observation_spec[state_key].shape[-1] if state_key in observation_spec.keys() else 0
        low = float(act.space.low.min()) if hasattr(act, "space") else -1.0
        high = float(act.space.high.max()) if hasattr(act, "space") else 1.0
        return cls(
            n_agents=obs.shape[-2],
            obs_dim=obs.shape[-1],
            action_dim=act.shape[-1],
            state_dim=state_dim,
            action_low=low,
            action_high=high,
            group=group,
            state_key=state_key,
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("_slices", None)
        if d["observation_index"] is None:  # layouts without a map read as before (old checkpoints)
            d.pop("observation_index")
        return d

    # ----------------------------------------------------------------- channel indices
    @property
    def num_channels(self) -> int:
        return self._slices["terminated"].stop

    def slice(self, kind: str) -> slice:
        """Channel range of one kind (``"state"``, ``"observation"``, ``"action"``, ...)."""
        if kind not in self._slices:
            raise KeyError(f"unknown channel kind {kind!r}; known: {KINDS}")
        return self._slices[kind]

    @property
    def action_channels(self) -> slice:
        return self._slices["action"]

    # ----------------------------------------------------------------- conversion
    def to_channels(self, td: TensorDictBase) -> torch.Tensor:
        """Stack the fields of transitions ``[*B, H]`` (or ``[T]``) into channels.

        Returns:
            ``[*B, C, H]`` for windowed input, ``[T, C]`` for flat input.
        """
        k = self.keys
        nb = td.batch_dims
        self.check(td)
        parts = []
        if self.state_dim:
            parts.append(td.get(k.state))
        if not self.derives_observations:
            parts.append(td.get(k.observation).flatten(nb))
        parts.append(td.get(k.action).flatten(nb))
        parts.append(td.get(k.reward).mean(nb).reshape(*td.batch_size, 1))
        parts.append(_terminated(td).reshape(*td.batch_size, 1))
        x = torch.cat([p.to(torch.float32) for p in parts], dim=-1)
        return x if nb == 1 else x.transpose(-1, -2)

    def from_channels(self, x: torch.Tensor, *, threshold: bool = True) -> TensorDict:
        """Transitions ``[B, H]`` from channels ``[B, C, H]`` (the inverse of :meth:`to_channels`).

        ``("next", state/observation)`` at step t is step t+1's; at the last step it is not
        known and the boolean key ``"mask"`` ``[B, H, 1]`` is False there (True elsewhere).
        Rewards are copied to every agent; ``terminated`` is thresholded at 0.5 and is also
        ``done``; ``truncated`` is False (time limits are window ends, not data).

        Args:
            x: ``[B, C, H]`` in the original (unnormalised) units.
            threshold: threshold the terminated channel (False keeps it as a probability).
        """
        if x.ndim != 3 or x.shape[1] != self.num_channels:
            raise ValueError(
                f"expected channels [B, {self.num_channels}, H], got {list(x.shape)}"
            )
        b, _, h = x.shape
        n, k = self.n_agents, self.keys
        obs = self.observation_channels(x).transpose(1, 2).reshape(b, h, n, self.obs_dim)
        x = x.transpose(1, 2)  # [B, H, C]
        act = x[..., self.slice("action")].reshape(b, h, n, self.action_dim)
        rew = x[..., self.slice("reward")].reshape(b, h, 1, 1).expand(b, h, n, 1)
        term = x[..., self.slice("terminated")].reshape(b, h, 1)
        term = term > 0.5 if threshold else term
        false = torch.zeros_like(term, dtype=torch.bool)
        mask = torch.ones(b, h, 1, dtype=torch.bool, device=x.device)
        mask[:, -1] = False
        shift = lambda v: torch.cat([v[:, 1:], v[:, -1:]], dim=1)  # noqa: E731
        td = TensorDict(
            {
                k.observation: obs,
                k.action: act,
                ("next", *k.observation): shift(obs),
                k.reward: rew.contiguous(),
                ("next", "terminated"): term,
                ("next", "done"): term,
                ("next", "truncated"): false,
                ("next", k.group, "terminated"): term.unsqueeze(-2).expand(b, h, n, 1),
                ("next", k.group, "done"): term.unsqueeze(-2).expand(b, h, n, 1),
                ("next", k.group, "truncated"): false.unsqueeze(-2).expand(b, h, n, 1),
                MASK: mask,
                SYNTHETIC: torch.ones(b, h, 1, dtype=torch.bool, device=x.device),
            },
            batch_size=[b, h],
            device=x.device,
        )
        if self.state_dim:
            state = x[..., self.slice("state")]
            td.set(k.state, state)
            td.set(("next", k.state), shift(state))
        td.refine_names(None, "time")
        return td

    def observation_channels(self, x: torch.Tensor) -> torch.Tensor:
        """Every agent's observation ``[B, N * O, H]`` from channels ``[B, C, H]`` (original units):
        the observation channels, or the state's entries under the observation map."""
        if not self.derives_observations:
            return x[:, self.slice("observation")]
        return self.derive_observations(x[:, self.slice("state")])

    def derive_observations(self, state: torch.Tensor) -> torch.Tensor:
        """``[B, S, H]`` states -> ``[B, N * O, H]`` observations under ``observation_index``."""
        return map_observations(state.movedim(1, -1), self.observation_index).movedim(-1, 1)

    def check_observation_map(self, td: TensorDictBase, atol: float = 1e-5) -> None:
        """Raise ``ValueError`` naming the field if ``td``'s observations are not the map of its state."""
        k = self.keys
        state = td.get(k.state).to(torch.float32).reshape(-1, self.state_dim)
        obs = td.get(k.observation).to(torch.float32).reshape(-1, self.n_agents * self.obs_dim)
        err = (map_observations(state, self.observation_index) - obs).abs()
        if err.numel() and float(err.max()) > atol:
            row, entry = divmod(int(err.argmax()), self.n_agents * self.obs_dim)
            agent, j = divmod(entry, self.obs_dim)
            src = self.observation_index[agent][j]
            raise ValueError(
                f"field {k.observation!r} does not follow the observation map: agent {agent} entry "
                f"{j} should equal {'0 (pad)' if src < 0 else f'{k.state!r}[{src}]'} but differs by "
                f"{float(err.max()):.3g} (flat row {row} of batch {list(td.batch_size)}); pass the "
                "env's own map (observation_index) or "
                "generate observations as channels (observation_index=None)"
            )

    def check(self, td: TensorDictBase) -> None:
        """Raise a ``ValueError``/``KeyError`` naming the field if ``td`` does not fit the layout."""
        k = self.keys
        nb = td.batch_dims
        expect = {
            k.observation: (self.n_agents, self.obs_dim),
            k.action: (self.n_agents, self.action_dim),
            k.reward: (self.n_agents, 1),
        }
        if self.state_dim:
            expect[k.state] = (self.state_dim,)
        for key, shape in expect.items():
            if key not in td.keys(True):
                raise KeyError(f"transitions are missing the key {key!r} (DESIGN §3 layout)")
            got = tuple(td.get(key).shape[nb:])
            if got != shape:
                agents = ""
                if key != k.state and len(got) == 2 and got[0] != self.n_agents:
                    agents = f" the data have {got[0]} agents, the model {self.n_agents};"
                raise ValueError(
                    f"field {key!r} has per-step shape {list(got)}, the layout expects "
                    f"{list(shape)} (n_agents={self.n_agents}, obs_dim={self.obs_dim}, "
                    f"action_dim={self.action_dim}, state_dim={self.state_dim});{agents} build "
                    "the model from these data (TrajectoryDiffusion.from_data) or pass data in "
                    "the model's layout"
                )
        if self.derives_observations:
            self.check_observation_map(td)
        if _terminated_key(td) is None:
            raise KeyError(
                "transitions need ('next', 'terminated') or ('next', 'done'); add the episode-end flags"
            )


def map_observations(state: torch.Tensor, index: list) -> torch.Tensor:
    """Observations ``[..., N * O]`` of states ``[..., S]`` under an observation map ``index [N][O]``
    (agent i's entry j is ``state[..., index[i][j]]``; ``-1`` is a zero pad)."""
    idx = torch.tensor(index, device=state.device).reshape(-1)
    padded = torch.cat([state, state.new_zeros(*state.shape[:-1], 1)], dim=-1)
    return padded[..., torch.where(idx < 0, state.shape[-1], idx)]


def _check_observation_index(index, n_agents: int, obs_dim: int, state_dim: int) -> list:
    """The observation map as ``[N][O]`` nested int lists, or a ``ValueError`` naming what is wrong."""
    if state_dim == 0:
        raise ValueError("TrajectoryLayout.observation_index needs a state to derive observations from (state_dim = 0)")
    rows = [[int(v) for v in row] for row in (index.tolist() if hasattr(index, "tolist") else index)]
    if len(rows) != n_agents or any(len(r) != obs_dim for r in rows):
        raise ValueError(
            f"TrajectoryLayout.observation_index must be [n_agents={n_agents}][obs_dim={obs_dim}], "
            f"got {len(rows)} rows of lengths {sorted({len(r) for r in rows})}"
        )
    bad = sorted({v for r in rows for v in r if not -1 <= v < state_dim})
    if bad:
        raise ValueError(
            f"TrajectoryLayout.observation_index entries must be state channels in [0, {state_dim}) "
            f"or -1 (pad), got {bad}"
        )
    return rows


def _terminated_key(td: TensorDictBase):
    for key in (("next", "terminated"), ("next", "done")):
        if key in td.keys(True):
            return key
    return None


def _terminated(td: TensorDictBase) -> torch.Tensor:
    return td.get(_terminated_key(td))


def episode_ends(td: TensorDictBase) -> torch.Tensor:
    """``[T]`` bool, True where a flat transition sequence ends an episode.

    Uses an ``"episode"`` id key when present (a change of id is an end), else
    ``("next", "done")`` (or terminated | truncated).
    """
    t = td.shape[0]
    if "episode" in td.keys():
        ep = td.get("episode").reshape(t)
        ends = torch.ones(t, dtype=torch.bool, device=ep.device)
        ends[:-1] = ep[1:] != ep[:-1]
        return ends
    for key in (("next", "done"),):
        if key in td.keys(True):
            return td.get(key).reshape(t, -1).any(-1)
    flags = [td.get(k).reshape(t, -1).any(-1) for k in (("next", "terminated"), ("next", "truncated"))
             if k in td.keys(True)]
    if not flags:
        raise KeyError("transitions need ('next', 'done'), terminated/truncated flags or an 'episode' key")
    return torch.stack(flags).any(0)


def window_starts(ends: torch.Tensor, horizon: int) -> torch.Tensor:
    """Start indices of every length-``horizon`` window that stays inside one episode.

    Args:
        ends: ``[T]`` bool episode-end flags (the last step is always treated as an end).
        horizon: H.

    Returns:
        ``[W]`` long tensor of starts ``s`` such that no step in ``s .. s+H-2`` ends an episode.
    """
    t = ends.shape[0]
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if t < horizon:
        return torch.zeros(0, dtype=torch.long, device=ends.device)
    # cumulative count of ends strictly before each index
    c = torch.cat([ends.new_zeros(1, dtype=torch.long), ends.long().cumsum(0)])
    starts = torch.arange(t - horizon + 1, device=ends.device)
    # ends among steps s .. s+H-2 must be zero
    inside = c[starts + horizon - 1] - c[starts]
    return starts[inside == 0]


def gather_windows(flat: torch.Tensor, starts: torch.Tensor, horizon: int) -> torch.Tensor:
    """``[T, C]`` flat channels and ``[B]`` starts -> windows ``[B, C, H]``."""
    idx = starts[:, None] + torch.arange(horizon, device=starts.device)
    return flat[idx].transpose(1, 2)
