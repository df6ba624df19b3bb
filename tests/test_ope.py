"""Off-policy evaluation on RHC-shaped data: loader, screening, policies, estimators and the CLI (synthetic data only)."""

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_dpc import rhc
from sb3_dpc.ope.data import (
    DROPPED,
    RHC_COLUMNS,
    STANDARD_COVARIATES,
    SYNTHETIC_W,
    SYNTHETIC_Z,
    WEIGHT_MISSING,
    encode_rhc,
    load_rhc,
    make_synthetic_rhc,
    read_rhc_csv,
    rhc_outcome,
    write_rhc_csv,
)
from sb3_dpc.ope.estimators import (
    ESTIMATORS,
    MomentModel,
    bootstrap_rows,
    least_squares,
    make_estimator,
    replicate_values,
    two_stage_least_squares,
)
from sb3_dpc.ope.policies import POLICIES, always_treat, never_treat, treatment_probabilities
from sb3_dpc.ope.screening import (
    SEED_PROXY_W,
    SEED_PROXY_Z,
    STANDARD_PROXY_W,
    STANDARD_PROXY_Z,
    chi_squared_test,
    proxy_set,
    rank_proxies,
    screen_proxies,
    spearman_test,
)
from sb3_dpc.rhc import ATE_FIELDS, main

#: a tiny budget for the tests that only check plumbing
TINY = {"hidden_sizes": (16,), "max_gradient_steps": 10, "batch_size": 64}


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def synthetic_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    table, _ = make_synthetic_rhc(400, seed=3, truth_samples=1000)
    path = tmp_path_factory.mktemp("rhc") / "rhc.csv"
    write_rhc_csv(table, path)
    return path


#: the 68 columns of X in the standard analysis (ATbounds::RHC less Z = pafi1, paco21 and W = ph1, hema1)
STANDARD_X = (
    "age", "edu", "das2d3pc", "surv2md1", "aps1", "scoma1", "wtkilo1", "temp1", "meanbp1", "resp1", "hrt1", "wblc1",
    "sod1", "pot1", "crea1", "bili1", "alb1", "cardiohx", "chfhx", "dementhx", "psychhx", "chrpulhx", "renalhx",
    "liverhx", "gibledhx", "malighx", "immunhx", "transhx", "amihx", "sex=Female", "dnr1=Yes", "resp=Yes", "card=Yes",
    "neuro=Yes", "gastr=Yes", "renal=Yes", "meta=Yes", "hema=Yes", "seps=Yes", "trauma=Yes", "ortho=Yes", "cat1=CHF",
    "cat1=COPD", "cat1=Cirrhosis", "cat1=Colon Cancer", "cat1=Coma", "cat1=Lung Cancer", "cat1=MOSF w/Malignancy",
    "cat1=MOSF w/Sepsis", "ca=Yes", "ca=Metastatic", "ninsclas=Medicaid", "ninsclas=Medicare",
    "ninsclas=Medicare & Medicaid", "ninsclas=No insurance", "ninsclas=Private & Medicare", "race=black", "race=other",
    "income=$11-$25k", "income=$25-$50k", "income=> $50k", "cat2=Cirrhosis", "cat2=Colon Cancer", "cat2=Coma",
    "cat2=Lung Cancer", "cat2=MOSF w/Malignancy", "cat2=MOSF w/Sepsis", "wtkilo1=0",
)  # fmt: skip


