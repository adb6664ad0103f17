"""HSP's section of the report (tools/hsp_report.py) on tiny synthetic sweeps: its diagnostics against hand
computations."""
import numpy as np
import pytest
from test_report import fake_run, flat_run, report, report_text

import hsp_report  # tools/, on sys.path since test_report


def test_flag_values_from_the_command_line():
    cmd = ["matd3_ahd.py", "--hsp-phi", "0.6", "--hsp_size_exponent=1", "--seed", "1"]
    assert hsp_report.flag_value(cmd, "hsp-phi", 0.4) == 0.6
    assert hsp_report.flag_value(cmd, "hsp-size-exponent", 0.0) == 1.0
    assert hsp_report.flag_value(["matd3_ahd.py"], "hsp-phi", 0.4) == 0.4


def hsp_rows(sizes_at, priorities_at, extra=()):
    """mechanisms.csv rows with hsp/priority_cluster<k> and hsp/size_cluster<k> at every step of sizes_at."""
    rows = []
    for step, sizes in sizes_at.items():
        for k, (size, pr) in enumerate(zip(sizes, priorities_at[step])):
            rows += [(step, f"hsp/priority_cluster{k}", pr), (step, f"hsp/size_cluster{k}", size)]
        rows.append((step, "hsp/is_weight_mean", 0.9))
    return rows + [(step, tag, v) for step, tag, v in extra]


