import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from momoprt_torch.io import read_image
from momoprt_torch.plotting import save_figure


def test_save_figure_writes_closes_and_creates_parents(tmp_path):
    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [1, 0])
    before = len(plt.get_fignums())
    path = save_figure(fig, tmp_path / "a" / "b" / "plot.png", dpi=50)
    assert path.exists() and len(plt.get_fignums()) == before - 1
    assert read_image(path).shape[:2] == (50, 100)
