"""The report-stage statistics: against scipy / pandas, brute force and hand-computed values."""

import itertools

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from pongexp.report.paper import (
    PAPER_RUNS,
    PAPER_TESTS,
    beside_the_paper,
    claims_table,
    paper_tests,
)
from pongexp.report.tables import glance_table
from pongexp.stats import (
    PAIRWISE_COLUMNS,
    bonferroni,
    ewma,
    holm,
    iqm,
    mann_whitney_less,
    mann_whitney_one_sided,
    pairwise_tests,
    per_seed_tests,
    probability_of_improvement,
    seed_bootstrap_ci,
    stratified_bootstrap_ci,
)

# --- Mann-Whitney ----------------------------------------------------------------------------


def test_mann_whitney_hand_values_both_directions():
    x, y = [3.0, 4.0, 5.0], [1.0, 2.0]
    r = mann_whitney_one_sided(x, y)
    # all 6 pairs favour x: U = 6; exact one-sided p = 1 / C(5, 2) = 0.1
    assert r["better"] == "x"
    assert r["u"] == 6.0
    assert r["p"] == pytest.approx(0.1)
    assert r["rank_biserial"] == pytest.approx(1.0)
    assert r["prob_improvement"] == pytest.approx(1.0)
    s = mann_whitney_one_sided(y, x)
    assert s["better"] == "y"
    assert s["u"] == 6.0
    assert s["p"] == pytest.approx(0.1)


@pytest.mark.parametrize("x_better", [True, False])
def test_mann_whitney_matches_scipy(x_better):
    rng = np.random.default_rng(1)
    hi, lo = rng.normal(1.0, 1.0, 30), rng.normal(0.0, 1.0, 25)
    x, y = (hi, lo) if x_better else (lo, hi)
    r = mann_whitney_one_sided(x, y)
    assert r["better"] == ("x" if x_better else "y")
    ref = sps.mannwhitneyu(hi, lo, alternative="greater")
    assert r["u"] == pytest.approx(ref.statistic)
    assert r["p"] == pytest.approx(ref.pvalue)
    assert r["p"] < 0.05
    n = hi.size * lo.size
    assert r["prob_improvement"] == pytest.approx(ref.statistic / n)
    assert r["rank_biserial"] == pytest.approx(2 * ref.statistic / n - 1)
    assert r["prob_improvement"] == pytest.approx(probability_of_improvement(hi, lo))
    assert 0.5 < r["prob_improvement"] <= 1.0


def test_mann_whitney_less_keeps_its_direction():
    # x below y in all 9 pairs: U_x = 0, exact p = 1 / C(6, 3) = 0.05; the other way round 1
    assert mann_whitney_less([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]) == pytest.approx(0.05)
    assert mann_whitney_less([4.0, 5.0, 6.0], [1.0, 2.0, 3.0]) == pytest.approx(1.0)
    rng = np.random.default_rng(2)
    x, y = rng.integers(-21, 22, 60), rng.integers(-21, 22, 50)  # ties, as in Pong scores
    assert mann_whitney_less(x, y) == pytest.approx(
        sps.mannwhitneyu(x, y, alternative="less").pvalue
    )


def _paper_samples():
    """Four methods in the paper's order of merit (DQN worst, SARSA+LSTM best), 100 games each,
    three seeds' means each; SARSA and DQN+LSTM drawn alike."""
    rng = np.random.default_rng(4)
    centre = {"DQN": -18.0, "DQN+LSTM": -16.0, "SARSA": -16.0, "SARSA+LSTM": -14.0}
    games = {m: rng.normal(c, 2.0, 100).round() for m, c in centre.items()}
    seeds = {m: np.array([c - 1, c, c + 1]) for m, c in centre.items()}
    seeds["DQN"] = np.array([-17.5, -19.0, -16.0])
    return games, seeds


