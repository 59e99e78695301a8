import numpy as np
import pytest

from dataset.geometry.normalize import apply_transform, normalize


def test_fits_unit_cube_with_longest_extent_one():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(200, 3)) * [3.0, 0.5, 1.0] + [10.0, -4.0, 2.0]
    out, t = normalize(v)
    lo, hi = out.min(0), out.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    assert (hi - lo).max() == pytest.approx(1.0)
    assert lo.min() >= -0.5 - 1e-12 and hi.max() <= 0.5 + 1e-12
    np.testing.assert_allclose(apply_transform(v, t), out, atol=1e-12)
    # uniform scale keeps proportions
    np.testing.assert_allclose((hi - lo) / (hi - lo).max(), (v.max(0) - v.min(0)) / (v.max(0) - v.min(0)).max())


def test_flat_object_is_fine():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0]], dtype=float)
    out, _ = normalize(v)
    assert out[:, 2].tolist() == [0, 0, 0]


@pytest.mark.parametrize(
    "verts, message",
    [
        (np.array([[0.0, 0.0, np.nan], [1.0, 1.0, 1.0]]), "NaN or inf"),
        (np.array([[0.0, 0.0, np.inf], [1.0, 1.0, 1.0]]), "NaN or inf"),
        (np.ones((5, 3)), "zero extent"),
        (np.zeros((0, 3)), "empty"),
        (np.zeros((4, 2)), r"\(N, 3\)"),
    ],
)
def test_rejects_bad_input(verts, message):
    with pytest.raises(ValueError, match=message):
        normalize(verts)