def test_standard_coding_column_set(synthetic_csv: Path) -> None:
    table = read_rhc_csv(synthetic_csv)
    table["wtkilo1"] = np.where(np.arange(400) < 7, "0.00000", table["wtkilo1"])
    data = encode_rhc(table, ("pafi1", "paco21"), ("ph1", "hema1"))
    assert data.x_names == STANDARD_X and len(STANDARD_X) == 68 and data.x.shape == (400, 68)
    # 72 covariates of the standard analysis (71 columns + the derived weight indicator) less the 4 proxies
    assert len(STANDARD_COVARIATES) == 21 + 12 + 12 + 5 + 1 and not {"adld3p", "urin1"} & set(STANDARD_COVARIATES)
    x = dict(zip(data.x_names, data.x.T, strict=True))
    # dummies against the reference level: cat2 "NA" (no secondary category) is all zeros, never a column
    cat2 = [x[name] for name in data.x_names if name.startswith("cat2=")]
    np.testing.assert_array_equal(np.sum(cat2, axis=0), table["cat2"] != "NA")
    np.testing.assert_array_equal(x["ca=Yes"] + x["ca=Metastatic"], table["ca"] != "No")
    np.testing.assert_array_equal(x["sex=Female"], table["sex"] == "Female")
    np.testing.assert_array_equal(x[WEIGHT_MISSING], np.arange(400) < 7)
    # continuous columns standardised, 0 / 1 columns as they are
    assert abs(x["age"].mean()) < 1e-4 and abs(x["age"].std() - 1) < 1e-3
    assert {name for name, column in x.items() if not set(np.unique(column)) <= {0.0, 1.0}} <= set(STANDARD_X[:17])
    # a categorical proxy: its non-reference dummies
    data = encode_rhc(table, ("pafi1",), ("ph1", "ca"))
    assert data.w_names == ("ph1", "ca=Yes", "ca=Metastatic") and "ca=Yes" not in data.x_names
    assert len(data.x_names) == 72 - 2 - 2


def test_standard_coding_rejects_what_it_cannot_code(synthetic_csv: Path) -> None:
    table = read_rhc_csv(synthetic_csv)
    bad = {**table, "race": np.where(np.arange(400) == 0, "asian", table["race"])}
    with pytest.raises(
        ValueError, match=r"race has level\(s\) \['asian'\] outside the standard coding's \['black', 'other', 'white'\]"
    ):
        encode_rhc(bad, ("pafi1",), ("ph1",))
    bad = {**table, "alb1": np.where(np.arange(400) == 0, "NA", table["alb1"])}
    with pytest.raises(ValueError, match="alb1 has 1 missing value.*covariates='full'"):
        encode_rhc(bad, ("pafi1",), ("ph1",))
    assert encode_rhc(bad, ("pafi1",), ("ph1",), covariates="full").x.shape[0] == 400
    with pytest.raises(ValueError, match=r"unknown covariate coding 'hirano'; allowed: \['standard', 'full'\]"):
        encode_rhc(table, ("pafi1",), ("ph1",), covariates="hirano")


def test_outcomes(synthetic_csv: Path) -> None:
    table = read_rhc_csv(synthetic_csv)
    table["sadmdte"] = np.array(["100", "100", "100"] + ["100"] * 397)
    table["lstctdte"] = np.array(["101", "129", "190"] + ["100"] * 397)
    np.testing.assert_array_equal(rhc_outcome(table, "last_contact_30")[:4], [1, 29, 30, 0])
    np.testing.assert_array_equal(rhc_outcome(table), table["t3d30"].astype(np.float32))
    data = encode_rhc(table, ("pafi1",), ("ph1",), outcome="last_contact_30")
    assert data.outcome[1] == 29
    with pytest.raises(ValueError, match=r"unknown outcome 'dth30'; allowed: \['t3d30', 'last_contact_30'\]"):
        rhc_outcome(table, "dth30")
    del table["lstctdte"]
    with pytest.raises(ValueError, match="needs the column 'lstctdte'"):
        rhc_outcome(table, "last_contact_30")


