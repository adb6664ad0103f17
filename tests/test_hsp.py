"""HSP (Eq. 8 to Eq. 12, docs/reading.md section 8): clustered prioritised replay."""
import numpy as np
import pytest
import torch

import matd3
import matd3_ahd


def spec():
    return matd3.EnvSpec(matd3.make_env("simple_v3"))  # 1 agent: obs 4, action 5 -> 10 feature dims


def make_buffer(capacity=1000, k=2, phi=0.4, seed=0, **remedies):
    return matd3_ahd.ClusteredReplayBuffer(capacity, spec(), "cpu", k, phi, kmeans_iters=10, fit_samples=10_000, seed=seed,
                                           **remedies)


def add(rb, obs_value, priority):
    obs = np.full((1, 4), obs_value, dtype=np.float32)
    rb.td_errors = lambda batch: torch.tensor(priority)  # the learner's |y - Q1| of the new transition
    return rb.add(obs, np.zeros((1, 5), np.float32), [0.0], obs, [0.0])


def two_group_buffer(n_a=30, n_b=10, prio_a=1.0, prio_b=3.0, **remedies):
    """Group A (obs 0) and group B (obs 10) form two clusters after a refit."""
    rb = make_buffer(**remedies)
    rng = np.random.default_rng(0)
    for _ in range(n_a):
        add(rb, rng.normal(0.0, 0.1), prio_a)
    for _ in range(n_b):
        add(rb, rng.normal(10.0, 0.1), prio_b)
    rb.refit()
    return rb


def check_bookkeeping(rb):
    """Counts, sums, member lists and positions equal a recomputation from scratch."""
    n = rb.size
    np.testing.assert_array_equal(rb.counts, np.bincount(rb.cluster[:n], minlength=rb.k))
    np.testing.assert_allclose(rb.sums, np.bincount(rb.cluster[:n], weights=rb.priority[:n], minlength=rb.k), rtol=1e-12, atol=1e-12)
    for c in range(rb.k):
        members = rb.members[c, : rb.counts[c]]
        assert sorted(members) == sorted(np.flatnonzero(rb.cluster[:n] == c))
        np.testing.assert_array_equal(rb.member_pos[members], np.arange(rb.counts[c]))


def test_cluster_probabilities_eq8_eq9():
    p = matd3_ahd.hsp_cluster_probs(np.array([6.0, 0.0, 2.0]), np.array([3, 0, 4]))
    np.testing.assert_allclose(p, [2.0 / 2.5, 0.0, 0.5 / 2.5])  # mean priorities 2 and 0.5; empty cluster: 0


def test_is_weights_eq11_eq12_on_hand_made_buffer():
    rb = two_group_buffer(n_a=30, n_b=10, prio_a=1.0, prio_b=3.0)
    assert sorted(rb.counts) == [10, 30]
    slots, w = rb.sample_prioritized(256)
    p_a, p_b = 1.0 / 4.0, 3.0 / 4.0  # Eq. 9 with mean priorities 1 and 3 (+1e-6, negligible here)
    is_b = torch.from_numpy(rb.cluster[slots.numpy()] == rb.cluster[30])
    w_a, w_b = (40 * p_a / 30) ** -0.4, (40 * p_b / 10) ** -0.4  # Eq. 11 with N = 40 stored
    expected = torch.where(is_b, torch.tensor(w_b), torch.tensor(w_a)).float()
    expected /= expected.max()  # Eq. 12 over the batch
    torch.testing.assert_close(w, expected, rtol=1e-5, atol=1e-6)
    assert is_b.any() and (~is_b).any()


