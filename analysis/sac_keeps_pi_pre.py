"""Does SAC keep π_pre on its own stage? SAC on the pre-trained stages alone, from π_pre.

The control for :mod:`push_wall_diagnosis`: if SAC's updates lose the pre-trained stage when no
new stage is trained at all, fine-tuning's loss of it is not CLOSE overwriting FAR. Each
``--variant`` starts from ``main:laptop``'s pre-training of ``--seed`` (BC, the critic fitted to
the BC policy) and runs SAC on push-wall alone, every ``--every`` steps writing the push-wall
success of the deterministic policy (5 held-out layouts), α, the actor's log-std, and the
critic at π_pre's mean action (the cosine of ∂Q/∂a with the direction to the expert's action,
the share of uniform random actions rated above π_pre's) to ``--out`` (a CSV):

- ``phase:<λ>:<target>``: pre-training method ``bc+critic+sac`` (the package's SAC phase: the
  replay buffer started with π_pre's episodes, BC of coefficient λ decayed linearly to 0 by the
  phase's middle, one α per stage tuned towards SB3's −|A| (``sac``) or π_pre's own entropy
  (``prior``)), ``--steps`` steps; its rows are the phase's own evaluations;
- ``warmup:<n>[:<σ>]``: the critic alone for ``n`` steps (the actor and α frozen: SAC's TD
  update on π_pre's own sampled actions, and with σ on as many transitions again of π_pre's
  episodes with Gaussian action noise σ, so that the critic sees actions π_pre does not take),
  then SAC whole for ``--steps`` − n.

    python analysis/sac_keeps_pi_pre.py --out sac.csv --variant phase:0:sac --variant warmup:3000
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from stable_baselines3.common.logger import Logger

from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import cache_dir
from forgetting_bench.testbeds.robotic.env import make_robotic_sequence
from forgetting_bench.testbeds.robotic.pretrained import PretrainConfig, pretrain
from forgetting_bench.testbeds.robotic.pretraining import (
    Transitions,
    collect_transitions,
    stage_success,
)
from forgetting_bench.threads import torch_threads

BASE = dict(sequence="drawer-close-push-wall", width=128, depth=4)
"""``main:laptop``'s pre-training (its other settings are the defaults)."""


def _critic(model, prior, obs: torch.Tensor, expert: torch.Tensor, seed: int) -> dict:
    with torch.no_grad():
        a_pre = prior(obs, deterministic=True)
    a = a_pre.clone().requires_grad_(True)
    q = torch.cat(model.critic(obs, a), 1).min(1)[0]
    (gradient,) = torch.autograd.grad(q.sum(), a)
    cosine = torch.nn.functional.cosine_similarity(gradient, expert - a_pre, dim=1).mean()
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        draws = torch.as_tensor(rng.uniform(-1, 1, (8, *a_pre.shape)), dtype=torch.float32)
        above = torch.stack([torch.cat(model.critic(obs, d), 1).min(1)[0] > q for d in draws])
        shift = (model.actor(obs, deterministic=True) - a_pre).abs().mean()
        _, log_std, _ = model.actor.get_action_dist_params(obs)
    return {
        "grad_cosine_to_expert": float(cosine),
        "share_random_above_pre": float(above.float().mean()),
        "action_shift": float(shift), "log_std": float(log_std.mean()),
        "alpha": float(model.ent_coefs(obs).mean()),
    }  # fmt: skip


def phase(seed: int, coef: float, target: str, steps: int, every: int) -> list[dict]:
    config = PretrainConfig(**BASE, method="bc+critic+sac", sac_steps=steps, eval_every=every,
                            sac_bc_coef=coef, ent_coef_per_stage=True, target_entropy=target,
                            seed=seed)  # fmt: skip
    summary = pretrain(config, cache_dir()).summary
    return [
        {"step": row["steps"], "success": row["success"][0], "alpha": row["alpha_stage1"],
         "log_std": row["log_std_stage1"]}
        for row in summary["sac_phase"]
    ]  # fmt: skip


