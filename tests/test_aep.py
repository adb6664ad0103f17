"""AEP (Eq. 6 and Eq. 7, docs/reading.md section 7): the per-agent noise std follows the TD error."""
import pytest
import torch

import matd3_ahd


def make(n=2, window=10, eta_up=1.01, eta_down=0.99, lo=0.05, hi=0.2):
    return matd3_ahd.AdaptiveExploration(n, window, 1.0, eta_up, eta_down, lo, hi, "cpu")


def test_threshold_is_mean_plus_m_std_of_window():
    hist = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 4.0]])
    s = matd3_ahd.aep_threshold(hist, m=2.0)
    expected0 = 2.5 + 2.0 * torch.tensor([1.0, 2.0, 3.0, 4.0]).std(correction=0)
    torch.testing.assert_close(s, torch.stack([expected0, torch.tensor(1.0 + 2.0 * 1.7320508)]))


def test_sigma_rule_eq7():
    sigma = torch.tensor([0.1, 0.1, 0.199, 0.0502])
    delta = torch.tensor([2.0, 0.5, 2.0, 0.5])
    s = torch.ones(4)
    out = matd3_ahd.aep_sigma(sigma, delta, s, 1.01, 0.99, 0.05, 0.2)
    torch.testing.assert_close(out, torch.tensor([0.101, 0.099, 0.2, 0.05]))
    # delta equal to the threshold is "otherwise": decrease
    assert matd3_ahd.aep_sigma(torch.tensor([0.1]), torch.ones(1), torch.ones(1), 1.01, 0.99, 0.05, 0.2) < 0.1


def test_nothing_changes_before_the_window_is_full():
    aep = make(window=10)
    for k in range(10):
        sigma = aep.update(torch.tensor([100.0 * k, 0.0]))
        assert torch.equal(sigma, torch.full((2,), 0.2))  # sigma_0 = sigma_max
        assert torch.isnan(aep.threshold).all()
    aep.update(torch.tensor([0.0, 0.0]))
    assert not torch.isnan(aep.threshold).any() and (aep.sigma < 0.2).all()


def test_rising_td_raises_sigma_to_max_and_flat_td_lowers_it_to_min():
    aep = make(n=2, window=5, eta_up=1.05, eta_down=0.95)
    aep.sigma = torch.tensor([0.06, 0.06])
    for k in range(200):  # agent 0: rising TD (always above mean + std of the past); agent 1: flat
        aep.update(torch.tensor([1.5 ** k, 1.0]))
    assert aep.sigma[0] == pytest.approx(0.2) and aep.sigma[1] == pytest.approx(0.05)
    for _ in range(200):  # then agent 0 flat too: it decays to the floor
        aep.update(torch.tensor([1.0, 1.0]))
    assert aep.sigma[0] == pytest.approx(0.05)


def test_bounds_hold_under_random_td():
    torch.manual_seed(0)
    aep = make(n=3, window=4, eta_up=1.5, eta_down=0.5)
    for _ in range(500):
        sigma = aep.update(torch.rand(3) * torch.rand(1) * 10)
        assert (sigma >= 0.05 - 1e-9).all() and (sigma <= 0.2 + 1e-9).all()


def test_threshold_uses_window_before_push():
    aep = make(n=1, window=3, eta_up=2.0, eta_down=0.5)
    for v in [1.0, 1.0, 1.0]:
        aep.update(torch.tensor([v]))
    aep.sigma = torch.tensor([0.1])
    aep.update(torch.tensor([1.5]))  # window [1, 1, 1]: s = 1, so 1.5 > s raises sigma
    assert aep.sigma.item() == pytest.approx(0.2)
    torch.testing.assert_close(aep.threshold, torch.tensor([1.0]))