def test_full_coding(synthetic_csv: Path) -> None:
    table = read_rhc_csv(synthetic_csv)
    assert list(table) == list(RHC_COLUMNS)
    data = load_rhc(synthetic_csv, proxy_z=("pafi1", "paco21"), proxy_w=("ph1", "ca"), covariates="full")
    assert data.x.shape == (400, len(data.x_names)) and data.x.dtype == np.float32
    assert data.z_names == ("pafi1", "paco21")
    # categoricals one-hot (3 levels -> 3 columns), never integer codes; proxies leave X
    assert data.w_names == ("ph1", "ca=Metastatic", "ca=No", "ca=Yes")
    assert set(np.unique(data.proxy_w[:, 1:])) == {0.0, 1.0} and (data.proxy_w[:, 1:].sum(1) == 1).all()
    assert not {"pafi1", "paco21", "ph1"} & set(data.x_names) and not any(n.startswith("ca=") for n in data.x_names)
    assert "cat1=ARF" in data.x_names and "sex=Male" in data.x_names and "sex=Female" not in data.x_names
    # "NA": an indicator for continuous columns (median-imputed), a level for categorical ones
    assert {"adld3p=NA", "urin1=NA", "cat2=NA"} <= set(data.x_names)
    assert np.isfinite(data.x).all()
    # continuous covariates standardised, binary ones kept 0 / 1, post-treatment columns dropped
    age = data.x[:, data.x_names.index("age")]
    assert abs(age.mean()) < 1e-4 and abs(age.std() - 1) < 1e-3
    assert set(np.unique(data.x[:, data.x_names.index("cardiohx")])) <= {0.0, 1.0}
    assert not {*DROPPED, "t3d30", "swang1"} & {name.split("=")[0] for name in data.x_names}
    assert set(np.unique(data.action)) == {0.0, 1.0}
    np.testing.assert_allclose(data.outcome, table["t3d30"].astype(np.float32))


def test_loader_rejects_missing_columns(synthetic_csv: Path, tmp_path: Path) -> None:
    table = read_rhc_csv(synthetic_csv)
    del table["swang1"], table["pafi1"]
    write_rhc_csv(table, tmp_path / "bad.csv")
    with pytest.raises(ValueError, match=r"missing required column\(s\) \['swang1', 'pafi1'\]"):
        read_rhc_csv(tmp_path / "bad.csv")
    with pytest.raises(FileNotFoundError, match="--data"):
        read_rhc_csv(tmp_path / "absent.csv")


def test_loader_rejects_non_numeric_proxies(synthetic_csv: Path, tmp_path: Path) -> None:
    table = read_rhc_csv(synthetic_csv)
    table["pafi1"] = table["pafi1"].astype(object)
    table["pafi1"][:5] = "high"
    write_rhc_csv(table, tmp_path / "bad.csv")
    with pytest.raises(ValueError, match=r"\['pafi1'\] have non-numeric values \(pafi1: 'high'\)"):
        load_rhc(tmp_path / "bad.csv")


def test_encode_rejects_unusable_proxies(synthetic_csv: Path) -> None:
    table = read_rhc_csv(synthetic_csv)
    for z, w, message in (
        (("urin1",), ("ph1",), r"\['urin1'\] are not complete baseline covariates"),
        (("dth30",), ("ph1",), r"\['dth30'\] are not complete"),
        (("ph1",), ("ph1",), "both an action- and an outcome-inducing proxy"),
        ((), ("ph1",), "at least one proxy of each kind"),
    ):
        with pytest.raises(ValueError, match=message):
            encode_rhc(table, z, w)


def test_association_tests() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal(500)
    rho, log_p = spearman_test(x, np.exp(x))
    assert rho == pytest.approx(1.0) and log_p < -100
    rho, log_p = spearman_test(x, rng.standard_normal(500))
    assert abs(rho) < 0.15 and log_p > -3
    labels = rng.integers(3, size=500)
    statistic, log_p = chi_squared_test(labels, rng.integers(2, size=500))
    assert log_p > -3
    statistic, log_p = chi_squared_test(labels, labels > 0)
    assert statistic > 100 and log_p < -20


def test_screening_ranks_planted_proxies_first() -> None:
    table, _ = make_synthetic_rhc(1000, seed=1, truth_samples=1000)
    rng = np.random.default_rng(0)
    action = (table["swang1"] == "RHC").astype(float)
    outcome = table["t3d30"].astype(float)
    # temp1 tracks the treatment decision only, alb1 the outcome only
    table["temp1"] = np.char.mod("%.4f", 37 + action + 0.3 * rng.standard_normal(1000))
    table["alb1"] = np.char.mod("%.4f", 3 + outcome / 10 + 0.1 * rng.standard_normal(1000))
    screening = screen_proxies(table)
    assert {row.test for row in screening} == {"spearman", "chi2"}
    z_ranking, w_ranking = rank_proxies(screening)
    assert z_ranking[0] == "temp1" and w_ranking[0] == "alb1"
    assert not set(z_ranking) & set(w_ranking)
    assert proxy_set(4, z_ranking, w_ranking) == (z_ranking[:2], w_ranking[:2])


