"""Why does fine-tuning lose the pre-trained stage within its first updates? Measured, not guessed.

Runs the real cells of ``--matrix`` (default ``main:laptop``: drawer-close → push-wall, push-wall
pre-trained) for ``--methods`` on ``--seed``, and at each of ``--at`` (environment steps of
fine-tuning; SAC's updates begin at ``learning_starts``) writes one row per method of what the
pre-trained stage's part of the agent looks like (``--out``, a CSV):

- ``alpha`` (each stage's, if per stage), the push-wall success of the deterministic policy on
  ``--episodes`` held-out layouts, and of two hybrids that say *which parameters* carry the loss:
  ``success_head_restored`` (the current trunk with π_pre's push-wall head) and
  ``success_trunk_restored`` (π_pre's trunk with the current push-wall head);
- the relative displacement ‖θ − θ_pre‖/‖θ_pre‖ of the trunk, of the push-wall head and of the
  drawer-close head;
- on push-wall probe states: the mean |tanh μ − tanh μ_pre|, the mean log-std against π_pre's,
  KL(π_pre ‖ π) (pre-tanh);
- the critic at π_pre's mean action against other actions: the share of uniform random actions
  it rates above π_pre's, how far above on average (``q_random_minus_pre``), and the cosine of
  its action gradient ∂Q/∂a at π_pre's action with the direction to the expert's action;
- the share of push-wall transitions in the replay buffer.

    python analysis/push_wall_diagnosis.py --out diagnosis.csv [--matrix main:laptop]
        [--seed 0] [--methods finetune,l2,ewc,em,kl] [--at 0,1000,1100,1250,1500,2000]
        [--set pretrain=bc+critic+sac]

``--set KEY=VALUE`` overrides a robotic parameter of the cells (repeatable), to compare
protocols on the same seed.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from forgetting_bench.errors import ForgettingBenchError
from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.metrics.probes import kl_from_prior
from forgetting_bench.seeding import derive_seed
from forgetting_bench.testbeds.robotic.check import run_episode
from forgetting_bench.testbeds.robotic.run import FamilyLearner, RoboticConfig
from forgetting_bench.threads import torch_threads


def _head_rows(actor, stage: int) -> slice:
    out = actor.heads.out_dim
    return slice(stage * out, (stage + 1) * out)


def _displacement(actor, prior, stage_rows: dict[str, slice]) -> dict[str, float]:
    now, then = dict(actor.named_parameters()), dict(prior.named_parameters())
    trunk = [n for n in now if n.startswith("trunk.")]
    rel = {"trunk": _rel([now[n] for n in trunk], [then[n] for n in trunk])}
    for name, rows in stage_rows.items():
        rel[name] = _rel(
            [now["heads.linear.weight"][rows], now["heads.linear.bias"][rows]],
            [then["heads.linear.weight"][rows], then["heads.linear.bias"][rows]],
        )
    return {f"moved_{k}": v for k, v in rel.items()}


@torch.no_grad()
def _rel(now: list[torch.Tensor], then: list[torch.Tensor]) -> float:
    diff = sum(float(((a - b) ** 2).sum()) for a, b in zip(now, then, strict=True))
    norm = sum(float((b**2).sum()) for b in then)
    return (diff / norm) ** 0.5


def _hybrid(base, donor, rows: slice, part: str):
    """``base``'s actor with ``donor``'s push-wall head (``part="head"``) or trunk (``"trunk"``)."""
    actor = copy.deepcopy(base)
    with torch.no_grad():
        if part == "head":
            for name in ("weight", "bias"):
                getattr(actor.heads.linear, name)[rows] = getattr(donor.heads.linear, name)[rows]
        else:
            actor.trunk.load_state_dict(donor.trunk.state_dict())
    return actor


def _success(actor, env, stage: int, seeds: list[int]) -> float:
    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return actor(torch.as_tensor(obs[None], dtype=torch.float32), True)[0].numpy()

    return float(np.mean([
        run_episode(env, act, s, start_stage=stage, end_stage=stage + 1)[0]["success"]
        for s in seeds
    ]))  # fmt: skip


@torch.no_grad()
def _policy_probe(actor, prior, obs: torch.Tensor) -> dict[str, float]:
    mean, log_std, _ = actor.get_action_dist_params(obs)
    mean0, log_std0, _ = prior.get_action_dist_params(obs)
    return {
        "action_shift": float((torch.tanh(mean) - torch.tanh(mean0)).abs().mean()),
        "log_std": float(log_std.mean()),
        "log_std_pre": float(log_std0.mean()),
        "kl_prior": kl_from_prior(prior, actor, obs),  # KL(π_pre ‖ π), pre-tanh, as a cell's
    }


def _critic_probe(model, prior, obs: torch.Tensor, expert: torch.Tensor, rng) -> dict[str, float]:
    with torch.no_grad():
        a_pre = prior(obs, deterministic=True)
    a = a_pre.clone().requires_grad_(True)
    q = torch.cat(model.critic(obs, a), 1).min(1)[0]
    (grad,) = torch.autograd.grad(q.sum(), a)
    toward = expert - a_pre
    cosine = torch.nn.functional.cosine_similarity(grad, toward, dim=1)
    samples = 16
    random = torch.as_tensor(rng.uniform(-1, 1, (samples, *a_pre.shape)), dtype=torch.float32)
    with torch.no_grad():
        q_random = torch.stack([
            torch.cat(model.critic(obs, r), 1).min(1)[0] for r in random
        ])  # fmt: skip
    q = q.detach()
    return {
        "q_pre": float(q.mean()),
        "q_random_minus_pre": float((q_random - q).mean()),
        "share_random_above_pre": float((q_random > q).float().mean()),
        "grad_cosine_to_expert": float(cosine.mean()),
        "grad_norm": float(grad.norm(dim=1).mean()),
    }


def _alphas(model) -> dict[str, float]:
    if model.log_ent_coef is None:
        return {"alpha": float(model.ent_coef_tensor)}
    values = torch.exp(model.log_ent_coef.detach()).flatten().tolist()
    if len(values) == 1:
        return {"alpha": values[0]}
    return {f"alpha_stage{k}": v for k, v in enumerate(values)}


def diagnose(config: RoboticConfig, seed: int, method, at: list[int], episodes: int) -> list[dict]:
    learner = FamilyLearner(config, seed, method)
    learner.start()
    model, prior = learner.model, learner.prior.actor
    env = learner.env
    known = env.stage_names.index("push-wall") if "push-wall" in env.stage_names else 1
    rows_pw = _head_rows(prior, known)
    stage_rows = {"pw_head": rows_pw, "dc_head": _head_rows(prior, 1 - known)}
    mine = torch.as_tensor(learner.probes.stages == known)
    obs, expert = learner.probes.observations[mine], learner.probes.expert_actions[mine]
    seeds = [derive_seed(seed, "diagnosis", e) for e in range(episodes)]
    rng = np.random.default_rng(derive_seed(seed, "diagnosis-actions"))
    rows, done = [], 0
    for step in at:
        if step > done:
            episode = derive_seed(seed, "diagnosis-episode", step)
            learner.learn(step - done, episode, first=done == 0)
            done = step
        actor = model.actor
        row = {"method": method.name, "seed": seed, "step": step, **_alphas(model)}
        row["success"] = _success(actor, env, known, seeds)
        row["success_head_restored"] = _success(_hybrid(actor, prior, rows_pw, "head"), env,
                                                known, seeds)  # fmt: skip
        row["success_trunk_restored"] = _success(_hybrid(actor, prior, rows_pw, "trunk"), env,
                                                 known, seeds)  # fmt: skip
        row |= _displacement(actor, prior, stage_rows)
        row |= _policy_probe(actor, prior, obs)
        row |= _critic_probe(model, prior, obs, expert, rng)
        buffer = model.replay_buffer
        n = buffer.buffer_size if buffer.full else buffer.pos
        one_hot = buffer.observations[:n, 0, env.one_hot_slice]
        row["buffer_share_pw"] = float((one_hot.argmax(1) == known).mean()) if n else 0.0
        rows.append(row)
        print({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--matrix", default="main:laptop")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", default="finetune,l2,ewc,em,kl")
    parser.add_argument("--at", default="0,1000,1100,1250,1500,2000")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    try:
        matrix, preset = load_matrix(args.matrix)
        cells = {
            c.method: c for c in matrix.cells(preset) if c.testbed == "robotic" and c.seed == 0
        }
        methods = args.methods.split(",")
        if unknown := [m for m in methods if m not in cells]:
            sys.exit(f"error: methods {unknown} not in {args.matrix}; valid: {', '.join(cells)}")
        at = sorted(int(s) for s in args.at.split(","))
        rows = []
        for name in methods:
            cell = cells[name]
            overrides = dict(item.split("=", 1) for item in args.set)
            fields = cell.config.__dict__ | {k: _parse(v) for k, v in overrides.items()}
            config = RoboticConfig(**fields)
            with torch_threads(config.threads):
                rows += diagnose(config, args.seed, cell.method_config, at, args.episodes)
    except ForgettingBenchError as error:
        sys.exit(f"error: {error}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(args.out, index=False)


def _parse(value: str):
    if value in ("true", "false"):
        return value == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


if __name__ == "__main__":
    main()
