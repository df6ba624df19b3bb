"""
The linear anchors of the standard proximal analysis (Tchetgen Tchetgen et al. 2024, Stat. Sci. §5; Liu et al.
2024, AJE), in closed form (numpy, float64):

- ``ols``: least squares of Y on (1, A, X, Z, W); the effect is the coefficient of A.
- ``p2sls``: proximal two-stage least squares: W on (1, A, Z, X), then Y on (1, A, Ŵ, X); the effect is the
  coefficient of A. This is instrumental-variable regression of Y on R = (1, A, W, X) with instruments
  Q = (1, A, Z, X), just-identified when dim Z = dim W and over-identified when dim Z > dim W; with
  R̂ = Q (QᵀQ)⁻¹ QᵀR, b = (R̂ᵀR̂)⁻¹ R̂ᵀy, and the residual e = y − R b uses the observed W, not Ŵ.

Standard errors: the heteroskedasticity-robust sandwich (HC0) (DᵀD)⁻¹ (Σ e_i² d_i d_iᵀ) (DᵀD)⁻¹ with D the design
(OLS) or R̂ (2SLS, which accounts for the first stage; for a just-identified model it equals the M-estimation sandwich
of the linear outcome bridge, Stefanski & Boos 2002), and the classical s² (DᵀD)⁻¹, s² = eᵀe / (n − k), that ``lm``
and ``ivreg`` print. 95 % intervals are effect ± 1.96 sandwich SE.

Columns that the columns before them span are dropped before the fit, in order (intercept, A, X, then Z or W): a
constant column (e.g. a rare dummy absent from a resample), the last level of a one-hot group (the ``"full"``
coding). A constant A, or a 2SLS design whose second stage is rank deficient, is an error. As policy-value
estimators, both plug the fitted linear model (OLS: E[Y | a, x, z, w]; p2sls: the outcome bridge h(a, w, x)) into
V = mean_i sum_a pi(a | i) m(i, a), so V(always) - V(never) is the coefficient of A.
"""

from collections.abc import Mapping
from statistics import NormalDist
from typing import NamedTuple

import numpy as np

from sb3_dpc.ope.data import ProximalData
from sb3_dpc.ope.estimators.base import PolicyValueEstimator, plug_in
from sb3_dpc.ope.policies import Policy, treatment_probabilities

#: the two-sided 95 % normal quantile
Z_95 = NormalDist().inv_cdf(0.975)


class LinearEffect(NamedTuple):
    """
    The effect of A in a linear fit, with its standard errors and 95 % interval.

    :param ate: coefficient of A (days)
    :param se: heteroskedasticity-robust sandwich (HC0) standard error
    :param se_classical: homoskedastic standard error (as ``lm`` / ``ivreg`` print it)
    :param ci_low: ate - 1.96 se
    :param ci_high: ate + 1.96 se
    :param n_rows: rows of the fit
    :param n_columns: columns of the (second-stage) design, intercept included
    """

    ate: float
    se: float
    se_classical: float
    ci_low: float
    ci_high: float
    n_rows: int
    n_columns: int


class LinearFit(NamedTuple):
    """
    Coefficients of a linear fit on the kept columns.

    :param coefficients: (k,) coefficients of (1, A, the kept further columns)
    :param keep: (d,) mask of the further columns kept (non-constant)
    :param effect: the effect of A with its standard errors
    """

    coefficients: np.ndarray
    keep: np.ndarray
    effect: LinearEffect