def test_seed_proxy_preset() -> None:
    assert proxy_set(4, SEED_PROXY_Z, SEED_PROXY_W) == (STANDARD_PROXY_Z, STANDARD_PROXY_W)
    assert proxy_set(8, SEED_PROXY_Z, SEED_PROXY_W) == (SEED_PROXY_Z, SEED_PROXY_W)
    for size in (3, 0, 10):
        with pytest.raises(ValueError, match="proxy-set size"):
            proxy_set(size, SEED_PROXY_Z, SEED_PROXY_W)


def test_policies_are_validated(synthetic_csv: Path) -> None:
    data = load_rhc(synthetic_csv)
    probabilities = treatment_probabilities(POLICIES, data)
    assert probabilities["always"].min() == 1 and probabilities["never"].max() == 0
    np.testing.assert_array_equal(probabilities["clinicians"], data.action)
    with pytest.raises(ValueError, match="'half' must return"):
        treatment_probabilities({"half": lambda d: np.full(3, 0.5)}, data)
    with pytest.raises(ValueError, match=r"'bad' must return probabilities in \[0, 1\]"):
        treatment_probabilities({"bad": lambda d: np.full(d.n_rows, 2.0)}, data)
    with pytest.raises(ValueError, match="unknown estimator 'ipw'"):
        make_estimator("ipw")


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_estimators_are_seeded_and_take_any_policy(name: str, synthetic_csv: Path) -> None:
    data = load_rhc(synthetic_csv)
    policies = {"always": always_treat, "never": never_treat, "coin": lambda d: np.full(d.n_rows, 0.5)}
    values = make_estimator(name, seed=1, **TINY).estimate(data, policies)
    assert values == make_estimator(name, seed=1, **TINY).estimate(data, policies)
    assert all(np.isfinite(value) for value in values.values())
    if name not in ("ols", "p2sls"):  # the fitted (neural) estimators draw from their seed
        assert values != make_estimator(name, seed=2, **TINY).estimate(data, policies)
    if name in ("ols", "p2sls", "vanilla", "dpc", "pci"):
        # plug-in estimators, and PCI's (1 - p) h0 + p h1 + pi(A | x) correction, are linear in the policy
        assert values["coin"] == pytest.approx((values["always"] + values["never"]) / 2, abs=1e-4)


def _synthetic_design(n: int = 600, seed: int = 0) -> tuple[np.ndarray, ...]:
    """A heteroskedastic linear IV problem: y = 1 + 2 a + w b + x c + e, with w endogenous and z its instruments."""
    rng = np.random.default_rng(seed)
    u, x = rng.standard_normal(n), rng.standard_normal((n, 3))
    z = u[:, None] + rng.standard_normal((n, 2))
    a = (rng.random(n) < 1 / (1 + np.exp(-u))).astype(float)
    w = np.column_stack([u + rng.standard_normal(n), u + z[:, 0] + rng.standard_normal(n)])
    y = 1 + 2 * a + w @ [0.5, -1.0] + x @ [1.0, 0.0, -0.5] + (1 + np.abs(x[:, 0])) * rng.standard_normal(n)
    return y, a, w, z, x