def test_sampling_frequencies_match_p_cluster_over_size():
    rb = two_group_buffer(n_a=30, n_b=10, prio_a=1.0, prio_b=3.0)
    draws = 200_000
    counts = np.zeros(rb.size)
    for _ in range(draws // 1000):
        slots, _ = rb.sample_prioritized(1000)
        counts += np.bincount(slots.numpy(), minlength=rb.size)
    p = matd3_ahd.hsp_cluster_probs(rb.sums, rb.counts)
    expected = draws * p[rb.cluster[: rb.size]] / rb.counts[rb.cluster[: rb.size]]  # Eq. 11: P(C_k) / |C_k|
    # Pearson chi-square with 39 degrees of freedom: mean 39, std sqrt(78) ~ 8.8; 5 std is a 1e-6-ish tail.
    chi2 = ((counts - expected) ** 2 / expected).sum()
    dof = rb.size - 1
    assert chi2 < dof + 5 * np.sqrt(2 * dof), chi2
    # and the cluster totals: 3/4 of the draws from the small high-priority cluster
    b = rb.cluster[30]
    assert abs(counts[rb.cluster[: rb.size] == b].sum() / draws - 0.75) < 0.005


def test_priority_of_a_slot_drawn_twice_is_counted_once():
    rb = two_group_buffer()
    rb.update_priorities(torch.tensor([3, 3, 5]), torch.tensor([1.0, 2.0, 4.0]))
    assert rb.priority[3] == pytest.approx(1.0 + 1e-6) and rb.priority[5] == pytest.approx(4.0 + 1e-6)
    check_bookkeeping(rb)


def test_wraparound_overwrite_keeps_counts_and_sums_exact():
    rb = make_buffer(capacity=50, k=3)
    rng = np.random.default_rng(1)
    for step in range(237):
        add(rb, rng.choice([0.0, 5.0, 10.0]) + rng.normal(0, 0.1), float(rng.uniform(0.1, 2.0)))
        if step in (60, 150):
            rb.refit()
        if step % 7 == 0 and rb.size >= 16:
            slots, _ = rb.sample_prioritized(16)
            rb.update_priorities(slots, torch.from_numpy(rng.uniform(0, 3, 16)).float())
        check_bookkeeping(rb)
    assert rb.size == 50 and rb.counts.sum() == 50


def test_refit_reassigns_every_stored_slot_to_its_nearest_centroid():
    rb = make_buffer(capacity=200, k=4)
    rng = np.random.default_rng(2)
    for _ in range(200):
        add(rb, rng.uniform(-5, 5), 1.0)
    assert (rb.cluster[:200] == 0).all()  # cluster 0 before the first fit
    rb.refit()
    feats = rb.features(rb.storage[:200])
    nearest = torch.cdist(feats, rb.centroids).argmin(1).numpy()
    np.testing.assert_array_equal(rb.cluster[:200], nearest)
    assert len(np.unique(rb.cluster[:200])) == 4
    check_bookkeeping(rb)
    # features are standardised with the stored data's mean and std
    torch.testing.assert_close(feats[:, :4].mean(0), torch.zeros(4), atol=1e-4, rtol=0)


def test_new_transition_goes_to_nearest_centroid():
    rb = two_group_buffer()
    slot_a, slot_b = add(rb, 0.05, 1.0), add(rb, 9.9, 1.0)
    assert rb.cluster[slot_a] == rb.cluster[0] and rb.cluster[slot_b] == rb.cluster[30]
    check_bookkeeping(rb)


def test_kmeans_separates_obvious_clusters():
    x = torch.cat([torch.randn(100, 2) * 0.1 + torch.tensor([5.0, 0.0]), torch.randn(100, 2) * 0.1 - 5.0])
    c = matd3_ahd.kmeans(x, 2, 10, np.random.default_rng(0))
    assert sorted(c[:, 0].round().tolist()) == [-5.0, 5.0]


def brute_force_diagnostics(rb):
    """hsp/* diagnostics from every stored slot's own probability (not the O(K) formulas)."""
    n = rb.size
    p_cluster = matd3_ahd.hsp_cluster_probs(rb.sums, rb.counts, rb.size_exponent)
    labels = rb.cluster[:n]
    p = np.array([p_cluster[c] / np.sum(labels == c) for c in labels])  # P(t_i) of every slot
    share = [p[labels == c].sum() for c in range(rb.k)]
    sizes = [np.sum(labels == c) for c in range(rb.k) if np.sum(labels == c) > 0]
    w = (n * p) ** -rb.phi
    q = p * w / w.max()
    return {"batch_share_max": max(share), "min_cluster_frac": min(sizes) / n, "oversampling_max": (n * p).max(),
            "ess_frac": p.sum() ** 2 / (p**2).sum() / n, "ess_frac_is": q.sum() ** 2 / (q**2).sum() / n}


@pytest.mark.parametrize("size_exponent", [0.0, 0.5, 1.0])
def test_diagnostics_equal_a_brute_force_computation(size_exponent):
    rb = two_group_buffer(n_a=50, n_b=7, prio_a=1.0, prio_b=5.0, size_exponent=size_exponent)
    got, want = rb.diagnostics(), brute_force_diagnostics(rb)
    assert got.keys() == want.keys()
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-9), key
    if size_exponent == 0.0:  # Eq. 9: the 7-transition cluster gets 5/6 of the batch, each member ~6.8x uniform
        assert got["batch_share_max"] == pytest.approx(5 / 6, rel=1e-5)
        assert got["oversampling_max"] == pytest.approx(57 * (5 / 6) / 7, rel=1e-5)


