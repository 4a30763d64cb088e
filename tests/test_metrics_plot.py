"""The learning-curve PNG: a real image, and at most one figure left in memory, so that a process that plots at every
checkpoint (the learner node, the trainer) does not pile up figures until the garbage collector's next full pass."""

import gc

from matplotlib.figure import Figure
from PIL import Image

from learner.metrics import plot_learning_curve


def live_figures() -> int:
    return sum(isinstance(obj, Figure) for obj in gc.get_objects())


def test_plotting_again_and_again_leaves_no_figure_behind(tmp_path):
    rows = [
        {"global_step": 1024 * i, "charts/success_rate": i / 20, "charts/episodic_return": 10.0 * i} for i in range(20)
    ]
    rows[-1]["eval/success_rate"] = 0.9
    png = tmp_path / "learning_curve.png"
    before = live_figures()
    gc.disable()  # only an explicit collection runs: a figure the plot leaves to the collector stays counted
    try:
        for _ in range(3):
            plot_learning_curve(rows, png, "FrankaReach")
        assert live_figures() <= before + 1  # the last one, freed by the next plot's collection
    finally:
        gc.enable()
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size == (1100, 400)