def test_ols_is_the_closed_form_regression() -> None:
    y, a, w, z, x = _synthetic_design()
    design = np.column_stack([np.ones(len(y)), a, x, z, w])
    coefficients = np.linalg.lstsq(design, y, rcond=None)[0]
    residuals = y - design @ coefficients
    bread = np.linalg.inv(design.T @ design)
    meat = sum(r**2 * np.outer(d, d) for d, r in zip(design, residuals, strict=True))
    fit = least_squares(y, a, np.column_stack([x, z, w, np.ones(len(y))]))  # a constant column is dropped
    assert fit.effect.ate == pytest.approx(coefficients[1], abs=1e-10)
    assert fit.effect.se == pytest.approx(np.sqrt((bread @ meat @ bread)[1, 1]), rel=1e-8)
    sigma2 = residuals @ residuals / (len(y) - design.shape[1])
    assert fit.effect.se_classical == pytest.approx(np.sqrt(sigma2 * bread[1, 1]), rel=1e-8)
    assert fit.effect.ci_low == pytest.approx(fit.effect.ate - 1.959964 * fit.effect.se, abs=1e-5)
    # repeated rows are frequency weights: a bootstrap resample is weighted least squares
    rows = bootstrap_rows(len(y), 3)
    counts = np.bincount(rows, minlength=len(y)).astype(float)
    root = np.sqrt(counts)
    weighted = np.linalg.lstsq(design * root[:, None], y * root, rcond=None)[0]
    assert least_squares(y[rows], a[rows], np.column_stack([x, z, w])[rows]).effect.ate == pytest.approx(weighted[1])
    # a spanned column (a one-hot group's last level, a constant) is dropped, in order; A cannot be
    spanned = least_squares(y, a, np.column_stack([x, z, z[:, 0] + z[:, 1], w]))
    assert spanned.effect.ate == pytest.approx(coefficients[1]) and spanned.keep.tolist() == [True] * 5 + [False, True, True]
    with pytest.raises(ValueError, match="the treatment A is constant"):
        least_squares(y, np.ones(len(y)), x)


def test_p2sls_is_two_stage_least_squares_with_the_iv_sandwich() -> None:
    y, a, w, z, x = _synthetic_design()
    n, ones = len(y), np.ones(len(y))
    # the explicit two stages: W on (1, A, Z, X), then Y on (1, A, W_hat, X)
    first = np.column_stack([ones, a, z, x])
    w_hat = first @ np.linalg.lstsq(first, w, rcond=None)[0]
    second = np.column_stack([ones, a, w_hat, x])
    two_stage = np.linalg.lstsq(second, y, rcond=None)[0]
    fit = two_stage_least_squares(y, a, w, z, x)
    np.testing.assert_allclose(fit.coefficients, two_stage, atol=1e-9)
    # reference SE, just-identified: the M-estimation sandwich G^-1 S G^-T of the moments Q^T (y - R b) (Stefanski &
    # Boos 2002), with a numerical Jacobian G
    regressors = np.column_stack([ones, a, w, x])

    def moments(b: np.ndarray) -> np.ndarray:
        return first * (y - regressors @ b)[:, None]

    jacobian = np.column_stack(
        [(moments(fit.coefficients + h) - moments(fit.coefficients - h)).mean(0) / 2e-6 for h in 1e-6 * np.eye(len(two_stage))]
    )
    scores = moments(fit.coefficients)
    inverse = np.linalg.inv(jacobian)
    sandwich = inverse @ (scores.T @ scores / n) @ inverse.T / n
    assert fit.effect.se == pytest.approx(np.sqrt(sandwich[1, 1]), rel=1e-5)
    # the naive second-stage OLS SE ignores the first stage and differs
    assert least_squares(y, a, np.column_stack([w_hat, x])).effect.se != pytest.approx(fit.effect.se, rel=0.05)
    # over-identified (3 instruments for 2 proxies): the GMM sandwich with weight (Q^T Q)^-1
    z3 = np.column_stack([z, z[:, 0] * z[:, 1]])
    over = two_stage_least_squares(y, a, w, z3, x)
    q = np.column_stack([ones, a, z3, x])
    e = y - regressors @ over.coefficients
    weight = np.linalg.inv(q.T @ q)
    g = regressors.T @ q @ weight
    bread = np.linalg.inv(g @ q.T @ regressors)
    gmm = bread @ g @ ((q * e[:, None]).T @ (q * e[:, None])) @ g.T @ bread
    assert over.effect.se == pytest.approx(np.sqrt(gmm[1, 1]), rel=1e-8)
    with pytest.raises(
        ValueError, match="at least as many action-inducing proxy columns as outcome-inducing ones, got 1 Z and 2 W"
    ):
        two_stage_least_squares(y, a, w, z[:, :1], x)