def test_the_papers_tests_run_again_in_the_papers_direction():
    games, seeds = _paper_samples()
    df = paper_tests(games, seeds)
    assert len(df) == 6
    assert [(r.method_1, r.method_2) for r in df.itertuples()] == [t[:2] for t in PAPER_TESTS]
    for row, (_, _, paper_p, paper_reject) in zip(df.itertuples(), PAPER_TESTS, strict=True):
        x, y = games[row.method_1], games[row.method_2]
        ref = sps.mannwhitneyu(x, y, alternative="less").pvalue
        assert (row.paper_p, row.paper_reject) == (paper_p, paper_reject)
        assert row.p == pytest.approx(ref)
        assert row.reject == (ref < 0.05 / 6) and row.same_verdict == (row.reject == paper_reject)
        assert row.prob_improvement == pytest.approx(probability_of_improvement(y, x))
        assert (row.mean_1, row.mean_2) == pytest.approx((x.mean(), y.mean()))
    by_pair = df.set_index(["method_1", "method_2"])
    # DQN+LSTM's seeds -17, -16, -15 against DQN's -17.5, -19, -16: 7 of 9 pairs won, 1 tie
    assert by_pair.loc[("DQN", "DQN+LSTM"), "seed_prob_improvement"] == pytest.approx(7.5 / 9)
    assert by_pair.loc[("DQN", "SARSA+LSTM"), "same_verdict"]
    # the paper's one non-rejection (SARSA vs DQN+LSTM, drawn alike here) is not rejected either
    assert not by_pair.loc[("SARSA", "DQN+LSTM"), "reject"]
    # a test the paper did in the other direction fails here: p near 1, a different verdict
    flipped = {**games, "DQN": games["SARSA+LSTM"] + 3, "SARSA+LSTM": games["DQN"]}
    row = paper_tests(flipped, seeds).set_index(["method_1", "method_2"]).loc[("DQN", "SARSA+LSTM")]
    assert row.p > 0.99 and not row.reject and not row.same_verdict


def test_the_papers_tests_on_seeds_run_from_five_seeds_per_method():
    games, three = _paper_samples()
    assert paper_tests(games, three)["seed_p"].isna().all()  # 3 seeds each: not run
    assert paper_tests(games, three)["seed_reject"].isna().all()
    # five seeds each; DQN's all below DQN+LSTM's (p = 1/252), DQN+LSTM's and SARSA's interleaved
    five = {
        "DQN": np.array([-20.0, -19.5, -19.0, -18.5, -18.0]),
        "DQN+LSTM": np.array([-17.0, -16.1, -15.2, -14.3, -13.4]),
        "SARSA": np.array([-16.5, -15.6, -14.7, -13.8, -12.9]),
        "SARSA+LSTM": np.array([-12.0, -11.0, -10.0, -9.0, -8.0]),
    }
    df = paper_tests(games, five).set_index(["method_1", "method_2"])
    for (one, two), row in df.iterrows():
        ref = sps.mannwhitneyu(five[one], five[two], alternative="less").pvalue
        assert row.seed_p == pytest.approx(ref)
        assert row.seed_reject == (ref < 0.05 / 6)
        assert row.p == pytest.approx(
            sps.mannwhitneyu(games[one], games[two], alternative="less").pvalue
        )
    assert df.loc[("DQN", "DQN+LSTM"), "seed_p"] == pytest.approx(1 / 252)
    assert df.loc[("DQN", "DQN+LSTM"), "seed_reject"]
    assert not df.loc[("SARSA", "DQN+LSTM"), "seed_reject"]
    # one method with four seeds: its pairs are not tested on seeds, the others are
    four = {**five, "SARSA": five["SARSA"][:4]}
    df = paper_tests(games, four).set_index(["method_1", "method_2"])
    assert (
        np.isnan(df.loc[("DQN", "SARSA"), "seed_p"])
        and df.loc[("DQN", "SARSA"), "seed_reject"] is None
    )
    assert df.loc[("DQN", "DQN+LSTM"), "seed_p"] == pytest.approx(1 / 252)


def test_the_papers_tests_keep_the_pairs_the_study_has():
    games, seeds = _paper_samples()
    three = {m: games[m] for m in ("DQN", "SARSA", "SARSA+LSTM")}
    df = paper_tests(three, seeds)
    assert [(r.method_1, r.method_2) for r in df.itertuples()] == [
        ("DQN", "SARSA"),
        ("DQN", "SARSA+LSTM"),
        ("SARSA", "SARSA+LSTM"),
    ]
    assert paper_tests({"DQN": games["DQN"]}, seeds).empty  # one method: no pair