def warmup(seed: int, frozen: int, noise: float, steps: int, every: int) -> list[dict]:
    artefact = pretrain(PretrainConfig(**BASE, method="bc+critic", seed=seed), cache_dir())
    env = make_robotic_sequence(BASE["sequence"], stages="pretrained")
    eval_env = make_robotic_sequence(BASE["sequence"], stages="pretrained")
    model = artefact.load(env, learning_starts=0)
    model.set_logger(Logger(None, []))
    data = artefact.transitions()
    buffered = data
    if noise > 0:
        rng = np.random.default_rng(derive_seed(seed, "sac-keeps-pi-pre/noise"))

        def noisy(obs: np.ndarray) -> np.ndarray:
            action = model.predict(obs, deterministic=False)[0]
            return np.clip(action + rng.normal(0, noise, action.shape), -1, 1)

        seeds = (derive_seed(seed, "sac-keeps-pi-pre/episodes", i) for i in range(10_000))
        parts = []
        while sum(map(len, parts)) < len(data):
            parts.append(collect_transitions(env, noisy, [next(seeds)]))
        buffered = Transitions.concatenate([data, *parts])
    for t in range(len(buffered)):
        model.replay_buffer.add(
            buffered.observations[t : t + 1], buffered.next_observations[t : t + 1],
            buffered.actions[t : t + 1], buffered.rewards[t : t + 1],
            buffered.terminals[t : t + 1],
            [{"TimeLimit.truncated": False}],
        )  # fmt: skip
    prior = copy.deepcopy(model.actor)
    obs, expert = torch.as_tensor(data.observations), torch.as_tensor(data.expert_actions)
    layouts = [derive_seed(seed, "sac-keeps-pi-pre", i) for i in range(5)]
    optimizer, actor = model.ent_coef_optimizer, list(model.actor.parameters())

    def row(step: int) -> dict:
        success = stage_success(model.actor, eval_env, layouts)[0]
        return {"step": step, "success": success, **_critic(model, prior, obs, expert, step)}

    rows, done = [row(0)], 0
    while done < steps:
        learning = done >= frozen
        for param in actor:
            param.requires_grad_(learning)
        # α frozen too: SB3's SAC takes its fixed coefficient when it has no α optimiser.
        model.ent_coef_optimizer = optimizer if learning else None
        model.ent_coef_tensor = torch.exp(model.log_ent_coef.detach())[0]
        model.learn(every, reset_num_timesteps=done == 0)
        done += every
        rows.append(row(done))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument(
        "--variant",
        action="append",
        required=True,
        help="phase:<bc coef>:<sac|prior> or warmup:<critic-only steps>",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=6_000)
    parser.add_argument("--every", type=int, default=1_000)
    args = parser.parse_args()  # fmt: skip
    runs = [_parse(variant) for variant in args.variant]  # every one checked before any runs
    rows = []
    with torch_threads(1):
        for variant, (kind, values) in zip(args.variant, runs, strict=True):
            if kind == "phase":
                found = phase(args.seed, *values, args.steps, args.every)
            else:
                found = warmup(args.seed, *values, args.steps, args.every)
            rows += [{"variant": variant, "seed": args.seed, **r} for r in found]
            print(pd.DataFrame(rows[-len(found) :]).round(3).to_string(index=False), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(args.out, index=False)


def _parse(variant: str) -> tuple[str, tuple]:
    kind, *values = variant.split(":")
    try:
        if kind == "phase" and len(values) == 2 and values[1] in ("sac", "prior"):
            return kind, (float(values[0]), values[1])
        if kind == "warmup" and len(values) in (1, 2):
            return kind, (int(values[0]), float(values[1]) if len(values) == 2 else 0.0)
    except ValueError:
        pass
    valid = "phase:<λ>:<sac|prior>, warmup:<steps>[:<σ>]"
    sys.exit(f"error: invalid --variant {variant!r}; valid: {valid}")


if __name__ == "__main__":
    main()
