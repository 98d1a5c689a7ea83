"""The action buffer's arithmetic, checked against values worked out by hand."""

import numpy as np
import pytest

from rcmact_cli.policy.buffer import ActionBuffer, chunk_index, ensemble_weights


def chunk(values):
    """A (K, 1) chunk from a list of scalars."""
    return np.asarray(values, dtype=float)[:, None]


def test_chunk_index_rounds_time_onto_the_grid():
    assert chunk_index(0.0, 0.0, 10.0) == 0
    assert chunk_index(0.26, 0.0, 10.0) == 3  # 2.6 -> 3
    assert chunk_index(0.24, 0.0, 10.0) == 2
    assert chunk_index(0.25, 0.0, 10.0) == 3  # half rounds up
    assert chunk_index(1.0, 0.8, 10.0) == 2


def test_exp_weights_most_recent_first():
    w = ensemble_weights(3, "exp", m=0.8)
    assert np.allclose(w, np.array([1, 0.8, 0.64]) / 2.44)


def test_act_weights_favour_the_oldest():
    w = ensemble_weights(3, "act", k=0.5)  # most recent first: oldest gets exp(0) = 1
    e = np.exp(-0.5 * np.arange(3))[::-1]
    assert np.allclose(w, e / e.sum())
    assert w[-1] > w[0]


def test_first_step_with_one_chunk_returns_its_entry():
    b = ActionBuffer(rate_hz=10, n_chunks=3, weighting="exp", m=0.8)
    b.add(chunk([0, 1, 2, 3, 4, 5]), t_q=0.0)
    assert b.action(0.0)[0] == 0
    assert b.action(0.2)[0] == 2


def test_two_chunks_before_the_buffer_is_full():
    b = ActionBuffer(rate_hz=10, n_chunks=3, weighting="exp", m=0.5)
    b.add(chunk([0, 1, 2, 3, 4, 5]), t_q=0.0)
    b.add(chunk([10, 11, 12, 13, 14, 15]), t_q=0.2)
    # t = 0.3: old chunk entry 3 -> 3, new chunk entry 1 -> 11; weights 1 (new), 0.5 (old)
    assert b.action(0.3)[0] == pytest.approx((1 * 11 + 0.5 * 3) / 1.5)


def test_full_buffer_three_chunks_and_fifo_drops_the_fourth_oldest():
    b = ActionBuffer(rate_hz=10, n_chunks=3, weighting="exp", m=0.5)
    b.add(chunk([0] * 10), 0.0)
    b.add(chunk([10] * 10), 0.1)
    b.add(chunk([20] * 10), 0.2)
    assert b.action(0.2)[0] == pytest.approx((20 + 0.5 * 10 + 0.25 * 0) / 1.75)
    b.add(chunk([30] * 10), 0.3)  # the chunk at t_q = 0 leaves the window
    assert b.action(0.3)[0] == pytest.approx((30 + 0.5 * 20 + 0.25 * 10) / 1.75)
    assert len(b.chunks) == 3


def test_chunks_that_no_longer_cover_t_are_skipped():
    b = ActionBuffer(rate_hz=10, n_chunks=3, weighting="exp", m=0.5)
    b.add(chunk([1, 1]), 0.0)  # covers t = 0.0 and 0.1 only
    b.add(chunk([5, 5, 5, 5]), 0.1)
    assert b.action(0.2)[0] == 5  # only the newer chunk covers t = 0.2


def test_past_every_chunk_holds_the_newest_last_entry():
    b = ActionBuffer(rate_hz=10, n_chunks=2)
    b.add(chunk([1, 2, 3]), 0.0)
    assert b.action(5.0)[0] == 3


def test_none_uses_latest_chunk_only():
    b = ActionBuffer(rate_hz=10, n_chunks=3, weighting="none")
    b.add(chunk([0] * 5), 0.0)
    b.add(chunk([7] * 5), 0.1)
    assert b.action(0.1)[0] == 7


def test_act_weighting_hand_value():
    b = ActionBuffer(rate_hz=10, n_chunks=3, weighting="act", k=1.0)
    b.add(chunk([0] * 5), 0.0)
    b.add(chunk([10] * 5), 0.1)
    # oldest (0) weight exp(0) = 1, newer (10) weight exp(-1)
    assert b.action(0.1)[0] == pytest.approx(10 * np.exp(-1) / (1 + np.exp(-1)))


def test_inference_delay_makes_a_chunk_usable_later():
    b = ActionBuffer(rate_hz=10, n_chunks=3, weighting="exp", m=0.5, delay_s=0.15)
    b.add(chunk([0, 1, 2, 3, 4]), 0.0)
    assert b.action(0.1) is None  # still in flight
    assert b.action(0.2)[0] == 2  # usable from 0.15; entry round(0.2 * 10) = 2
    b.add(chunk([10, 11, 12, 13, 14]), 0.2)
    assert b.action(0.3)[0] == 3  # the new chunk is not usable before 0.35
    assert b.action(0.4)[0] == pytest.approx((12 + 0.5 * 4) / 1.5)


def test_multidimensional_actions_are_weighted_per_dimension():
    b = ActionBuffer(rate_hz=1, n_chunks=2, weighting="exp", m=1.0)
    b.add(np.array([[0.0, 2.0], [0.0, 2.0]]), 0.0)
    b.add(np.array([[4.0, 6.0], [4.0, 6.0]]), 1.0)
    assert np.allclose(b.action(1.0), [2.0, 4.0])


def test_bad_arguments_raise():
    with pytest.raises(ValueError):
        ActionBuffer(rate_hz=10, weighting="median")
    b = ActionBuffer(rate_hz=10)
    b.add(chunk([1]), 1.0)
    with pytest.raises(ValueError):
        b.add(chunk([1]), 0.5)


def test_newest_usable_time_is_the_latest_query_plus_the_delay():
    b = ActionBuffer(rate_hz=10.0, delay_s=0.08)
    assert b.newest_usable_s(1.0) is None
    b.add(np.zeros((4, 1)), 0.0)
    b.add(np.zeros((4, 1)), 0.2)
    assert b.newest_usable_s(0.1) == pytest.approx(0.08)  # the second is still in flight
    assert b.newest_usable_s(0.3) == pytest.approx(0.28)