def test_p2sls_needs_as_many_z_as_w(synthetic_csv: Path) -> None:
    data = load_rhc(synthetic_csv, proxy_z=("pafi1",), proxy_w=("ph1", "hema1"))
    assert "Z has 1 columns and W 2" in make_estimator("p2sls").unsupported(data)
    with pytest.raises(ValueError, match="p2sls: not identified"):
        replicate_values("p2sls", data, POLICIES, n_runs=2)
    assert make_estimator("ols").unsupported(data) is None


def test_bootstrap_is_seeded_and_shared() -> None:
    rows = bootstrap_rows(500, 7)
    np.testing.assert_array_equal(rows, bootstrap_rows(500, 7))
    assert rows.shape == (500,) and (np.diff(rows) >= 0).all() and len(np.unique(rows)) < 400
    assert not np.array_equal(rows, bootstrap_rows(500, 8))
    table, _ = make_synthetic_rhc(500, seed=2, truth_samples=1000)
    data = encode_rhc(table, SYNTHETIC_Z, SYNTHETIC_W)
    first = replicate_values("pci", data, POLICIES, n_runs=2, seed=4, estimator_kwargs=TINY)
    again = replicate_values("pci", data, POLICIES, n_runs=2, seed=4, estimator_kwargs=TINY)
    assert first.runs == again.runs and first.point == again.point
    assert replicate_values("pci", data, POLICIES, n_runs=2, seed=5, estimator_kwargs=TINY).runs != first.runs
    # every estimator sees the same resamples: resample r is bootstrap_rows(n, seed + 1 + r)
    ols = replicate_values("ols", data, POLICIES, n_runs=3, seed=4)
    for run, values in enumerate(ols.runs):
        assert values == make_estimator("ols").estimate(data.index(bootstrap_rows(500, 4 + 1 + run)), POLICIES)
    ates = [v["always"] - v["never"] for v in ols.runs]
    _, se, low, high = ols.interval(lambda v: v["always"] - v["never"])
    assert se == pytest.approx(np.subtract(*np.percentile(ates, [75, 25])) / 1.34898)
    assert (low, high) == pytest.approx(tuple(np.percentile(ates, [2.5, 97.5])))
    assert ols.effect is not None and ols.effect.ate == pytest.approx(ols.point["always"] - ols.point["never"])
    # ols, with an intercept, reproduces each resample's mean outcome as the clinicians' value: the protocol's floor
    reference = float(data.outcome.mean()) + 0.5
    np.testing.assert_allclose(
        rhc.log_mse({("ols", 2): ols}, reference)[("ols", 2)], rhc.bootstrap_floor(data.outcome, 3, 4, reference), atol=1e-4
    )  # the float32 outcome's means


def test_resamples_record_their_patients(synthetic_csv: Path) -> None:
    data = load_rhc(synthetic_csv)
    resample = data.index(np.array([3, 3, 5]))
    np.testing.assert_array_equal(resample.patient, [3, 3, 5])
    np.testing.assert_array_equal(resample.index(np.array([0, 2])).patient, [3, 5])
    assert data.patient is None and (data.patients == np.arange(400)).all()


