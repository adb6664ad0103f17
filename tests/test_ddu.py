"""DDU (Eq. 13, Table 3, docs/reading.md section 9): the actor interval follows the TD-error trend."""
import pytest
import torch

import matd3_ahd


def run(seq, period=100, alpha=0.01, interval=2):
    ddu = matd3_ahd.DynamicDelay(alpha, period, band=0.05, low=0.5, interval=interval)
    seen = []
    for td in seq:
        seen.append(ddu.update(torch.tensor(float(td))))
    return ddu, seen


def test_ewma_eq13():
    ddu, _ = run([1.0, 2.0, 3.0], alpha=0.5)
    assert ddu.td_fast.item() == pytest.approx(0.5 * 3 + 0.5 * (0.5 * 2 + 0.5 * 1))
    assert ddu.td_slow.item() == pytest.approx(0.05 * 3 + 0.95 * (0.05 * 2 + 0.95 * 1))
    assert ddu.td_peak.item() == pytest.approx(ddu.td_slow.item())


@pytest.mark.parametrize(
    "interval, fast, slow, peak, expected",
    [
        (2, 1.2, 1.0, 1.0, 3),  # rising: exploration phase, interval grows
        (3, 1.2, 1.0, 1.0, 4),
        (4, 1.2, 1.0, 1.0, 4),  # capped at 4
        (4, 0.8, 1.0, 1.0, 2),  # decreasing: convergence phase, back to 2
        (1, 0.8, 1.0, 1.0, 2),
        (2, 0.4, 0.41, 1.0, 1),  # stable and low: stabilisation phase, shortens
        (1, 0.4, 0.41, 1.0, 1),  # floored at 1
        (3, 0.9, 0.9, 1.0, 2),  # stable but not low: 2
    ],
)
def test_table3_rule(interval, fast, slow, peak, expected):
    assert matd3_ahd.ddu_rule(interval, fast, slow, peak, band=0.05, low=0.5) == expected


def test_rising_td_sequence_grows_interval_to_4():
    _, seen = run([1.0 * 1.01 ** k for k in range(1000)])
    assert seen[99] == 3 and seen[199] == 4 and seen[-1] == 4
    assert set(seen) <= {1, 2, 3, 4}


def test_fluctuating_td_counts_as_exploration():
    _, seen = run([1.0] * 300 + [1.0, 10.0] * 100)
    assert seen[-1] > 2


def test_decreasing_td_sequence_holds_interval_at_2():
    _, seen = run([10.0 * 0.995 ** k for k in range(1000)], interval=4)
    assert seen[99] == 2 and seen[-1] == 2


def test_low_stable_td_sequence_shortens_to_1():
    seq = [10.0] * 100 + [10.0 * 0.99 ** k for k in range(600)] + [0.02] * 15000  # td_slow (alpha / 10) needs ~1e4 steps to settle
    _, seen = run(seq)
    assert seen[-1] == 1
    assert set(seen) <= {1, 2, 3, 4}


def test_interval_changes_only_at_period_ends():
    _, seen = run([1.0 * 1.05 ** k for k in range(250)])
    changes = [k + 1 for k in range(1, 250) if seen[k] != seen[k - 1]]
    assert changes and all(step % 100 == 0 for step in changes)
