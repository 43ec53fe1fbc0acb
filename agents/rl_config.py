"""The options of RL training (``python -m agents train``), apart from the training code so
that reading them (the command line's defaults) needs no stable-baselines3."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from detector.validation import check_choice, check_finite_fields, check_int

ALGOS = ("ppo", "dqn")
ARCHS = ("viewpoint", "mlp")


@dataclass(frozen=True)
class TrainConfig:
    """Options of ``python -m agents train`` (all validated)."""

    algo: str = "ppo"
    timesteps: int = 20_000
    n_envs: int = 2
    station: str = "random"
    detector: str = "pointnet"
    arch: str = "viewpoint"
    seed: int = 0
    out: str = "runs/train"
    eval_freq: int = 2_000
    eval_episodes: int = 8
    pool_size: int = 16
    """``station="random"``: train on this many procedural layouts (seeds 0 ..), or with 0 on
    a new layout at every reset (libraries kept in memory only, ``viewpoint_cache``)."""
    layouts_dir: str = "runs/layouts"
    checkpoint_freq: int = 2_000
    resume: bool = True
    threads: int = 1
    """Torch threads: one is much faster than two when other jobs share the two cores."""
    env_kwargs: dict = field(default_factory=dict)
    learning_rate: float = 3e-4
    n_steps: int = 256
    batch_size: int = 128
    gamma: float = 0.98
    ent_coef: float = 0.01
    bc_planner: str = ""
    """Warm start (PPO, viewpoint features): clone this scripted planner first
    (:mod:`agents.imitation`); empty for none."""
    bc_episodes: int = 100
    """Demonstration episodes of ``bc_planner``."""
    bc_epochs: int = 30
    prior_scale: float = 0.0
    """Residual on the ``infogain`` planner (PPO, viewpoint features): the actor's logits are
    the network's plus this times the planner's normalised utility (``agents.networks``); 0
    for none. The shipped policy was trained at 3; at 10, 8,192 steps left it the planner."""
    prior_planner: dict = field(default_factory=dict)
    """``InfoGainPolicy`` settings of that prior; empty: ``infogain``'s defaults, filled in
    when training starts (:meth:`with_resolved_prior`), so ``train.json`` and the policy file
    record every setting and a later change of the defaults leaves the policy's input."""

    def __post_init__(self) -> None:
        check_finite_fields(self)
        check_choice("TrainConfig", "algo", self.algo, ALGOS)
        check_choice("TrainConfig", "arch", self.arch, ARCHS)
        for name in (
            "timesteps",
            "n_envs",
            "eval_freq",
            "eval_episodes",
            "checkpoint_freq",
            "threads",
        ):
            check_int("TrainConfig", name, getattr(self, name), 1)
        check_int("TrainConfig", "pool_size", self.pool_size, 0)
        if not 0 < self.gamma <= 1:
            raise ValueError(f"TrainConfig.gamma must be in (0, 1], got {self.gamma!r}")
        if self.bc_planner:
            from agents.policies import SCRIPTED

            check_choice("TrainConfig", "bc_planner", self.bc_planner, tuple(SCRIPTED))
            if self.algo != "ppo" or self.arch != "viewpoint":
                raise ValueError(
                    "TrainConfig.bc_planner needs algo='ppo' and arch='viewpoint', got "
                    f"algo={self.algo!r}, arch={self.arch!r}"
                )
            check_int("TrainConfig", "bc_episodes", self.bc_episodes, 1)
            check_int("TrainConfig", "bc_epochs", self.bc_epochs, 1)
        if self.prior_scale < 0:
            raise ValueError(f"TrainConfig.prior_scale must be >= 0, got {self.prior_scale!r}")
        if self.prior_scale and (self.algo != "ppo" or self.arch != "viewpoint"):
            raise ValueError(
                "TrainConfig.prior_scale needs algo='ppo' and arch='viewpoint', got "
                f"algo={self.algo!r}, arch={self.arch!r}"
            )
        if self.prior_scale and self.bc_planner:
            raise ValueError(
                "TrainConfig.prior_scale and bc_planner exclude each other: a residual policy "
                f"starts at its planner already (got prior_scale={self.prior_scale!r}, "
                f"bc_planner={self.bc_planner!r})"
            )
        if self.prior_planner:
            if not self.prior_scale:
                raise ValueError("TrainConfig.prior_planner needs prior_scale > 0")
            from agents.policies.infogain import InfoGainPolicy

            try:
                InfoGainPolicy(**self.prior_planner)
            except TypeError as e:
                raise ValueError(f"TrainConfig.prior_planner: {e}") from None
        if self.n_envs * self.n_steps % self.batch_size and self.algo == "ppo":
            raise ValueError("batch_size must divide n_envs * n_steps")

    def with_resolved_prior(self) -> TrainConfig:
        """This config with ``prior_planner`` filled in from ``infogain``'s defaults where a
        residual policy (``prior_scale > 0``) leaves it empty."""
        if not self.prior_scale:
            return self
        from agents.policies.infogain import default_settings

        return replace(self, prior_planner={**default_settings(), **self.prior_planner})