def _independent_columns(matrix: np.ndarray, kept: np.ndarray | None = None, tolerance: float = 1e-9) -> np.ndarray:
    """
    Mask of the columns of ``matrix`` not spanned by the ``kept`` columns and the columns of ``matrix`` before them
    (Gram-Schmidt on the Gram matrix, in order).

    :param matrix: (n, d) candidate columns
    :param kept: (n, k) columns already in the design (e.g. the intercept and A)
    :param tolerance: a column whose squared residual norm is below ``tolerance`` x its squared norm is spanned
    """
    basis = np.zeros((matrix.shape[0], 0)) if kept is None else kept
    full = np.column_stack([basis, matrix])
    gram = full.T @ full
    chosen = list(range(basis.shape[1]))
    keep = np.zeros(matrix.shape[1], dtype=bool)
    for j in range(matrix.shape[1]):
        column = basis.shape[1] + j
        norm = gram[column, column]
        if chosen:
            inner = gram[np.ix_(chosen, [column])]
            residual = norm - float((inner.T @ np.linalg.lstsq(gram[np.ix_(chosen, chosen)], inner, rcond=None)[0])[0, 0])
        else:
            residual = norm
        if norm > 0 and residual > tolerance * norm:
            keep[j] = True
            chosen.append(column)
    return keep


def _base(action: np.ndarray) -> np.ndarray:
    """(n, 2) intercept and A; A must vary."""
    a = np.asarray(action, np.float64)
    if a.std() == 0:
        raise ValueError("the treatment A is constant in the sample: no effect to estimate")
    return np.column_stack([np.ones(len(a)), a])


def _check_rank(design: np.ndarray, what: str) -> None:
    rank = np.linalg.matrix_rank(design)
    if rank < design.shape[1]:
        raise ValueError(f"the {what} design has rank {rank} < {design.shape[1]} columns (collinear covariates)")


def _sandwich(regressors: np.ndarray, residuals: np.ndarray, n_columns: int) -> tuple[np.ndarray, np.ndarray]:
    """(HC0, classical) covariance of the coefficients with score regressors_i * residual_i."""
    bread = np.linalg.inv(regressors.T @ regressors)
    scores = regressors * residuals[:, None]
    hc0 = bread @ (scores.T @ scores) @ bread
    sigma2 = float(residuals @ residuals) / max(len(residuals) - n_columns, 1)
    return hc0, sigma2 * bread


def _effect(coefficients: np.ndarray, hc0: np.ndarray, classical: np.ndarray, n_rows: int) -> LinearEffect:
    ate, se = float(coefficients[1]), float(np.sqrt(hc0[1, 1]))
    return LinearEffect(ate, se, float(np.sqrt(classical[1, 1])), ate - Z_95 * se, ate + Z_95 * se, n_rows, len(coefficients))


def least_squares(outcome: np.ndarray, action: np.ndarray, covariates: np.ndarray) -> LinearFit:
    """
    OLS of the outcome on (1, A, covariates) with HC0 and classical standard errors of A's coefficient.

    :param outcome: (n,) Y
    :param action: (n,) A
    :param covariates: (n, d) further regressors (spanned columns are dropped)
    """
    y, covariates = np.asarray(outcome, np.float64), np.asarray(covariates, np.float64)
    base = _base(action)
    keep = _independent_columns(covariates, base)
    design = np.column_stack([base, covariates[:, keep]])
    _check_rank(design, "OLS")
    coefficients = np.linalg.solve(design.T @ design, design.T @ y)
    hc0, classical = _sandwich(design, y - design @ coefficients, design.shape[1])
    return LinearFit(coefficients, keep, _effect(coefficients, hc0, classical, len(y)))


