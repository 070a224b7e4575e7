"""FPC Fig. 3's shape: success during fine-tuning per method, for the whole sequence and for each
stage evaluated on its own (the pre-trained stages' curves show forgetting), mean over seeds
with 90% bootstrap bands — one figure per setting of a RoboticSequence results directory.

    python analysis/fpc_fig3.py RESULTS_DIR [OUT_DIR]    (e.g. after `run main:quick`)
"""

from __future__ import annotations

from _results import results_and_out

from forgetting_bench.report import figures
from forgetting_bench.testbeds.robotic import report as robotic

if __name__ == "__main__":
    results, out, _ = results_and_out(__doc__)
    for index, setting in enumerate(robotic.find_settings(results)):
        path = out / f"fpc_fig3_{index}.png"
        panels = robotic.success_panels(results, setting)
        figures.save_figure(figures.plot_method_curves(panels, setting.name), path)
        print(path)