def test_beside_the_paper_puts_each_methods_figures_beside_the_studys():
    ci = pd.DataFrame(
        [
            {
                "method": m,
                "mean": -i,
                "mean_ci_low": -i - 1,
                "mean_ci_high": -i + 1,
                "mean_seed_ci_low": -i - 5,
                "mean_seed_ci_high": -i + 5,
                "iqm": -i,
                "iqm_ci_low": -i - 2,
                "iqm_ci_high": -i + 2,
                "iqm_seed_ci_low": -i - 6,
                "iqm_seed_ci_high": -i + 6,
            }
            for i, m in enumerate(["DQN", "SARSA+LSTM", "SARSA+GRU"])
        ]
    )
    t1m = pd.DataFrame(
        {
            "method": ["DQN", "SARSA+LSTM", "SARSA+GRU"],
            "steps": [5e5, 6e5, 7e5],
            "wall_hours": [4.0, 5.0, 6.0],
            "hours_at_median_rate": [2.0, 3.0, 4.0],
        }
    )
    df = beside_the_paper(ci, t1m).set_index("method")
    assert list(df.index) == ["DQN", "SARSA+LSTM"]  # a method the paper did not run: left out
    assert df.loc["DQN", "paper_mean"] == -18.18 and df.loc["SARSA+LSTM", "paper_mean"] == -15.17
    assert df.loc["SARSA+LSTM", "paper_steps"] == 573_230
    assert df.loc["DQN", "paper_hours"] == pytest.approx(4 + 57 / 60) == PAPER_RUNS["DQN"][1]
    assert df.loc["SARSA+LSTM", "paper_hours"] == pytest.approx(6 + 8 / 60)
    assert (df.loc["SARSA+LSTM", "mean"], df.loc["SARSA+LSTM", "steps"]) == (-1, 6e5)
    assert df.loc["SARSA+LSTM", "wall_hours"] == 5.0 and df.loc["SARSA+LSTM", "iqm_ci_low"] == -3
    assert df.loc["SARSA+LSTM", "hours_at_median_rate"] == 3.0
    assert df.loc["SARSA+LSTM", "mean_seed_ci_low"] == -6
    assert df.loc["SARSA+LSTM", "iqm_seed_ci_high"] == 5


def test_the_claims_table_gives_each_claim_its_p_on_games_and_on_seeds():
    games, _ = _paper_samples()
    five = {
        "DQN": np.array([-20.0, -19.5, -19.0, -18.5, -16.0]),  # its best ties one of DQN+LSTM's
        "DQN+LSTM": np.array([-17.0, -16.0, -15.2, -14.3, -13.4]),
        "SARSA": np.array([-16.5, -15.6, -14.7, -13.8, -12.9]),
        "SARSA+LSTM": np.array([-12.0, -11.0, -10.0, -9.0, -8.0]),
    }
    df = claims_table(paper_tests(games, five), five)
    assert list(df["the paper's claim"]) == [f"{a} < {b}" for a, b, _, _ in PAPER_TESTS]
    rows = df.set_index("the paper's claim")
    # the paper's own figures, its p below 0.001 in two digits, above it in three decimals
    assert rows.loc["DQN < DQN+LSTM", "paper: p"] == "1.0e-08 (rejected)"
    assert rows.loc["SARSA < DQN+LSTM", "paper: p"] == "0.027 (not rejected)"
    # DQN+LSTM's seeds beat DQN's in 23 pairs and tie in 1 (-16 and -16): 23.5 of 25
    seed_p = sps.mannwhitneyu(five["DQN"], five["DQN+LSTM"], alternative="less").pvalue
    assert 0.0083 < seed_p < 0.05
    games_p = sps.mannwhitneyu(games["DQN"], games["DQN+LSTM"], alternative="less").pvalue
    assert games_p < 0.001
    assert rows.loc["DQN < DQN+LSTM", "pooled games: p"] == f"{games_p:.1e} (rejected)"
    assert rows.loc["DQN < DQN+LSTM", "seeds' means: p"] == f"{seed_p:.3f} (not rejected)"
    assert rows.loc["DQN < DQN+LSTM", "seed pairs for the claim"] == "23.5 of 25"
    assert rows.loc["DQN < SARSA+LSTM", "seeds' means: p"] == "0.004 (rejected)"  # 1/252
    assert rows.loc["DQN < SARSA+LSTM", "seed pairs for the claim"] == "25 of 25"
    # three seeds of one method: its claims have no test on seeds, and 15 pairs (SARSA's
    # -16.5 below DQN's -16.0: 14 for the claim)
    three = {**five, "SARSA": five["SARSA"][:3]}
    rows = claims_table(paper_tests(games, three), three).set_index("the paper's claim")
    assert rows.loc["DQN < SARSA", "seeds' means: p"] == ""
    assert rows.loc["DQN < SARSA", "seed pairs for the claim"] == "14 of 15"
    assert rows.loc["DQN < DQN+LSTM", "seeds' means: p"] != ""