def test_hsp_section_and_figures_on_a_synthetic_sweep(tmp_path):
    env = "simple_spread_v3"
    normal, tiny = [140] * 7 + [20], [142] * 6 + [143, 5]  # N = 1000 both; tiny: cluster 7 holds 0.5%
    planted = (800, 900, 1000, 1100)
    steps = range(100, 2001, 100)
    sizes = {t: ([1000] + [0] * 7 if t == 100 else tiny if t in planted else normal) for t in steps}
    prios = {t: ([1.0] * 7 + [3.0] if t in planted else [1.0] * 8) for t in steps}  # step 100: before the first fit
    fake_run(tmp_path, env, "matd3_ahd", 1, [-50.0] * 5, mech=hsp_rows(sizes, prios), command=["matd3_ahd.py"])
    # seed 2 logged hsp/batch_share_max itself (matd3_ahd.py since issue 10): that value wins over the recomputation
    plain = {t: normal for t in steps}
    logged = [(t, "hsp/batch_share_max", 0.425) for t in steps]
    fake_run(tmp_path, env, "matd3_ahd", 2, [-50.0] * 5, mech=hsp_rows(plain, {t: [1.0] * 8 for t in steps}, logged))
    fake_run(tmp_path, env, "matd3_beta1", 1, [-50.0] * 5, mech=hsp_rows(sizes, prios),
             command=["matd3_ahd.py", "--hsp-size-exponent", "1", "--hsp-phi", "0.5"])
    fake_run(tmp_path, env, "matd3", 1, [-55.0] * 5)  # no HSP

    runs = report.load_runs([str(tmp_path)])
    s1 = hsp_report.hsp_series(runs[(env, "matd3_ahd")][0])
    assert hsp_report.hsp_series(runs[(env, "matd3")][0]) is None
    np.testing.assert_array_equal(s1["steps"], list(steps))
    assert not s1["fitted"][0] and s1["fitted"][1:].all()  # the one-cluster step before the first fit is left out
    i = list(steps).index(800)
    np.testing.assert_allclose(s1["shares"][i], [0.1] * 7 + [0.3])  # Eq. 9: 3 / (7 + 3) whatever the size
    np.testing.assert_allclose(s1["shares"][i + 4], [0.125] * 8)
    np.testing.assert_allclose(s1["size_frac"][i], np.array(tiny) / 1000)
    # the diagnostics by hand at a planted step, N = 1000
    d = {name: s1["diag"][name][i] for name in hsp_report.HSP_DIAGNOSTICS}
    assert d["batch_share_max"] == pytest.approx(0.3) and d["min_cluster_frac"] == pytest.approx(0.005)
    assert d["oversampling_max"] == pytest.approx(1000 * 0.3 / 5)
    p_t = np.repeat([0.1 / 142] * 6 + [0.1 / 143, 0.3 / 5], tiny)  # P(t_i) of every stored transition
    assert d["ess_frac"] == pytest.approx(p_t.sum() ** 2 / (1000 * (p_t**2).sum()))
    w = (1000 * p_t) ** -0.4
    q = p_t * w / w.max()
    assert d["ess_frac_is"] == pytest.approx(q.sum() ** 2 / (1000 * (q**2).sum()))
    assert s1["source"]["batch_share_max"] == "recomputed"
    # BETA 1 from flags.json: P(C_k) ~ |C_k| * priority, so the tiny cluster gets 3 * 5 / (6 * 142 + 143 + 15)
    b1 = hsp_report.hsp_series(runs[(env, "matd3_beta1")][0])
    assert b1["beta"] == 1.0 and b1["phi"] == 0.5
    assert b1["shares"][i][7] == pytest.approx(15 / 1010)
    assert hsp_report.small_cluster_windows(b1) == []
    s2 = hsp_report.hsp_series(runs[(env, "matd3_ahd")][1])
    assert s2["source"]["batch_share_max"] == "logged" and s2["source"]["ess_frac"] == "recomputed"
    np.testing.assert_allclose(s2["diag"]["batch_share_max"], 0.425)
    windows = hsp_report.small_cluster_windows(s1)
    assert windows == [{"start": 800, "end": 1100, "logs": 4, "share": pytest.approx(0.3), "frac": pytest.approx(0.005)}]
    summary = hsp_report.hsp_summary(s1)  # 19 fitted steps, 4 of them planted
    assert summary["batch_share_max: max"] == pytest.approx(0.3) and summary["batch_share_max: median"] == pytest.approx(0.125)
    assert summary["min_cluster_frac: min"] == pytest.approx(0.005) and summary["oversampling_max: max"] == pytest.approx(60)
    assert summary["ess_frac: median"] == pytest.approx(1 / 1.5625)  # 1 / (N sum_k P_k^2 / |C_k|), all P_k = 1/8

    text = report_text(tmp_path)
    section = text[text.index("## HSP: what the clustered sampling does to the batch"):]
    assert "### simple_spread_v3 / matd3_ahd" in section and "### simple_spread_v3 / matd3_beta1" in section
    assert "/ matd3\n" not in section  # the run without HSP has no table
    assert f"| batch_share_max: median | {hsp_report.fmt_g((0.125 + 0.425) / 2)} | 0.125 | 0.425 |" in section
    assert "| batch_share_max: max | " in section and "| ess_frac_is: min | " in section
    assert ("- seed1: 1 window, 4 of 19 logged steps (21.1%): steps 800-1100 (4 logs; up to 0.30 of the batch, "
            "cluster of 0.50% of the data)") in section
    assert "- seed2: none" in section
    # where the seeds' numbers come from different places, the note says which seed's come from where
    assert ("Diagnostics: recomputed from hsp/priority_cluster<k> and hsp/size_cluster<k> (the run logged none): seed1; "
            "logged where the run logged them, else recomputed: seed2; BETA") in section
    assert "Diagnostics: recomputed from hsp/priority_cluster<k> and hsp/size_cluster<k> (the run logged none); BETA" in section
    assert "BETA (--hsp-size-exponent) 1, phi 0.5" in section and "How each number is computed." in section
    for fig in ("hsp_diagnostics.png", f"hsp_batch_share_{env}_matd3_ahd_seed1.png", f"hsp_batch_share_{env}_matd3_beta1_seed1.png"):
        assert f"]({fig})" in section
        with open(tmp_path / "rep" / fig, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "rep" / f"hsp_batch_share_{env}_matd3_ahd_seed2.png").exists()  # the lowest seed only


def test_no_hsp_section_without_hsp_data(tmp_path):
    flat_run(tmp_path, "simple_spread_v3", "matd3", 1, -50.0)
    text = report_text(tmp_path)
    assert "## HSP" not in text and not (tmp_path / "rep" / "hsp_diagnostics.png").exists()