def test_size_exponent_one_samples_each_transition_by_its_cluster_mean_priority():
    rb = two_group_buffer(n_a=30, n_b=10, prio_a=1.0, prio_b=3.0, size_exponent=1.0)
    draws = 200_000
    counts = np.zeros(rb.size)
    for _ in range(draws // 1000):
        slots, weights = rb.sample_prioritized(1000)
        counts += np.bincount(slots.numpy(), minlength=rb.size)
    priority = rb.cluster_priorities()
    labels = rb.cluster[: rb.size]
    expected = draws * priority[labels] / (rb.counts * priority).sum()  # priority(C_k) / sum_j |C_j| priority(C_j)
    chi2 = ((counts - expected) ** 2 / expected).sum()
    dof = rb.size - 1
    assert chi2 < dof + 5 * np.sqrt(2 * dof), chi2
    assert abs(counts[labels == labels[30]].sum() / draws - 30 / 60) < 0.005  # 10 * 3 of 30 * 1 + 10 * 3
    # IS weights follow the actual P(t_i): (N P)^-phi normalised by the batch's largest
    p = priority[labels] / (rb.counts * priority).sum()
    slots, weights = rb.sample_prioritized(64)
    w = (rb.size * p[slots.numpy()]) ** -0.4
    np.testing.assert_allclose(weights.numpy(), w / w.max(), rtol=1e-5)


def test_min_cluster_frac_merges_small_clusters_at_each_refit():
    rb = make_buffer(k=3, min_cluster_frac=0.05)
    rng = np.random.default_rng(0)
    for centre, n in ((0.0, 100), (10.0, 100), (20.0, 3)):  # the third group is 1.5% of the data
        for _ in range(n):
            add(rb, rng.normal(centre, 0.1), 1.0 if centre < 20 else 50.0)
    plain = make_buffer(k=3)
    plain.storage.copy_(rb.storage)
    plain.size, plain.pos, plain.priority[:] = rb.size, rb.pos, rb.priority
    plain.refit()
    assert sorted(plain.counts) == [3, 100, 100]  # without the remedy the tiny cluster survives
    rb.refit()
    assert rb.active.sum() == 2 and sorted(rb.counts[rb.active]) == [100, 103]
    assert (rb.counts[rb.active] >= 0.05 * rb.size).all() and (rb.counts[~rb.active] == 0).all()
    check_bookkeeping(rb)
    for _ in range(20):  # new transitions never join a dropped cluster
        slot = add(rb, rng.normal(20.0, 0.1), 1.0)
        assert rb.active[rb.cluster[slot]]
    check_bookkeeping(rb)
    restored = make_buffer(k=3, min_cluster_frac=0.05)
    restored.load_state_dict(rb.state_dict(with_data=True))
    np.testing.assert_array_equal(restored.active, rb.active)
    obs = torch.zeros(1, rb.storage.shape[1])
    assert restored.nearest(obs)[0] == rb.nearest(obs)[0]