def test_the_glance_table_puts_the_papers_mean_beside_the_seeds():
    ci = pd.DataFrame(
        [
            {
                "method": "DQN",
                "mean": -1.28,
                "mean_seed_ci_low": -11.644,
                "mean_seed_ci_high": 11.307,
                "iqm": -2.647,
                "iqm_seed_ci_low": -11.62,
                "iqm_seed_ci_high": 11.714,
            },
            {
                "method": "SARSA+GRU",
                "mean": 3.0,
                "mean_seed_ci_low": np.nan,
                "mean_seed_ci_high": np.nan,
                "iqm": 2.5,
                "iqm_seed_ci_low": np.nan,
                "iqm_seed_ci_high": np.nan,
            },
        ]
    )
    per_model = pd.DataFrame(
        {
            "method": ["DQN", "SARSA+GRU", "DQN", "DQN"],
            "seed": [2, 0, 0, 1],
            "mean": [-3.64, 3.0, 11.47, -11.67],
        }
    )
    paper = {m: run[2] for m, run in PAPER_RUNS.items()}
    df = glance_table(ci, per_model, paper)
    assert df.to_dict("records") == [
        {
            "method": "DQN",
            "paper: mean (1 seed)": "-18.18",
            "mean [95% CI over seeds]": "-1.28 [-11.64, +11.31]",
            "IQM [95% CI over seeds]": "-2.65 [-11.62, +11.71]",
            "each seed's model": "+11.47, -11.67, -3.64",  # in seed order
        },
        {
            "method": "SARSA+GRU",  # the paper did not run it; one seed: no CI over seeds
            "paper: mean (1 seed)": "",
            "mean [95% CI over seeds]": "+3.00",
            "IQM [95% CI over seeds]": "+2.50",
            "each seed's model": "+3.00",
        },
    ]
    assert "paper: mean (1 seed)" not in glance_table(ci, per_model, {}).columns  # not Pong


def test_mann_whitney_equal_means_picks_x():
    assert mann_whitney_one_sided([0.0, 2.0], [1.0, 1.0])["better"] == "x"
    assert mann_whitney_one_sided([0.0, 1.9], [1.0, 1.0])["better"] == "y"


def test_mann_whitney_with_ties_matches_scipy():
    x = np.array([1, 2, 2, 3, 3, 3, 4, 5], dtype=float)
    y = np.array([1, 1, 2, 2, 3, 4], dtype=float)
    r = mann_whitney_one_sided(x, y)
    ref = sps.mannwhitneyu(x, y, alternative="greater")
    assert r["better"] == "x"
    assert (r["u"], r["p"]) == pytest.approx((ref.statistic, ref.pvalue))


# --- multiple-comparison corrections ---------------------------------------------------------


def test_bonferroni_strict_threshold():
    p = [0.001, 0.008, 0.05 / 6, 0.009, 0.2, 0.04]
    threshold, reject = bonferroni(p)
    assert threshold == pytest.approx(0.05 / 6)
    assert reject == [True, True, False, False, False, False]
    threshold, reject = bonferroni([0.02, 0.03], alpha=0.1)
    assert threshold == pytest.approx(0.05)
    assert reject == [True, True]


def test_holm_known_set():
    # sorted: 0.005 <= .0125 rej; 0.01 <= .01667 rej; 0.03 > .025 stop (0.04 <= .05 not reached)
    assert holm([0.01, 0.04, 0.03, 0.005]) == [True, False, False, True]


