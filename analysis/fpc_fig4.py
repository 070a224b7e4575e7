"""FPC Fig. 4's shape: the pre-trained stages' states (PCA of the probe states) coloured by the
log-likelihood the fine-tuned policy gives π_pre's actions there, per method, at evenly spaced
evaluation points (the lowest seed all methods share) — one figure per setting.

    python analysis/fpc_fig4.py RESULTS_DIR [OUT_DIR] [--steps 4] [--key prior_loglik|expert_loglik]
"""

from __future__ import annotations

import argparse

from _results import results_and_out

from forgetting_bench.report import figures
from forgetting_bench.testbeds.robotic import figures as robotic_figures
from forgetting_bench.testbeds.robotic import report as robotic

if __name__ == "__main__":

    def options(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--steps", type=int, default=4, help="evaluation points shown")
        parser.add_argument(
            "--key", choices=("prior_loglik", "expert_loglik"), default="prior_loglik"
        )

    results, out, args = results_and_out(__doc__, options)
    for index, setting in enumerate(robotic.find_settings(results)):
        scatter = robotic.loglik_scatter(results, setting, args.steps, args.key)
        if scatter is None:
            print(f"{setting.name}: no per-state probes recorded (arrays.npz)")
            continue
        path = out / f"fpc_fig4_{index}.png"
        figures.save_figure(
            robotic_figures.plot_loglik_pca(scatter, f"{setting.name} ({args.key})"), path
        )
        print(path)
