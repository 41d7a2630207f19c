"""Two-player one-step polynomial games (DESIGN §7; paper §5.1 and the BRUD appendix).

Two agents ``agent_0`` (the paper's *x*) and ``agent_1`` (*y*) each choose one action in ``[-1, 1]``;
the episode ends after that single step and both receive the shared reward ``R(a_x, a_y)``.
Observations are a constant dummy ``zeros(1)`` (the games are stateless).

Named games:

- ``"multiplication"``: ``R = a_x a_y``; optima ``(1, 1)`` and ``(-1, -1)``, ``R* = 1``.
- ``"twin_peaks"``: ``R = -A(a_x² + a_y²) - B(a_x a_y)² + C a_x a_y`` with ``A=1, B=4, C=5``;
  optima ``±(√(3/8), √(3/8))``, ``R* = 9/16``. In general, on the diagonal ``a_x = a_y = t``,
  ``R = (C - 2A) t² - B t⁴`` is maximal at ``t² = (C - 2A) / (2B)`` with ``R* = (C - 2A)² / (4B)``
  (requires ``C > 2A``).
- ``"custom"``: any polynomial given by coefficients ``{(i, j): c}`` meaning ``Σ c a_x^i a_y^j``, or any
  callable ``R(a_x, a_y)`` acting elementwise on tensors; its optimum is found numerically on a grid.

The PettingZoo env is :class:`PolynomialGameEnv`; :func:`make_polynomial_env` wraps it with TorchRL's
``PettingZooWrapper`` so that transitions follow :mod:`torchrl_coda.data.keys` (group ``"agent"``)::

    ("agent", "observation") [*B, 2, 1]   ("agent", "action") [*B, 2, 1]
    ("next", "agent", "reward") [*B, 2, 1]   ("next", "done"|"terminated"|"truncated") [*B, 1]
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict
from gymnasium import spaces
from pettingzoo import ParallelEnv

from torchrl_coda.data.keys import GROUP
from torchrl_coda.data.polynomial import PolynomialDatasetConfig, sample_behaviour_actions, transitions_from_actions

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

AGENT_NAMES: tuple[str, str] = (f"{GROUP}_0", f"{GROUP}_1")
GAMES: tuple[str, ...] = ("multiplication", "twin_peaks", "custom")


@dataclass(frozen=True)
class PolynomialGameConfig:
    """Configuration of a polynomial game.

    Args:
        game: ``"multiplication"``, ``"twin_peaks"`` or ``"custom"``.
        A: twin peaks quadratic penalty (paper: 1).
        B: twin peaks quartic interaction penalty (paper: 4).
        C: twin peaks bilinear coordination bonus (paper: 5).
        coefficients: for ``"custom"``: ``{(i, j): c}``, the reward ``Σ c a_x^i a_y^j``.
        action_low: lower action bound (paper: -1).
        action_high: upper action bound (paper: 1).
        grid_size: points per axis of the grid used to locate optima of custom games.
    """

    game: str = "twin_peaks"
    A: float = 1.0
    B: float = 4.0
    C: float = 5.0
    coefficients: Mapping[tuple[int, int], float] | None = None
    action_low: float = -1.0
    action_high: float = 1.0
    grid_size: int = 401


@dataclass
class PolynomialGame:
    """A two-player polynomial game: its reward and its optimum.

    Attributes:
        name: game name.
        reward: differentiable ``R(a_x, a_y)``, elementwise on broadcastable tensors.
        optima: list of joint optimal actions ``(a_x, a_y)``.
        optimal_return: ``R`` at the optima.
        config: the config the game was built from.
    """

    name: str
    reward: RewardFn
    optima: list[tuple[float, float]]
    optimal_return: float
    config: PolynomialGameConfig = field(default_factory=PolynomialGameConfig)

    @property
    def bounds(self) -> tuple[float, float]:
        return (self.config.action_low, self.config.action_high)

    def joint_reward(self, action: torch.Tensor) -> torch.Tensor:
        """Reward of joint actions.

        Args:
            action: ``[*B, 2]`` or ``[*B, 2, 1]`` joint actions (agent axis second to last when 3-D+).

        Returns:
            ``[*B]`` rewards.
        """
        if action.shape[-1] == 1 and action.dim() >= 2 and action.shape[-2] == 2:
            action = action.squeeze(-1)
        return self.reward(action[..., 0], action[..., 1])

    def gradient(self, a_x, a_y) -> tuple[torch.Tensor, torch.Tensor]:
        """``(∂R/∂a_x, ∂R/∂a_y)`` at the given actions (autograd)."""
        a_x = torch.as_tensor(a_x, dtype=torch.get_default_dtype()).detach().requires_grad_(True)
        a_y = torch.as_tensor(a_y, dtype=torch.get_default_dtype()).detach().requires_grad_(True)
        gx, gy = torch.autograd.grad(self.reward(a_x, a_y).sum(), (a_x, a_y))
        return gx, gy


def multiplication_reward(a_x: torch.Tensor, a_y: torch.Tensor) -> torch.Tensor:
    """``R = a_x a_y``."""
    return a_x * a_y


def twin_peaks_reward(
    a_x: torch.Tensor, a_y: torch.Tensor, A: float = 1.0, B: float = 4.0, C: float = 5.0
) -> torch.Tensor:
    """``R = -A(a_x² + a_y²) - B(a_x a_y)² + C a_x a_y`` (paper eq. twin_peaks_reward)."""
    xy = a_x * a_y
    return -A * (a_x * a_x + a_y * a_y) - B * xy * xy + C * xy


def polynomial_reward(coefficients: Mapping[tuple[int, int], float]) -> RewardFn:
    """Reward ``Σ c a_x^i a_y^j`` from coefficients ``{(i, j): c}``."""
    terms = [(int(i), int(j), float(c)) for (i, j), c in coefficients.items()]

    def reward(a_x: torch.Tensor, a_y: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(a_x * a_y)
        for i, j, c in terms:
            out = out + c * a_x**i * a_y**j
        return out

    return reward


def numerical_optima(
    reward: RewardFn,
    low: float = -1.0,
    high: float = 1.0,
    grid_size: int = 401,
    rtol: float = 1e-6,
) -> tuple[list[tuple[float, float]], float]:
    """Grid search of the maximisers of ``reward`` on ``[low, high]²``.

    Returns:
        The grid points whose reward is within ``rtol·max(1, |R*|)`` of the best value, and that best value.
    """
    g = torch.linspace(low, high, grid_size, dtype=torch.float64)
    ax, ay = torch.meshgrid(g, g, indexing="ij")
    with torch.no_grad():
        r = reward(ax, ay)
    best = r.max().item()
    mask = r >= best - rtol * max(1.0, abs(best))
    pts = [(ax[m].item(), ay[m].item()) for m in mask.nonzero().unbind(0) for m in [tuple(m)]]
    return pts, best


def make_game(game: str | PolynomialGameConfig | PolynomialGame | RewardFn = "twin_peaks", **overrides) -> PolynomialGame:
    """Build a :class:`PolynomialGame`.

    Args:
        game: a name (``"multiplication"``, ``"twin_peaks"``), a :class:`PolynomialGameConfig`, an existing
            :class:`PolynomialGame` (returned as is), or a callable ``R(a_x, a_y)`` (a custom game).
        **overrides: fields of :class:`PolynomialGameConfig` (e.g. ``A=2.0``, ``coefficients={...}``).

    Returns:
        The game, with its optima (analytic for named games, grid search for custom ones).
    """
    if isinstance(game, PolynomialGame):
        return game
    if callable(game) and not isinstance(game, (str, PolynomialGameConfig)):
        cfg = PolynomialGameConfig(game="custom", **overrides)
        reward = game
    else:
        cfg = game if isinstance(game, PolynomialGameConfig) else PolynomialGameConfig(game=game, **overrides)
        if isinstance(game, PolynomialGameConfig) and overrides:
            cfg = PolynomialGameConfig(**{**cfg.__dict__, **overrides})
        reward = None
    if cfg.game not in GAMES:
        raise ValueError(f"unknown polynomial game {cfg.game!r}; expected one of {GAMES}")
    bounded = cfg.action_low <= -1.0 and cfg.action_high >= 1.0
    if cfg.game == "multiplication" and bounded:
        return PolynomialGame("multiplication", multiplication_reward, [(1.0, 1.0), (-1.0, -1.0)], 1.0, cfg)
    if cfg.game == "twin_peaks" and cfg.C > 2 * cfg.A and bounded:
        A, B, C = cfg.A, cfg.B, cfg.C
        t = math.sqrt((C - 2 * A) / (2 * B))
        if t <= 1.0:

            def reward(a_x, a_y, A=A, B=B, C=C):
                return twin_peaks_reward(a_x, a_y, A, B, C)

            return PolynomialGame("twin_peaks", reward, [(t, t), (-t, -t)], (C - 2 * A) ** 2 / (4 * B), cfg)
    # custom, or a named game whose analytic optimum does not apply (bounds, parameters)
    if reward is None:
        if cfg.game == "multiplication":
            reward = multiplication_reward
        elif cfg.game == "twin_peaks":

            def reward(a_x, a_y, A=cfg.A, B=cfg.B, C=cfg.C):
                return twin_peaks_reward(a_x, a_y, A, B, C)

        elif cfg.coefficients is not None:
            reward = polynomial_reward(cfg.coefficients)
        else:
            raise ValueError("a custom polynomial game needs `coefficients` or a reward callable")
    optima, best = numerical_optima(reward, cfg.action_low, cfg.action_high, cfg.grid_size)
    return PolynomialGame(cfg.game, reward, optima, best, cfg)


class PolynomialGameEnv(ParallelEnv):
    """PettingZoo ``ParallelEnv`` of a one-step, two-player polynomial game.

    Each agent observes ``zeros(1)``, acts in ``Box(low, high, (1,))``; after one step every agent is
    terminated and receives the team reward ``R(a_x, a_y)``. Actions outside the bounds are clipped.

    Args:
        game: anything :func:`make_game` accepts.
        render_mode: unused, for the PettingZoo API.
    """

    metadata = {"name": "polynomial_game_v0", "render_modes": []}

    def __init__(self, game: str | PolynomialGameConfig | PolynomialGame | RewardFn = "twin_peaks", render_mode=None):
        self.game = make_game(game)
        self.possible_agents = list(AGENT_NAMES)
        self.agents: list[str] = []
        self.render_mode = render_mode
        low, high = self.game.bounds
        self._action_space = spaces.Box(low, high, (1,), dtype=np.float32)
        self._observation_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_space

    def _obs(self) -> dict[str, np.ndarray]:
        return {a: np.zeros(1, dtype=np.float32) for a in self.possible_agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._action_space.seed(seed)
        self.agents = list(self.possible_agents)
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: Mapping[str, np.ndarray]):
        low, high = self.game.bounds
        a_x, a_y = (float(np.clip(np.asarray(actions[a], dtype=np.float64).reshape(-1)[0], low, high)) for a in self.possible_agents)
        r = float(self.game.reward(torch.tensor(a_x, dtype=torch.float64), torch.tensor(a_y, dtype=torch.float64)))
        agents = list(self.agents)
        self.agents = []
        return (
            self._obs(),
            {a: r for a in agents},
            {a: True for a in agents},
            {a: False for a in agents},
            {a: {} for a in agents},
        )

    def render(self):
        return None

    def close(self):
        return None


def make_polynomial_env(
    game: str | PolynomialGameConfig | PolynomialGame | RewardFn = "twin_peaks",
    *,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    **wrapper_kwargs,
):
    """A polynomial game as a TorchRL env (``PettingZooWrapper``, group ``"agent"``).

    Args:
        game: anything :func:`make_game` accepts.
        seed: optional env seed.
        device: TorchRL device.
        **wrapper_kwargs: forwarded to ``PettingZooWrapper``.

    Returns:
        A ``PettingZooWrapper`` with ``group_map == {"agent": ["agent_0", "agent_1"]}``; the game is at
        ``env.polynomial_game``.
    """
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    penv = PolynomialGameEnv(game)
    wrapper_kwargs.setdefault("group_map", {GROUP: list(AGENT_NAMES)})
    wrapper_kwargs.setdefault("use_mask", False)
    env = PettingZooWrapper(penv, device=device, **wrapper_kwargs)
    if seed is not None:
        env.set_seed(seed)
    env.polynomial_game = penv.game
    return env


def make_polynomial_dataset(
    game="twin_peaks",
    config: PolynomialDatasetConfig = PolynomialDatasetConfig(),
    generator: torch.Generator | None = None,
) -> TensorDict:
    """An offline dataset of a polynomial game.

    Args:
        game: anything :func:`make_game` accepts.
        config: behaviour distribution and size.
        generator: RNG (same seed ⇒ same dataset).

    Returns:
        Transition TensorDict ``[config.size]`` (see :func:`transitions_from_actions`).
    """
    g = make_game(game)
    return transitions_from_actions(sample_behaviour_actions(config, generator=generator), g.reward)