def test_holm_all_rejected():
    # sorted: 0.001 <= .0125, 0.012 <= .01667, 0.02 <= .025, 0.045 <= .05
    assert holm([0.045, 0.001, 0.02, 0.012]) == [True, True, True, True]


def test_holm_none_rejected():
    # smallest 0.02 > 0.05 / 3
    assert holm([0.02, 0.5, 0.3]) == [False, False, False]


def test_holm_boundary_inclusive_and_alpha():
    assert holm([0.0125, 0.5, 0.5, 0.5]) == [True, False, False, False]
    assert holm([0.04, 0.06], alpha=0.1) == [True, True]
    assert holm([0.04, 0.06], alpha=0.05) == [False, False]


# --- pairwise tables ---------------------------------------------------------------------------


def _four_methods():
    rng = np.random.default_rng(7)
    return {
        "dqn": rng.normal(0.0, 1.0, 40),
        "sarsa": rng.normal(0.3, 1.0, 40),
        "dqn_lstm": rng.normal(3.0, 1.0, 40),
        "sarsa_lstm": rng.normal(-3.0, 1.0, 40),
    }


def test_pairwise_tests_four_methods():
    samples = _four_methods()
    df = pairwise_tests(samples)
    assert list(df.columns) == PAIRWISE_COLUMNS
    assert len(df) == 6
    assert list(zip(df["a"], df["b"], strict=True)) == list(itertools.combinations(samples, 2))
    for row in df.itertuples():
        x, y = samples[row.a], samples[row.b]
        r = mann_whitney_one_sided(x, y)
        assert row.better == (row.a if x.mean() >= y.mean() else row.b)
        assert {row.better, row.worse} == {row.a, row.b}
        assert row.mean_a == pytest.approx(x.mean())
        assert row.mean_b == pytest.approx(y.mean())
        assert (row.u, row.p) == pytest.approx((r["u"], r["p"]))
        assert row.prob_improvement == pytest.approx(
            probability_of_improvement(samples[row.better], samples[row.worse])
        )
    assert np.allclose(df["bonferroni_threshold"], 0.05 / 6)
    assert list(df["reject_bonferroni"]) == bonferroni(list(df["p"]))[1]
    assert list(df["reject_holm"]) == holm(list(df["p"]))
    top = df[(df["a"] == "dqn_lstm") & (df["b"] == "sarsa_lstm")].iloc[0]
    assert top["better"] == "dqn_lstm" and top["reject_bonferroni"] and top["reject_holm"]


def test_pairwise_tests_too_few_methods():
    df = pairwise_tests({"dqn": np.arange(5.0)})
    assert len(df) == 0
    assert list(df.columns) == PAIRWISE_COLUMNS
    assert len(pairwise_tests({})) == 0


def test_per_seed_tests():
    five = {"a": np.arange(5.0) + 10, "b": np.arange(5.0)}
    df = per_seed_tests(five)
    assert len(df) == 1
    assert df["p"].iloc[0] == pytest.approx(1 / 252)  # exact, perfect separation of 5 vs 5
    assert df["reject_bonferroni"].iloc[0]
    four = {k: v[:4] for k, v in five.items()}
    assert per_seed_tests(four)["p"].iloc[0] == pytest.approx(1 / 70)
    empty = per_seed_tests({"a": np.arange(5.0), "b": np.array([1.0])})
    assert len(empty) == 0 and list(empty.columns) == PAIRWISE_COLUMNS


# --- smoothing and summary statistics --------------------------------------------------------


@pytest.mark.parametrize("adjust", [False, True])
@pytest.mark.parametrize("alpha", [0.05, 0.3, 1.0])
def test_ewma_matches_pandas(alpha, adjust):
    x = np.random.default_rng(3).normal(size=60).cumsum()
    ref = pd.Series(x).ewm(alpha=alpha, adjust=adjust).mean().to_numpy()
    np.testing.assert_allclose(ewma(x, alpha, adjust=adjust), ref, rtol=1e-12, atol=1e-12)