def test_proximal_estimators_recover_the_linear_truth() -> None:
    """
    Synthetic data with a linear outcome model and a known confounded effect (hidden U raises treatment and shortens
    survival; true ATE = 2 days; nuisance covariates held constant; Z = 4 measurements of U, W = 3): p2sls lands
    within its 95 % sandwich interval, PCI and DPC within 0.5 days (a quarter of the effect; over seeds 0-3 at this
    size their errors were -0.53 ... +0.08 and -0.32 ... +0.03, results/rhc/synthetic_truth.md), each closer than the
    confounded OLS and vanilla regressions (biased by -0.6 ... -1.4 days).
    """
    table, truth = make_synthetic_rhc(2000, seed=3, noise_covariates=False, truth_samples=50_000)
    data = encode_rhc(table, SYNTHETIC_Z, SYNTHETIC_W)
    errors = {}
    for name in ("ols", "vanilla", "p2sls", "pci", "dpc"):
        values = make_estimator(name, seed=3).estimate(data, {"always": always_treat, "never": never_treat})
        errors[name] = values["always"] - values["never"] - truth.ate
    effect = make_estimator("p2sls").effect(data)
    assert effect.ci_low <= truth.ate <= effect.ci_high, (effect, truth)
    confounded = min(abs(errors["ols"]), abs(errors["vanilla"]))
    assert confounded > 0.5, errors
    for name in ("p2sls", "pci", "dpc"):
        assert abs(errors[name]) < 0.5 and abs(errors[name]) < confounded, errors


def test_kernel_loss_drops_pairs_of_copies() -> None:
    """
    Every row twice, with its patient given: the U-statistic sums over pairs of distinct patients only. With a
    constant instrument (kernel = 1) and fixed residuals e it is 4 ((sum e)^2 - sum e^2) / (2n (2n - 1)), against
    ((sum e)^2 - sum e^2) / (n (n - 1)) for the distinct rows; without the patients the copies' pairs add 2 sum e^2.
    """
    n = 50
    residuals = th.as_tensor(np.random.default_rng(0).standard_normal((n, 1)), dtype=th.float32)

    def initial_loss(rows: th.Tensor, patients: th.Tensor | None) -> float:
        model = MomentModel(1, 1, hidden_sizes=(4,), batch_size=len(rows), max_gradient_steps=1, seed=0)
        fitted = model.fit(
            th.zeros(len(rows), 1),
            lambda out, batch: residuals[rows][batch] + 0 * out,
            instruments=[th.ones(len(rows), 1)],
            patients=patients,
        )
        return fitted["train_loss"]

    total, squares = residuals.sum().item(), residuals.pow(2).sum().item()
    doubled = th.arange(n).repeat(2)
    assert initial_loss(th.arange(n), None) == pytest.approx((total**2 - squares) / (n * (n - 1)), rel=1e-4)
    masked = initial_loss(doubled, doubled)
    assert masked == pytest.approx(4 * (total**2 - squares) / (2 * n * (2 * n - 1)), rel=1e-4)
    assert initial_loss(doubled, None) == pytest.approx(masked + 2 * squares / (2 * n * (2 * n - 1)), rel=1e-4)


