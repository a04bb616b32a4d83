"""opal_jax.viz.curves: the mean, the band and the seeds it draws, read back from the axes."""

import numpy as np
import pytest

from opal_jax.viz.curves import draw_seeds, save, success_axes


def _band(ax):
    (poly,) = ax.collections
    y = poly.get_paths()[0].vertices[:, 1]
    return y.min(), y.max()


def test_mean_std_band_and_one_thin_line_per_seed(tmp_path):
    fig, ax = success_axes("updates", "t")
    m, s = draw_seeds(ax, [1, 2], [[0.2, 0.6], [0.4, 1.0]], color="C0", label="a")
    np.testing.assert_allclose(m, [30, 80])
    np.testing.assert_allclose(s, [10, 20])  # population std, in percent
    assert len(ax.lines) == 3  # two seeds and the mean
    np.testing.assert_allclose(ax.lines[-1].get_ydata(), [30, 80])
    assert _band(ax) == pytest.approx((20, 100))  # mean - std at x=1 .. mean + std at x=2
    path = save(fig, ax, str(tmp_path / "sub" / "c.png"))
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_minmax_band_without_seeds_and_an_error_bar_for_one_point():
    fig, ax = success_axes("env steps")
    draw_seeds(ax, [1, 2], [[0.0, 0.5], [0.2, 0.9], [0.1, 0.7]], color="C1", label="b", band="minmax", seeds=False)
    assert len(ax.lines) == 1 and _band(ax) == pytest.approx((0, 90))
    fig, ax = success_axes("updates")
    draw_seeds(ax, [5], [[0.5], [0.7]], color="C2", label="one")  # one evaluation: no band to fill
    assert not any(type(c).__name__ == "PolyCollection" for c in ax.collections) and ax.containers


@pytest.mark.parametrize("rows, band", [([[0.1, 0.2, 0.3]], "std"), ([0.1, 0.2], "std"), ([[0.1, 0.2]], "iqr")])
def test_bad_rows_or_band_raise(rows, band):
    _, ax = success_axes("updates")
    with pytest.raises(ValueError):
        draw_seeds(ax, [1, 2], rows, color="C0", label=None, band=band)
