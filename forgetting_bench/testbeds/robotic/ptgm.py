"""PTGM (Yuan et al., ICLR 2024) as a method of the RoboticSequence testbed (issue 13): ``ptgm``.

A ``ptgm`` cell runs PTGM's whole pipeline on the config's sequence and is measured as every
other method is:

1. **Play data**: ``pretrain_episodes`` episodes of the sequence (:mod:`.play`), seeded by the
   cell's seed, from the artefact cache: the data that ``pretrain = "play"`` clones into π_pre
   for the BC-finetune baseline of the same seed (so the config must say ``play`` or
   ``play+critic``: the two share the data, and the cells one setting).
2. **Models** (:func:`ptgm_models`, cached under ``<cache>/ptgm-models/<key>/``): the goal
   clusters, the goal-conditioned low-level policy and the goal prior
   (:func:`forgetting_bench.ptgm.models.train_models`), each seeded by the cell's seed; the key
   hashes the play data's key, the models' configs, the code of :data:`CODE` and the versions of
   :data:`PACKAGES`.
3. **The high level** (:mod:`forgetting_bench.ptgm.high_level`): the sequence's stitched env
   wrapped so that an action is a goal the frozen low level pursues for ``k`` steps; the agent is
   the config's ``agent``: ``sac`` is DiscreteSAC with KL(π_θ ‖ π_ψ) in place of the entropy,
   held at δ = ``target_kl`` (0.7, PTGM Table 2), ``gradient_steps`` updates per high-level
   step (10, PTGM Table 2), AdamW, started from the prior (PTGM Kitchen); ``ppo`` is PriorKLPPO
   with the reward r − α·KL(π_ψ ‖ π_θ), 5 epochs per rollout, started fresh (PTGM Minecraft);
   ``init`` (``"paper"``, ``"prior"``, ``"fresh"``) overrides the start. Without clustering it
   is SB3's SAC on a continuous goal with KL(π_θ ‖ π_ψ) to a Gaussian goal prior in place of
   the entropy (PPO: no prior). The low level's relabelling window is the cell's k, so each k
   has a low level trained on its offsets k … 1.
4. **Training**: ``steps`` environment steps in chunks of ``eval_every``, each chunk
   ``eval_every // k`` high-level steps from a new seeded episode, checkpointed between chunks.
   A high-level step at an episode's end takes fewer than k steps, so a cell takes at most
   ``steps`` environment steps; ``env_steps`` records how many it took. The SAC high level
   learns after ``learning_starts // k`` high-level steps (uniformly random goals until then);
   the PPO one collects one rollout per chunk.
5. **Evaluation**: the success of the whole sequence and of each stage on its own, on the same
   episodes as every other method's (:func:`~.learner.success_row`), the high level acting by a
   sample of its policy (and once by its most probable goal, ``*_det``) and the low level by its
   mean action.
6. **Probes** on ``probe_states`` states of the play data (drawn once per run seed):
   ``kl_prior``, KL(π_ψ ‖ π_θ) (the direction of the other methods' ``kl_prior``, π_ψ in
   π_pre's place; PTGM Minecraft's penalty), and ``kl_policy_prior``, KL(π_θ ‖ π_ψ) (what the
   SAC high level's α holds at δ); linear CKA of every hidden layer against the high level as
   training began (the prior-initialised policy by default): ``cka/actor.layer<j>``,
   ``cka/critic.qf<i>.layer<j>`` (SAC's critics), ``cka/critic.layer<j>`` (PPO's value net).
   No log-likelihood of the scripted expert: the high level's actions are goals.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import Tensor, nn

from forgetting_bench import registry
from forgetting_bench.agents.acting import acting
from forgetting_bench.agents.discrete_sac import DiscreteSACPolicy
from forgetting_bench.agents.prior_sac import PriorSACPolicy
from forgetting_bench.agents.training_state import load_training_state
from forgetting_bench.config import require
from forgetting_bench.errors import ConfigError
from forgetting_bench.methods import MethodConfig
from forgetting_bench.metrics.probes import cka_per_layer
from forgetting_bench.provenance import code_fingerprint, package_versions
from forgetting_bench.ptgm.goals import GoalSpace
from forgetting_bench.ptgm.high_level import HighLevelConfig, high_level_env, make_agent
from forgetting_bench.ptgm.low_level import LowLevelConfig
from forgetting_bench.ptgm.models import FILES as MODEL_FILES
from forgetting_bench.ptgm.models import PTGMModels, train_models
from forgetting_bench.ptgm.prior import PriorConfig
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_text, cached_build, content_key
from forgetting_bench.testbeds.robotic.env import make_robotic_sequence
from forgetting_bench.testbeds.robotic.learner import Learner, evaluation_seeds, success_row
from forgetting_bench.testbeds.robotic.play import PlayConfig, play_data

if TYPE_CHECKING:
    from forgetting_bench.testbeds.robotic.run import RoboticConfig

CODE = (
    "seeding.py", "regularisers/functional.py",
    *(f"ptgm/{name}.py" for name in ("data", "goals", "low_level", "prior", "training", "models")),
)  # fmt: skip
"""The package code PTGM's models depend on (its fingerprint is in their key): the low level's
spread loss, and the ``ptgm`` modules that train the models."""

PACKAGES = ("numpy", "scikit-learn", "torch")
"""The distributions whose versions shape the models (t-SNE and K-Means are scikit-learn's)."""

CACHE_FOLDER = "ptgm-models"
"""The folder of the artefact cache that holds PTGM's models."""

STATE = "ptgm.json"
"""The file of a checkpoint that holds the environment steps taken so far."""


@dataclass(frozen=True)
class ModelsConfig:
    """How a cell's PTGM models are trained: what their cache key hashes."""

    play: PlayConfig
    n_clusters: int | None
    """N, or None without clustering (no clusters and no prior)."""
    low_level: LowLevelConfig
    prior: PriorConfig
    cluster_sample: int
    seed: int
    """The clustering's seed (the low level's and the prior's are in their configs)."""

    @classmethod
    def of(cls, config: RoboticConfig, high: HighLevelConfig, seed: int) -> ModelsConfig:
        return cls(
            PlayConfig(sequence=config.sequence, episodes=config.pretrain_episodes, seed=seed),
            high.n_clusters if high.clustering else None, high.low_level, high.prior,
            high.cluster_sample, high.seed,
        )  # fmt: skip

    def key_inputs(self) -> dict[str, Any]:
        """Every field, the play data's key inputs, the fingerprint of :data:`CODE` and the
        versions of :data:`PACKAGES`."""
        return {
            "config": asdict(self),
            "play": self.play.key_inputs(),
            "code": {"modules": list(CODE), "fingerprint": code_fingerprint(*CODE)},
            "packages": package_versions(*PACKAGES),
        }

    @property
    def key(self) -> str:
        return content_key(self.key_inputs())


def ptgm_models(config: ModelsConfig, cache: Path) -> PTGMModels:
    """The models of ``config``: from ``cache/ptgm-models/<key>/`` if whole there, else trained
    now on the play data (itself from the cache, or generated); one builder per key, a damaged
    entry rebuilt (saying so on stderr), as the pre-trained agents are."""
    path = cached_build(
        Path(cache) / CACHE_FOLDER, config.key, MODEL_FILES,
        lambda out: _build(config, cache, out), "PTGM models",
    )  # fmt: skip
    return PTGMModels.load(path)


def _build(config: ModelsConfig, cache: Path, out: Path) -> None:
    start = time.perf_counter()
    data = play_data(config.play, cache).load()
    c = config
    models = train_models(
        data, GoalSpace.of(data), c.n_clusters, c.low_level, c.prior, c.seed, c.cluster_sample
    )
    inputs = config.key_inputs()
    models.summary.update(
        wall_seconds=round(time.perf_counter() - start, 2), key=content_key(inputs),
        key_inputs=inputs,
    )  # fmt: skip
    models.save(out)


def high_level_config(config: RoboticConfig, method: MethodConfig, seed: int) -> HighLevelConfig:
    """PTGM's settings for a cell: the method's parameters, the config's agent, and every model
    seeded by the cell's seed; the rest at :class:`HighLevelConfig`'s defaults."""
    p = method.params
    return HighLevelConfig(
        agent=config.agent, n_clusters=p["n_clusters"], k=p["k"], clustering=p["clustering"],
        use_prior=p["prior"], init_from_prior=INIT[p["init"]], target_kl=p["target_kl"],
        kl_coef=p["kl_coef"], gradient_steps=p["gradient_steps"], reward_scale=p["reward_scale"],
        low_level=LowLevelConfig(k_min=p["k"], k_max=p["k"], seed=seed),
        prior=PriorConfig(k=p["k"], seed=seed), seed=seed,
    )  # fmt: skip


INIT = {"paper": None, "prior": True, "fresh": False}
"""The method's ``init`` -> :attr:`HighLevelConfig.init_from_prior` (``"paper"``: the agent's
paper setting, SAC from the prior and PPO fresh)."""


AGENTS = {"sac": "DiscreteSAC (SAC without clustering)", "ppo": "PriorKLPPO (PPO without it)"}
"""The agent families a PTGM high level can be, and what each becomes."""


def check_ptgm(config: RoboticConfig, method: MethodConfig) -> None:
    """Refuse a PTGM cell the config cannot make, in one line naming the value."""
    name = method.name
    if config.agent not in AGENTS:
        valid = "; ".join(f"{agent}: {what}" for agent, what in AGENTS.items())
        raise ConfigError(f"method {name!r}: invalid agent={config.agent!r}; valid: {valid}")
    require(
        config.pretrain in ("play", "play+critic"),
        f"method {name!r} learns from play data: invalid pretrain={config.pretrain!r}; valid: "
        "'play' or 'play+critic' (its episodes: pretrain_episodes)",
    )
    try:
        high = high_level_config(config, method, 0)
    except ConfigError as error:
        raise ConfigError(f"method {name!r}: {error}") from None
    require(
        config.eval_every % high.k == 0,
        f"method {name!r}: invalid k={high.k}; valid: a divisor of eval_every={config.eval_every} "
        "(a chunk between evaluations is a whole number of high-level steps)",
    )
    require(
        config.agent == "sac" or config.eval_every // high.k >= 2,
        f"method {name!r}: eval_every={config.eval_every} // k={high.k} must be >= 2 high-level "
        "steps (PPO's rollout, one per chunk)",
    )


class PTGMLearner(Learner):
    """A ``ptgm`` cell's agent: the high level over the cached models (module docstring)."""

    def __init__(self, config: RoboticConfig, seed: int, method: MethodConfig, cache: Path) -> None:
        self.config, self.seed = config, seed
        self.high = high = high_level_config(config, method, seed)
        models_config = ModelsConfig.of(config, high, seed)
        self.models_key = models_config.key
        self.models = ptgm_models(models_config, cache)
        play = play_data(models_config.play, cache).load()
        rng = np.random.default_rng(derive_seed(seed, "probe-states"))
        keep = np.sort(rng.choice(len(play), min(config.probe_states, len(play)), replace=False))
        self.probe_observations = play.observations[keep]
        self.env = high_level_env(self.models, make_robotic_sequence(config.sequence), high)
        self.model = make_agent(high, self.env, self.models.prior, **self._agent_kwargs())
        self.reference = copy.deepcopy(self.model.policy)  # the high level as training begins
        self.probe_actions = None
        if isinstance(self.env.action_space, gym.spaces.Box) and not isinstance(
            self.reference, ActorCriticPolicy
        ):  # SAC on continuous goals: its critics are probed at the start's mean goals
            with torch.no_grad():
                obs = torch.as_tensor(self.probe_observations)
                self.probe_actions = self.reference.actor(obs, deterministic=True)

    def _agent_kwargs(self) -> dict[str, Any]:
        c, k = self.config, self.high.k
        if c.agent == "sac":
            return {"learning_starts": c.learning_starts // k, "buffer_size": c.buffer_size,
                    "device": "cpu"}  # fmt: skip
        rollout = c.eval_every // k
        return {"n_steps": rollout, "batch_size": min(64, rollout), "device": "cpu"}

    def start(self) -> None:
        """The agent made with the learner is the one training starts from."""

    def resume(self, directory: Path) -> None:
        self.model = load_training_state(type(self.model), directory, self.env, device="cpu")
        state = json.loads((directory / STATE).read_text(encoding="utf-8"))
        self.env.total_low_level_steps = int(state["env_steps"])

    def open_evaluation(self) -> None:
        self.eval_env = high_level_env(
            self.models, make_robotic_sequence(self.config.sequence), self.high
        )

    def learn(self, steps: int, episode_seed: int, first: bool) -> None:
        family = registry.families[self.config.agent]  # its training protocol (SB3's learn)
        family.learn(self.model, steps // self.high.k, episode_seed, first)

    def evaluate(self, step: int, known: list[int]) -> tuple[dict, np.ndarray | None]:
        seeds = evaluation_seeds(self.seed, self.config.eval_episodes)
        row = {"step": step, "env_steps": self.env.total_low_level_steps}
        with acting(self.model) as policy:
            row |= success_row(self.eval_env, policy, seeds)
        obs = torch.as_tensor(self.probe_observations)
        row |= prior_divergences(self.model.policy, obs)
        row |= high_level_cka(self.reference, self.model.policy, obs, self.probe_actions)
        return row, None

    def save(self, directory: Path) -> None:
        registry.families[self.config.agent].save(self.model, directory)
        atomic_write_text(
            directory / STATE, json.dumps({"env_steps": self.env.total_low_level_steps})
        )

    def summary(self) -> dict:
        return {"ptgm": {"models_key": self.models_key, **self.models.summary}}


@torch.no_grad()
def prior_divergences(policy: nn.Module, obs: Tensor) -> dict[str, float]:
    """Mean ``kl_prior`` = KL(π_ψ ‖ π_θ) and ``kl_policy_prior`` = KL(π_θ ‖ π_ψ) (nats, exact
    over the N goals; for a continuous goal the closed form of the pre-tanh Gaussians) at
    ``obs``, for a high level with a prior; none without one."""
    if isinstance(policy, PriorSACPolicy) and policy.prior is not None:
        forward, reverse = policy.prior_divergences(obs)
        return {"kl_prior": float(reverse.mean()), "kl_policy_prior": float(forward.mean())}
    if isinstance(policy, DiscreteSACPolicy) and policy.prior is not None:
        log_pi = policy.actor.log_probs(obs)
    elif hasattr(policy, "prior_log_probs"):
        log_pi = policy.action_log_probs(obs)
    else:
        return {}
    log_prior = policy.prior_log_probs(obs)

    def kl(log_p: Tensor, log_q: Tensor) -> float:  # per state >= 0 (float error aside)
        return float((log_p.exp() * (log_p - log_q)).sum(1).clamp(min=0).mean())

    return {"kl_prior": kl(log_prior, log_pi), "kl_policy_prior": kl(log_pi, log_prior)}


@torch.no_grad()
def high_level_cka(
    reference: nn.Module, policy: nn.Module, obs: Tensor, actions: Tensor | None = None
) -> dict[str, float]:
    """Linear CKA of every hidden layer's post-activation output at ``obs`` between ``policy``
    and ``reference`` (the same high level as training began): ``cka/actor.layer<j>``, and the
    critics' ``cka/critic.qf<i>.layer<j>`` (SAC; a continuous one's at ``actions``) or the value
    net's ``cka/critic.layer<j>`` (PPO)."""
    row = {}
    current = _networks(policy, obs, actions)
    for name, (network, inputs) in _networks(reference, obs, actions).items():
        cka = cka_per_layer(network, current[name][0], lambda net, x=inputs: net(x))
        row |= {f"cka/{name}.layer{j}": value for j, value in enumerate(cka.values(), 1)}
    return row


def _networks(
    policy: nn.Module, obs: Tensor, actions: Tensor | None
) -> dict[str, tuple[nn.Module, Tensor]]:
    """The high level's MLPs by probe name, each with its input at ``obs`` (the policies'
    features extractor is SB3's ``Flatten``, the identity on these vectors)."""
    if isinstance(policy, ActorCriticPolicy):  # PPO, PriorKLPPO
        extractor = policy.mlp_extractor
        return {"actor": (extractor.policy_net, obs), "critic": (extractor.value_net, obs)}
    if isinstance(policy, DiscreteSACPolicy):
        found = {"actor": (policy.actor.logits_net, obs)}
        critic_input = obs
    else:  # SB3's SAC on continuous goals
        assert actions is not None
        found = {"actor": (policy.actor.latent_pi, obs)}
        critic_input = torch.cat([obs, actions], dim=1)
    for i, q in enumerate(policy.critic.q_networks):
        found[f"critic.qf{i}"] = (q, critic_input)
    return found