def two_stage_least_squares(
    outcome: np.ndarray, action: np.ndarray, endogenous: np.ndarray, instruments: np.ndarray, exogenous: np.ndarray
) -> LinearFit:
    """
    2SLS of the outcome on (1, A, endogenous, exogenous) with instruments (1, A, instruments, exogenous), with the
    IV sandwich (HC0) and classical standard errors of A's coefficient.

    :param outcome: (n,) Y
    :param action: (n,) A
    :param endogenous: (n, dw) W
    :param instruments: (n, dz) Z, dz >= dw
    :param exogenous: (n, dx) X
    :return: the fit; ``keep`` is the mask over the columns of (endogenous, exogenous)
    """
    y = np.asarray(outcome, np.float64)
    w, z, x = (np.asarray(block, np.float64) for block in (endogenous, instruments, exogenous))
    base = _base(action)
    keep_x = _independent_columns(x, base)
    exogenous_design = np.column_stack([base, x[:, keep_x]])
    keep_w, keep_z = _independent_columns(w, exogenous_design), _independent_columns(z, exogenous_design)
    if keep_z.sum() < keep_w.sum():
        raise ValueError(
            f"p2sls needs at least as many action-inducing proxy columns as outcome-inducing ones, got "
            f"{int(keep_z.sum())} Z and {int(keep_w.sum())} W columns"
        )
    regressors = np.column_stack([base, w[:, keep_w], x[:, keep_x]])
    instrument_matrix = np.column_stack([base, z[:, keep_z], x[:, keep_x]])
    _check_rank(instrument_matrix, "2SLS instrument")
    # first stage: the projection of every regressor on the instruments (A, 1 and X project onto themselves)
    projected = instrument_matrix @ np.linalg.lstsq(instrument_matrix, regressors, rcond=None)[0]
    _check_rank(projected, "2SLS second-stage")
    coefficients = np.linalg.solve(projected.T @ projected, projected.T @ y)
    hc0, classical = _sandwich(projected, y - regressors @ coefficients, regressors.shape[1])
    return LinearFit(coefficients, np.concatenate([keep_w, keep_x]), _effect(coefficients, hc0, classical, len(y)))


class OLSEstimator(PolicyValueEstimator):
    """OLS of Y on (1, A, X, Z, W), plugged in; :meth:`effect` gives A's coefficient with its sandwich SE."""

    name = "ols"

    def _fit(self, data: ProximalData) -> LinearFit:
        return least_squares(data.outcome, data.action, np.concatenate([data.x, data.proxy_z, data.proxy_w], axis=1))

    def effect(self, data: ProximalData) -> LinearEffect:
        """The effect of A with its sandwich and classical standard errors."""
        return self._fit(data).effect

    def estimate(self, data: ProximalData, policies: Mapping[str, Policy]) -> dict[str, float]:
        probabilities = treatment_probabilities(policies, data)
        fit = self._fit(data)
        covariates = np.concatenate([data.x, data.proxy_z, data.proxy_w], axis=1).astype(np.float64)[:, fit.keep]
        rest = fit.coefficients[0] + covariates @ fit.coefficients[2:]
        return plug_in(probabilities, [rest, rest + fit.coefficients[1]])


class P2SLSEstimator(PolicyValueEstimator):
    """
    Proximal 2SLS (W on A, Z, X; Y on A, Ŵ, X), the linear outcome bridge h(a, w, x) plugged in; :meth:`effect`
    gives A's coefficient with its IV sandwich SE. Needs dim Z >= dim W.
    """

    name = "p2sls"

    def unsupported(self, data: ProximalData) -> str | None:
        if data.proxy_z.shape[1] < data.proxy_w.shape[1]:
            return (
                f"not identified: Z has {data.proxy_z.shape[1]} columns and W {data.proxy_w.shape[1]} "
                "(p2sls needs dim Z >= dim W)"
            )
        return None

    def _fit(self, data: ProximalData) -> LinearFit:
        return two_stage_least_squares(data.outcome, data.action, data.proxy_w, data.proxy_z, data.x)

    def effect(self, data: ProximalData) -> LinearEffect:
        """The effect of A with its IV sandwich and classical standard errors."""
        return self._fit(data).effect

    def estimate(self, data: ProximalData, policies: Mapping[str, Policy]) -> dict[str, float]:
        probabilities = treatment_probabilities(policies, data)
        fit = self._fit(data)
        covariates = np.concatenate([data.proxy_w, data.x], axis=1).astype(np.float64)[:, fit.keep]
        rest = fit.coefficients[0] + covariates @ fit.coefficients[2:]
        return plug_in(probabilities, [rest, rest + fit.coefficients[1]])