def test_ewma_hand_values_and_errors():
    np.testing.assert_allclose(ewma([0.0, 1.0], 0.5), [0.0, 0.5])
    np.testing.assert_allclose(ewma([0.0, 1.0], 0.5, adjust=True), [0.0, 1 / 1.5])
    assert ewma([], 0.5).size == 0
    with pytest.raises(ValueError):
        ewma([1.0], 0.0)
    with pytest.raises(ValueError):
        ewma([1.0, np.nan], 0.5)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 9, 100, 101])
def test_iqm_and_bootstrap_iqm_equal_scipys_trim_mean(n):
    a = np.random.default_rng(n).normal(size=(3, n)).round(1)  # ties too
    assert iqm(a[0]) == sps.trim_mean(a[0], 0.25)
    if n < 3:
        return
    # one stratum: the bootstrap is scipy's own, with scipy's trim_mean as the statistic
    ours = stratified_bootstrap_ci([a[1]], statistic="iqm", n_resamples=200, seed=3)
    theirs = sps.bootstrap(
        (a[1],),
        lambda x, axis=-1: sps.trim_mean(x, 0.25, axis=axis),
        n_resamples=200,
        vectorized=True,
        method="percentile",
        rng=np.random.default_rng(3),
    ).confidence_interval
    assert ours[1:] == (theirs.low, theirs.high)


