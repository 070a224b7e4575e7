"""CKA per layer over fine-tuning (FPC's representation analysis, the Fig. 12 shape): linear CKA
of every layer of actor and critics against the pre-trained networks on fixed states of the
pre-trained stages, mean over seeds, one panel per method and network — one figure per setting.

    python analysis/fpc_fig12.py RESULTS_DIR [OUT_DIR]
"""

from __future__ import annotations

from _results import results_and_out

from forgetting_bench.report import figures
from forgetting_bench.testbeds.robotic import figures as robotic_figures
from forgetting_bench.testbeds.robotic import report as robotic

if __name__ == "__main__":
    results, out, _ = results_and_out(__doc__)
    for index, setting in enumerate(robotic.find_settings(results)):
        path = out / f"fpc_fig12_{index}.png"
        figures.save_figure(
            robotic_figures.plot_cka(robotic.cka_curves(results, setting), setting.name), path
        )
        print(path)
