"""The numpy route's row layout (gtsam_mig.estimation.batch.layout) against explicit loops."""

import numpy as np
import pytest

from gtsam_mig.estimation.batch import layout as layout_module
from gtsam_mig.estimation.batch.layout import RowLayout, evenly_spaced, segment_sums


def _stored(layout: RowLayout, values: np.ndarray) -> np.ndarray:
    """Numbers (c, rows) in chunk order, put in the layout's stored order by an explicit loop."""
    out = np.empty_like(values)
    for row, slot in enumerate(layout.slots(np.arange(values.shape[-1]))):
        out[..., slot] = values[..., row]
    return out


@pytest.fixture
def image_major():
    n, k = 7, 3
    return RowLayout.of(np.full(n, k), np.tile([4, 0, 2], n)), n, k


def test_image_major_only_where_every_point_sees_the_same_images():
    assert RowLayout.of(np.full(4, 3), np.tile([2, 0, 1], 4)).images_per_point == 3
    assert not RowLayout.of(np.full(4, 3), np.array([2, 0, 1] * 3 + [2, 1, 0])).image_major  # another order
    assert not RowLayout.of(np.array([3, 3, 2]), np.array([0, 1, 2, 0, 1, 2, 0, 1])).image_major  # ragged
    assert not RowLayout.of(np.full(3, 1), np.zeros(3, dtype=int)).image_major  # one image: nothing to sum
    k = layout_module.MOST_SUMMED + 1
    assert not RowLayout.of(np.full(2, k), np.tile(np.arange(k), 2)).image_major


def test_slots_put_row_q_of_point_p_at_q_n_plus_p(image_major):
    layout, n, k = image_major
    slots = layout.slots(np.arange(n * k))
    assert sorted(slots) == list(range(n * k))
    for p in range(n):
        for q in range(k):
            assert slots[p * k + q] == q * n + p


@pytest.mark.parametrize("major", [True, False])
def test_gathered_sums_and_repeats_agree_with_chunk_order(image_major, major):
    layout, n, k = image_major
    if not major:
        layout = RowLayout(n)
    rng = np.random.default_rng(0)
    values = rng.normal(size=(2, n * k))  # chunk order
    stored = _stored(layout, values)
    points = np.array([1, 2, 5])
    rows = np.concatenate([np.arange(p * k, (p + 1) * k) for p in points])
    starts = np.arange(len(points) + 1) * k
    taken = layout.gathered(stored, points, rows)
    assert taken.shape == (2, len(rows))
    np.testing.assert_array_equal(layout.point_sums(taken, starts), np.add.reduceat(values[:, rows], starts[:-1], axis=1))
    per_point = np.array([10.0, 20.0, 30.0])
    spread = np.broadcast_to(layout.per_row(per_point, starts), layout.by_image(taken[:1])[0].shape)
    np.testing.assert_array_equal(_stored_back(layout, spread, len(points), k), np.repeat(per_point, k))
    by_point = layout.by_point(taken, starts)
    np.testing.assert_array_equal(by_point, values[:, rows].reshape(2, len(points), k))
    assert layout.gathered(stored, np.arange(n), np.arange(n * k)) is stored  # all points: no copy


def _stored_back(layout: RowLayout, spread: np.ndarray, n: int, k: int) -> np.ndarray:
    """A per-row operand in by_image form, back in chunk order (points, then their rows)."""
    flat = np.asarray(spread).reshape(-1)
    return flat if not layout.image_major else flat.reshape(k, n).T.reshape(-1)


def test_blocks_cover_every_point_once_with_their_offsets(monkeypatch):
    monkeypatch.setattr(layout_module, "BLOCK", 4)
    counts = np.array([2, 3, 2, 4, 2, 2, 3, 2, 5])
    starts = np.concatenate([[0], np.cumsum(counts)])
    layout = RowLayout(len(counts))
    seen = []
    for block, offsets in layout.blocks(starts):
        seen.extend(range(block.start, block.stop))
        np.testing.assert_array_equal(offsets, starts[block.start:block.stop + 1] - starts[block.start])
    assert seen == list(range(len(counts)))


def test_block_kept_and_positions(image_major):
    layout, n, k = image_major
    values = np.arange(3 * n * k, dtype=float).reshape(3, n * k)
    stored = _stored(layout, values)
    starts = np.arange(n + 1) * k
    view = layout.block(stored, slice(2, 5), starts)
    np.testing.assert_array_equal(view.transpose(0, 2, 1).reshape(3, -1), values[:, 2 * k:5 * k])
    keep = np.array([True, False, True, True, False, False, True])
    kept = layout.kept(stored, keep, starts)
    rows = np.concatenate([np.arange(p * k, (p + 1) * k) for p in np.nonzero(keep)[0]])
    np.testing.assert_array_equal(layout.by_point(kept, np.arange(keep.sum() + 1) * k).reshape(3, -1), values[:, rows])
    positions = np.array([0, 4, 8, 20])  # chunk-order positions among all rows
    np.testing.assert_array_equal(stored[0, layout.positions(positions, starts)], values[0, positions])
    chunk_order = RowLayout(n)
    np.testing.assert_array_equal(chunk_order.positions(positions, starts), positions)


def test_segment_sums_equal_reduceat_in_order():
    rng = np.random.default_rng(3)
    for counts in ([3] * 6, [2, 5, 1, 4], [8] * 3, [9, 9]):
        starts = np.concatenate([[0], np.cumsum(counts)])
        terms = rng.normal(size=(4, starts[-1])) * 10.0 ** rng.integers(-8, 8, size=(4, starts[-1]))
        np.testing.assert_array_equal(segment_sums(terms, starts), np.add.reduceat(terms, starts[:-1], axis=-1))


def test_evenly_spaced():
    assert evenly_spaced(np.array([3, 5, 7])) == slice(3, 8, 2)
    np.testing.assert_array_equal(evenly_spaced(np.array([3, 5, 8])), [3, 5, 8])
    np.testing.assert_array_equal(evenly_spaced(np.array([5, 3, 1])), [5, 3, 1])  # descending: an index
    np.testing.assert_array_equal(evenly_spaced(np.array([4])), [4])