def test_cli_end_to_end(synthetic_csv: Path, tmp_path: Path) -> None:
    out, rows = tmp_path / "out", tmp_path / "rows.json"
    budget = ["--max-gradient-steps", "5", "--batch-size", "64", "--hidden-sizes", "8"]
    args = ["--data", str(synthetic_csv), "--proxies", "2", "8", "--runs", "2", "--out", str(out), "--json", str(rows)]
    main([*args, *budget, "--no-progress"])
    for name in ("README.md", "logmse.csv", "values.csv", "ate.csv", "screening.csv", "logmse_boxplot.png", "ate_boxplot.png"):
        assert (out / name).stat().st_size > 0
    report = (out / "README.md").read_text()
    assert f"python -m sb3_dpc.rhc --data {synthetic_csv} --proxies 2 8" in report.splitlines()[4]
    # p2sls is not identified with the 8-proxy set (W = ph1, hema1, ca, age: 5 columns; Z: 4)
    assert "n/a: p2sls with 8 proxies: not identified: Z has 4 columns and W 5" in report
    payload = json.loads(rows.read_text())
    value_rows = [row for row in payload if "policy" in row]
    ate_rows = [row for row in payload if "ate" in row]
    fitted = 6 * 2 - 1
    assert len(value_rows) == fitted * 2 * 3 and len(ate_rows) == fitted
    assert all(list(row) == ["estimator", "policy", "proxies", "run", "value"] for row in value_rows)
    assert all(list(row) == list(ATE_FIELDS) for row in ate_rows)
    assert {row["proxies"] for row in payload} == {2, 8} and {row["run"] for row in value_rows} == {0, 1}
    assert {row["policy"] for row in value_rows} == {"always", "never", "clinicians"}
    per_run: dict = {}
    for row in value_rows:
        per_run.setdefault((row["estimator"], row["proxies"], row["run"]), {})[row["policy"]] = row["value"]
    for row in ate_rows:
        assert row["ci_low"] < row["ci_high"] and row["se"] > 0
        # the robust bootstrap SE and the percentile interval of the runs' always - never
        ates = [v["always"] - v["never"] for (e, p, _), v in per_run.items() if (e, p) == (row["estimator"], row["proxies"])]
        assert len(ates) == 2
        assert row["se"] == pytest.approx(np.subtract(*np.percentile(ates, [75, 25])) / 1.34898)
        assert (row["ci_low"], row["ci_high"]) == pytest.approx(tuple(np.percentile(ates, [2.5, 97.5])))
        analytic = [row[key] for key in ("sandwich_se", "sandwich_low", "sandwich_high", "classical_se")]
        if row["estimator"] in ("ols", "p2sls"):
            assert row["sandwich_low"] < row["ate"] < row["sandwich_high"] and row["sandwich_se"] > 0
        else:
            assert analytic == [None] * 4
    assert len((out / "logmse.csv").read_text().splitlines()) == 1 + 4 * 2 * 2

    # the standard analysis as an explicit choice, the linear anchors, the literature's outcome, into a folder that
    # holds an earlier run's log-MSE figure (which this run, without a neural estimator, removes)
    (tmp_path / "explicit").mkdir()
    (tmp_path / "explicit" / "logmse_boxplot.png").write_bytes((out / "logmse_boxplot.png").read_bytes())
    main(
        ["--data", str(synthetic_csv), "--z", "pafi1,paco21", "--w", "ph1,hema1", "--estimators", "ols", "p2sls"]
        + ["--runs", "2", "--outcome", "last_contact_30", "--out", str(tmp_path / "explicit"), *budget, "--no-progress"]
    )
    report = (tmp_path / "explicit" / "README.md").read_text()
    assert "| 4 | pafi1, paco21 | ph1, hema1 |" in report and "the `standard` coding (68 columns" in report
    assert "| p2sls (sandwich) |" in report and not (tmp_path / "explicit" / "logmse_boxplot.png").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--z", "pafi1"], "--z and --w go together"),
        (["--z", "pafi1", "--w", "ph1", "--proxies", "2"], "either --proxies"),
        (["--proxies", "3"], "even number"),
        (["--estimators", "ipw"], "unknown estimator"),
        (["--z", "pafi1", "--w", "urin1"], "not complete baseline covariates"),
        (["--covariates", "hirano"], "invalid choice: 'hirano'"),
        (["--outcome", "dth30"], "invalid choice: 'dth30'"),
        (["--z", "pafi1", "--w", "ph1", "--selection", "screening"], "an explicit --z / --w choice takes none"),
        (["--proxies", "2", "2", "4"], "--proxies names a value twice ([2, 2, 4]); give each once"),
        (["--estimators", "dpc", "dpc"], "--estimators names a value twice"),
        (["--threads", "0"], "--threads: must be an integer >= 1, got 0"),
        (["--ensemble-size", "0"], "--ensemble-size: must be an integer >= 1, got 0"),
        (["--hidden-sizes", "64", "0"], "--hidden-sizes: must be an integer >= 1, got 0"),
        (["--batch-size", "-3"], "--batch-size: must be an integer >= 1, got -3"),
        (["--learning-rate", "-1"], "--learning-rate: must be a finite number > 0, got -1"),
        (["--runs", "1"], "--runs: must be an integer >= 2, got 1"),
        (["--seed", "-1"], "--seed: must be an integer >= 0, got -1"),
    ],
)
def test_cli_rejects_bad_arguments(
    extra: list[str], message: str, synthetic_csv: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--data", str(synthetic_csv), "--runs", "2", *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
