"""A viewpoint-scoring actor-critic for stable-baselines3 (shared weights over viewpoints).

Every viewpoint row of :class:`agents.features.ViewpointFeatures` goes through one small MLP
(with the global features appended); the actor's logit for a viewpoint is a linear read-out
of its embedding, so the policy does not depend on how the library is ordered and carries
over to new stations. Viewpoints already visited are masked out of the distribution. The
critic reads mean- and max-pooled embeddings. Use it as ``PPO(ViewpointPolicy, env)``.

With ``prior_scale > 0`` (features with ``prior=True``) the policy is residual on a planner:
a viewpoint's logit is the read-out plus ``prior_scale`` times the planner's normalised
utility (:data:`agents.features.PRIOR_FEATURE`, the table's last column). The read-out starts
near zero, so the untrained policy already picks the planner's viewpoint when deterministic
and samples near it otherwise; training learns where to depart from it (residual policy
learning).
"""

from __future__ import annotations

from typing import cast

import gymnasium as gym
import torch
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from agents.features import AVAILABLE

MASKED_LOGIT = -1e6


class ViewpointExtractor(BaseFeaturesExtractor):
    """Embeds each viewpoint row: output ``[embeddings (K*H), available (K), prior (K),
    pooled (2H)]``; ``prior`` is the rows' last column (zeros without ``prior``)."""

    def __init__(
        self, observation_space: gym.spaces.Dict, hidden: int = 64, prior: bool = False
    ) -> None:
        k, f = cast(gym.spaces.Box, observation_space["viewpoints"]).shape
        g = cast(gym.spaces.Box, observation_space["global"]).shape[0]
        super().__init__(observation_space, features_dim=k * hidden + 2 * k + 2 * hidden)
        self.prior = prior
        self.k, self.hidden = k, hidden
        self.embed = nn.Sequential(
            nn.Linear(f + g, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        rows, glob = obs["viewpoints"], obs["global"]
        x = torch.cat([rows, glob[:, None, :].expand(-1, self.k, -1)], dim=-1)
        h = self.embed(x)  # (B, K, H)
        available = rows[..., AVAILABLE]
        weight = available[..., None]
        n = weight.sum(dim=1).clamp(min=1.0)
        mean = (h * weight).sum(dim=1) / n
        peak = (h - 1e4 * (1.0 - weight)).max(dim=1).values.clamp(min=0.0)
        prior = rows[..., -1] if self.prior else torch.zeros_like(available)
        return torch.cat([h.flatten(1), available, prior, mean, peak], dim=1)


class ViewpointHeads(nn.Module):
    """Stands in for SB3's ``mlp_extractor``: actor logits (B, K) and a critic latent."""

    def __init__(
        self, k: int, hidden: int, critic_hidden: int = 64, prior_scale: float = 0.0
    ) -> None:
        super().__init__()
        self.k, self.hidden, self.prior_scale = k, hidden, prior_scale
        self.score = nn.Linear(hidden, 1)
        self.critic = nn.Sequential(nn.Linear(2 * hidden, critic_hidden), nn.Tanh())
        self.latent_dim_pi = k
        self.latent_dim_vf = critic_hidden

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        kh = self.k * self.hidden
        h = features[:, :kh].reshape(-1, self.k, self.hidden)
        available = features[:, kh : kh + self.k]
        logits = self.score(h).squeeze(-1)
        if self.prior_scale:
            logits = logits + self.prior_scale * features[:, kh + self.k : kh + 2 * self.k]
        none_left = available.sum(dim=1, keepdim=True) < 0.5
        masked = (available < 0.5) & ~none_left
        return logits.masked_fill(masked, MASKED_LOGIT)

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.critic(features[:, self.k * self.hidden + 2 * self.k :])


class ViewpointPolicy(MultiInputActorCriticPolicy):
    """``MultiInputActorCriticPolicy`` whose actor scores viewpoints with shared weights."""

    def __init__(
        self,
        *args,
        hidden: int = 64,
        prior_scale: float = 0.0,
        prior_planner: dict | None = None,
        **kwargs,
    ) -> None:
        self._hidden = hidden
        self._prior_scale = float(prior_scale)
        self.prior_planner = prior_planner
        """The ``InfoGainPolicy`` settings of the prior column the policy was trained on
        (saved with the policy's keyword arguments; None in files from before they were)."""
        kwargs.setdefault("features_extractor_class", ViewpointExtractor)
        kwargs.setdefault("features_extractor_kwargs", {"hidden": hidden, "prior": prior_scale > 0})
        super().__init__(*args, **kwargs)

    def _build_mlp_extractor(self) -> None:
        space = cast(gym.spaces.Dict, self.observation_space)
        k = cast(gym.spaces.Box, space["viewpoints"]).shape[0]
        # SB3 annotates mlp_extractor as its MlpExtractor; it calls only what ViewpointHeads has
        self.mlp_extractor = ViewpointHeads(  # type: ignore[assignment]
            k, self._hidden, prior_scale=self._prior_scale
        )

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        self.action_net = nn.Identity()  # the heads already give the logits
        heads = cast(ViewpointHeads, self.mlp_extractor)
        nn.init.orthogonal_(heads.score.weight, gain=0.01)
        nn.init.zeros_(heads.score.bias)
        # SB3 types optimizer_class as type[Optimizer], whose base __init__ has no lr
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
