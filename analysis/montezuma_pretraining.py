"""How fast RND-PPO learns Room 7 from Room 7 starts (issue 15, part 3): the pre-training of
``MontezumaConfig``'s defaults, its episodes confined to the FAR rooms (the testbed's
``pretraining_env``), with both rooms' probes every ``--every`` steps, for each seed of
``--seeds``. Writes ``OUT/pretraining.csv`` (seed, step, Room 1's and Room 7's success) as it
goes, and a checkpoint of each seed's agent at every probe point (``OUT/checkpoints/seed<k>``,
the newest two kept): a rerun resumes from it, so a killed run loses at most one interval and a
larger ``--steps`` extends a finished curve. The probes act on generators of their own, so the
curve is the same whether or not it was interrupted.

    python analysis/montezuma_pretraining.py [--seeds 0] [--steps 204800] [--every 20480]
        [--out montezuma-pretraining]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd
import torch

from forgetting_bench import registry
from forgetting_bench.agents.families import RND_FAMILY
from forgetting_bench.config import to_dict
from forgetting_bench.runs.checkpoints import Checkpoints
from forgetting_bench.runs.generators import own_generators
from forgetting_bench.seeding import derive_seed
from forgetting_bench.storage import atomic_write_text
from forgetting_bench.testbeds import discrete
from forgetting_bench.testbeds.montezuma.run import MontezumaConfig

CSV = "pretraining.csv"
SETTINGS = "curve.json"


def curve(config: MontezumaConfig, seed: int, steps: int, every: int, out: Path) -> None:
    """Seed ``seed``'s curve to ``steps``, from its newest checkpoint in ``out`` if any: its
    rows join ``out/pretraining.csv`` (rows past that checkpoint are computed again)."""
    checkpoints = Checkpoints(out / "checkpoints" / f"seed{seed}")
    csv = out / CSV
    rows = pd.read_csv(csv).to_dict("records") if csv.is_file() else []
    env = config.pretraining_env()
    latest = checkpoints.latest()
    if latest is None:
        torch.manual_seed(seed)
        model = discrete.fresh_agent(config, seed, "CnnPolicy", env, "pretrain")
        first = 0
    else:
        done, directory = latest
        finetune = registry.methods["finetune"].configure("finetune", {})
        model = RND_FAMILY.resume(directory, env, finetune, seed=seed)
        first = done + every
    rows = [r for r in rows if r["seed"] != seed or r["step"] < first]
    for step in range(first, steps + 1, every):
        if step:
            episodes = derive_seed(seed, "analysis/montezuma-pretraining", step)
            RND_FAMILY.learn(model, every, episodes, first=step == every)
        with own_generators(derive_seed(seed, "analysis/montezuma-probe-actions", step)):
            room1, room7 = config.part_success(model, derive_seed(seed, "analysis/montezuma-probe"))
        rows.append({"seed": seed, "step": step, "room1": room1, "room7": room7})
        print(rows[-1], flush=True)
        ordered = sorted(rows, key=lambda r: (r["seed"], r["step"]))
        atomic_write_text(csv, pd.DataFrame(ordered).to_csv(index=False))
        with checkpoints.write(step) as directory:
            RND_FAMILY.save(model, directory)


def check_settings(out: Path, settings: dict) -> None:
    """``out`` keeps the settings of the curve it holds: a rerun with another config or
    ``--every`` would mix two curves, and is refused in one line."""
    path = out / SETTINGS
    if not path.is_file():
        atomic_write_text(path, json.dumps(settings, indent=2, sort_keys=True) + "\n")
        return
    earlier = json.loads(path.read_text(encoding="utf-8"))
    keys = settings.keys() | earlier.keys()
    changed = sorted(k for k in keys if earlier.get(k) != settings.get(k))
    if changed:
        raise SystemExit(
            f"error: {out} holds a curve with other settings ({', '.join(changed)}: "
            f"{[earlier.get(k) for k in changed]} there, {[settings.get(k) for k in changed]} "
            "asked); valid: the same settings, or another --out"
        )


def main(argv: list[str] | None = None, config: MontezumaConfig | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--steps", type=int, default=204_800)
    parser.add_argument("--every", type=int, default=20_480)
    parser.add_argument("--out", type=Path, default=Path("montezuma-pretraining"))
    args = parser.parse_args(argv)
    if args.every < 1 or args.steps < 0:
        parser.error(f"invalid --steps {args.steps} / --every {args.every}; valid: >= 0 / >= 1")
    torch.set_num_threads(1)
    config = config or MontezumaConfig()
    args.out.mkdir(parents=True, exist_ok=True)
    check_settings(args.out, {"every": args.every, "config": to_dict(config)})
    for seed in map(int, args.seeds.split(",")):
        curve(config, seed, args.steps, args.every, args.out)


if __name__ == "__main__":
    main(sys.argv[1:])