def test_iqm_hand_values():
    assert iqm(np.arange(1.0, 9.0)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert iqm([[100.0, 1.0], [2.0, -50.0]]) == pytest.approx(1.5)  # flattened: mean of 1, 2


@pytest.mark.parametrize("ties", [False, True])
def test_probability_of_improvement_brute_force(ties):
    rng = np.random.default_rng(5)
    if ties:
        x, y = rng.integers(0, 4, 23).astype(float), rng.integers(0, 4, 17).astype(float)
    else:
        x, y = rng.normal(0.2, 1, 23), rng.normal(0, 1, 17)
    brute = sum((a > b) + 0.5 * (a == b) for a in x for b in y) / (x.size * y.size)
    assert probability_of_improvement(x, y) == pytest.approx(brute, abs=1e-12)
    u = sps.mannwhitneyu(x, y).statistic
    assert probability_of_improvement(x, y) == pytest.approx(u / (x.size * y.size))
    assert probability_of_improvement(x, y) + probability_of_improvement(y, x) == pytest.approx(1)


# --- stratified bootstrap --------------------------------------------------------------------


def test_bootstrap_covers_true_mean():
    rng = np.random.default_rng(123)
    groups = [rng.normal(3.0, 1.0, 30) for _ in range(6)]
    point, low, high = stratified_bootstrap_ci(groups, n_resamples=1000, seed=0)
    assert point == pytest.approx(np.concatenate(groups).mean())
    assert low < 3.0 < high
    assert low < point < high
    assert high - low < 0.6  # sd 1, n 180: width about 4 / sqrt(180) = 0.3


def test_bootstrap_coverage():
    rng = np.random.default_rng(2024)
    covered = 0
    for i in range(40):
        groups = [rng.normal(3.0, 1.0, 20) for _ in range(5)]
        _, low, high = stratified_bootstrap_ci(groups, n_resamples=300, seed=i)
        covered += low <= 3.0 <= high
    assert 0.8 <= covered / 40 <= 1.0


def test_bootstrap_resamples_within_strata():
    # Stratum means are in {0, .5, 1} and {10, 10.5, 11}: every stratified resample's mean lies
    # in [5, 6]; a pooled (unstratified) bootstrap would reach far below 5.
    _, low, high = stratified_bootstrap_ci([[0.0, 1.0], [10.0, 11.0]], n_resamples=500)
    assert 5.0 <= low < high <= 6.0
    # a single-value stratum is held fixed: resample means (s + 10) / 3, s in {0, 1, 2}
    point, low, high = stratified_bootstrap_ci([[0.0, 1.0], [10.0]], n_resamples=500)
    assert point == pytest.approx(11 / 3)
    assert low == pytest.approx(10 / 3) and high == pytest.approx(4.0)


def test_bootstrap_iqm_point_and_seed():
    rng = np.random.default_rng(9)
    groups = [rng.normal(0.0, 1.0, n) for n in (12, 20, 15)]
    point, low, high = stratified_bootstrap_ci(groups, statistic="iqm", n_resamples=400)
    assert point == pytest.approx(iqm(np.concatenate(groups)))
    assert point != pytest.approx(np.concatenate(groups).mean())
    assert low < point < high
    again = stratified_bootstrap_ci(groups, statistic="iqm", n_resamples=400)
    assert again == (point, low, high)
    other = stratified_bootstrap_ci(groups, statistic="iqm", n_resamples=400, seed=1)
    assert other != (point, low, high)


@pytest.mark.parametrize("statistic", ["mean", "iqm"])
def test_bootstrap_degenerate(statistic):
    assert stratified_bootstrap_ci([np.full(5, 2.0), np.full(3, 2.0)], statistic) == (2.0,) * 3
    assert stratified_bootstrap_ci([[1.0], [2.0], [3.0]], statistic) == (2.0,) * 3


def test_bootstrap_bad_input():
    with pytest.raises(ValueError):
        stratified_bootstrap_ci([], "mean")
    with pytest.raises(ValueError):
        stratified_bootstrap_ci([[1.0, 2.0]], "median")


# --- two-stage (seed) bootstrap --------------------------------------------------------------


def test_seed_bootstrap_by_hand():
    # Two constant seeds, 0 and 10: the two seeds drawn are (0, 0), (10, 10) with probability
    # 1/4 each and one of each with 1/2, so the resampled mean is 0, 10 or 5: CI [0, 10].
    assert seed_bootstrap_ci([[0.0] * 3, [10.0] * 3]) == (5.0, 0.0, 10.0)
    # Unequal sizes pool the games: one of each gives (2 * 0 + 4 * 10) / 6, the point too.
    # The IQM of 0, 0, 10, 10, 10, 10 is 7.5 (the middle four); all of one seed: 0 or 10.
    assert seed_bootstrap_ci([[0.0] * 2, [10.0] * 4], "iqm") == (7.5, 0.0, 10.0)
    point, low, high = seed_bootstrap_ci([[0.0] * 2, [10.0] * 4])
    assert (point, low, high) == (pytest.approx(40 / 6), 0.0, 10.0)


def test_seed_bootstrap_widens_with_the_spread_between_seeds():
    rng = np.random.default_rng(5)
    apart = [rng.normal(mu, 1.0, 100) for mu in (-10.0, 0.0, 10.0)]
    _, s_low, s_high = stratified_bootstrap_ci(apart)
    _, low, high = seed_bootstrap_ci(apart)
    assert s_high - s_low < 1.0 and -8.0 > low > -10.5 and 8.0 < high < 10.5
    # seeds alike (the same games thrice): no spread between seeds to add
    alike = [apart[1]] * 3
    _, s_low, s_high = stratified_bootstrap_ci(alike, n_resamples=4000)
    _, low, high = seed_bootstrap_ci(alike, n_resamples=4000)
    assert high - low == pytest.approx(s_high - s_low, rel=0.15)


def test_seed_bootstrap_covers_the_methods_mean_where_the_game_bootstrap_does_not():
    # Each simulated study: 5 seeds whose true means spread (sd 3) around the method's mean 0,
    # 100 games each (sd 1). CIs over the games of these models miss the method's mean.
    rng = np.random.default_rng(11)
    seed_hits = game_hits = 0
    for i in range(100):
        groups = [rng.normal(rng.normal(0.0, 3.0), 1.0, 100) for _ in range(5)]
        _, low, high = seed_bootstrap_ci(groups, n_resamples=400, seed=i)
        seed_hits += low <= 0.0 <= high
        _, low, high = stratified_bootstrap_ci(groups, n_resamples=400, seed=i)
        game_hits += low <= 0.0 <= high
    assert seed_hits >= 75 and game_hits <= 25


def test_seed_bootstrap_one_seed_and_bad_input():
    point, low, high = seed_bootstrap_ci([[1.0, 2.0, 3.0]])
    assert point == 2.0 and np.isnan(low) and np.isnan(high)
    two = list(np.random.default_rng(0).normal(size=(2, 10)))
    assert seed_bootstrap_ci(two) == seed_bootstrap_ci(two) != seed_bootstrap_ci(two, seed=1)
    with pytest.raises(ValueError):
        seed_bootstrap_ci([[], []])
    with pytest.raises(ValueError):
        seed_bootstrap_ci([[1.0], [2.0]], "median")
