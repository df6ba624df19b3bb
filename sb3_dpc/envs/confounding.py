"""
The hidden-confounder process shared by every confounded environment (DESIGN.md §2, seed appendix H).

Per step: U ~ N(0, I_du); proxies Z (action-inducing) and W (outcome-inducing) from U; a hidden reflex
0.5 Z + 0.5 U added to the agent's action with strength kappa; a displacement c * shift(U) of the next state;
and a reward term rho * sum_i U_i.
"""

from typing import NamedTuple

import numpy as np

from sb3_dpc.utils import check_flag, is_int, is_number

CONFOUNDING_STRUCTURES: tuple[str, ...] = ("paper", "complex", "exclusion_violation", "completeness_violation", "none")
_HERMITE_NODES, _HERMITE_WEIGHTS = np.polynomial.hermite_e.hermegauss(80)  # E[f(U)], U ~ N(0, 1)


def _gaussian_expectation(values: np.ndarray) -> float:
    return float((_HERMITE_WEIGHTS * values).sum() / np.sqrt(2 * np.pi))


class ConfounderDraw(NamedTuple):
    """One step's draw of the hidden confounder and the quantities it drives (never shown to a learner)."""

    confounder: np.ndarray  # U_t, (du,)
    proxy_z: np.ndarray  # Z_t, (du,)
    proxy_w: np.ndarray  # W_t before any action-dependent term, (du,)
    reflex: np.ndarray  # 0.5 Z_t + 0.5 U_t mapped to the action space, (da,)


def _psi(u: np.ndarray) -> np.ndarray:
    """Seed eq. 25: psi(U) = (U - 0.5)^4 / 40 + exp(-2.5 (U - 0.5)^2) + (U - 0.5) / 6."""
    v = u - 0.5
    return v**4 / 40.0 + np.exp(-2.5 * v**2) + v / 6.0


def _psi_w(u: np.ndarray) -> np.ndarray:
    """Seed eq. 27: psi_W(U) = U^4 / 55 + exp(-3 U^2) + U / 5.5."""
    return u**4 / 55.0 + np.exp(-3.0 * u**2) + u / 5.5


class ConfoundingProcess:
    """
    The data-generating process of the hidden confounder (DESIGN.md §2, steps 1-3, 5, 6).

    :param structure: one of ``CONFOUNDING_STRUCTURES``
    :param action_dim: dimension of the action space
    :param confounder_dim: dimension du of U (default: ``action_dim``)
    :param action_confounding: kappa, strength of the hidden reflex on the executed action (0 = do(A = a))
    :param state_confounding: c, scale of the displacement of the next state
    :param reward_confounding: rho, scale of the confounder's additive effect on the reward
    :param structure_seed: seeds the per-instance constants (the complex structure's frequencies Omega and
        phases phi, and the du -> da reflex matrix when du != da). Envs built with the same kwargs share them,
        so a training env and its kappa = 0 deployment env are the same environment.
    :param proxy_noise: std of the N(0, sigma^2) terms of Z and W (>= 0). ``None`` keeps the seed's values: 0.05
        for every structure but ``complex`` (0.08 on Z, 0.07 on W). Larger values weaken the proxies; the
        standard-normal draws behind the noise are the same for every value, so only the noise's scale changes.
    :param independent_reflex: drive the reflex by an independent copy of (U, Z) instead of the step's own: the
        executed action keeps its confounded distribution (the same reflex term, the same clipping) but carries no
        information on the U that displaces the state and shifts the reward, so on such data
        E[S' | S, A] = E[S' | S, do(A)] with the confounded data's coverage of states and actions. The emitted
        proxies stay those of the step's U. An unconfounded control for model comparisons (the model-error
        benchmark's oracle data); kappa = 0 removes the confounding too, but also the reflex's spread of actions,
        so its data covers fewer of the states the confounded data visits.
    """

    def __init__(
        self,
        structure: str = "paper",
        action_dim: int = 1,
        confounder_dim: int | None = None,
        action_confounding: float = 1.0,
        state_confounding: float = 1.0,
        reward_confounding: float = 0.0,
        structure_seed: int = 0,
        proxy_noise: float | None = None,
        independent_reflex: bool = False,
    ):
        if structure not in CONFOUNDING_STRUCTURES:
            raise ValueError(f"confounding must be one of {CONFOUNDING_STRUCTURES}, got {structure!r}")
        confounder_dim = action_dim if confounder_dim is None else confounder_dim
        if not is_int(confounder_dim) or confounder_dim < 1:
            raise ValueError(f"confounder_dim must be an integer >= 1, got {confounder_dim!r}")
        if not is_int(structure_seed) or structure_seed < 0:
            raise ValueError(f"structure_seed must be an integer >= 0, got {structure_seed!r}")
        for name, value in (
            ("action_confounding", action_confounding),
            ("state_confounding", state_confounding),
            ("reward_confounding", reward_confounding),
        ):
            if not is_number(value) or not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if proxy_noise is not None and (not is_number(proxy_noise) or not np.isfinite(proxy_noise) or proxy_noise < 0):
            raise ValueError(f"proxy_noise must be a finite number >= 0 or None (the seed's values), got {proxy_noise!r}")
        check_flag("independent_reflex", independent_reflex)
        self.structure = structure
        self.independent_reflex = bool(independent_reflex)
        self.action_dim = int(action_dim)
        self.confounder_dim = int(confounder_dim)
        self.action_confounding = float(action_confounding)
        self.state_confounding = float(state_confounding)
        self.reward_confounding = float(reward_confounding)
        self.structure_seed = int(structure_seed)
        self.proxy_noise = None if proxy_noise is None else float(proxy_noise)
        # Seed H.2-H.4: N(0, 0.05^2) on Z and W, except complex (eq. 26-28): N(0, 0.08^2) on Z, N(0, 0.07^2) on W.
        default_z, default_w = (0.08, 0.07) if structure == "complex" else (0.05, 0.05)
        self.proxy_z_noise = default_z if proxy_noise is None else self.proxy_noise
        self.proxy_w_noise = default_w if proxy_noise is None else self.proxy_noise

        constants = np.random.default_rng(self.structure_seed)
        # Seed H.4.1: Omega ~ U[0.8, 1.6], phi ~ U[0, pi/2], drawn once per instance (one per U coordinate).
        self.omega = constants.uniform(0.8, 1.6, size=self.confounder_dim)
        self.phi = constants.uniform(0.0, np.pi / 2, size=self.confounder_dim)
        # DESIGN.md §2 step 3: a fixed (da, du) matrix with unit-norm rows maps the reflex to the action space.
        if self.confounder_dim == self.action_dim:
            self.reflex_matrix = np.eye(self.action_dim)
        else:
            matrix = constants.standard_normal((self.action_dim, self.confounder_dim))
            self.reflex_matrix = matrix / np.linalg.norm(matrix, axis=1, keepdims=True)
        self._term_mean = self.shift_term_moments()[0]

    @property
    def proxy_dim(self) -> int:
        """Dimension of Z and of W (both equal du)."""
        return self.confounder_dim

    def draw(self, rng: np.random.Generator) -> ConfounderDraw:
        """
        Draw U_t and the proxies and reflex it drives (DESIGN.md §2 steps 1-3).

        With ``structure="none"`` the proxies are built the ``paper`` way from an independent draw, so they carry
        no information on anything, and the reflex is zero.

        :param rng: the env's seeded generator
        """
        du = self.confounder_dim
        u = rng.standard_normal(du)
        if self.structure == "complex":
            psi = _psi(u)
            # Seed eq. 26
            z = (
                1.4 * np.sin(self.omega * psi + self.phi)
                + 0.9 * np.cos((self.omega + 0.3) * u)
                + 0.25 * psi**2
                + 0.1 * u**3
                + self.proxy_z_noise * rng.standard_normal(du)
            )
            # Seed eq. 27-28
            psi_w = _psi_w(u)
            w = 0.55 * psi_w + 0.2 * psi_w**2 + 0.85 * np.sin(1.1 * u) + 0.6 * np.cos(0.9 * psi_w)
            w = w + self.proxy_w_noise * rng.standard_normal(du)
        else:
            # Seed H.2: Z = tanh(U) + N(0, 0.05^2), W = tanh(U) + 0.2 U^2 + N(0, 0.05^2) (0.05: proxy_noise)
            z = np.tanh(u) + self.proxy_z_noise * rng.standard_normal(du)
            w_noise = self.proxy_w_noise * rng.standard_normal(du)
            if self.structure == "completeness_violation":
                # Seed H.4.3: W = 0.1 + N(0, 0.05^2) carries no information on U.
                w = 0.1 + w_noise
            else:
                w = np.tanh(u) + 0.2 * u**2 + w_noise
        if self.structure == "none":
            return ConfounderDraw(np.zeros(du), z, w, np.zeros(self.action_dim))
        reflex = self.reflex_matrix @ (0.5 * z + 0.5 * u)
        return ConfounderDraw(u, z, w, reflex)

    def confound(
        self, action: np.ndarray, rng: np.random.Generator, low: np.ndarray, high: np.ndarray
    ) -> tuple[ConfounderDraw, np.ndarray]:
        """
        One step's confounder and executed action for the agent's ``action`` (DESIGN.md §2 steps 1-3); with
        ``independent_reflex`` the reflex comes from a second, independent draw.

        :raises ValueError: if ``action`` does not have the action space's shape
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        draw = self.draw(rng)
        reflex_draw = self.draw(rng) if self.independent_reflex else draw
        return draw, self.applied_action(action, reflex_draw, low, high)

    def step_info(self, draw: ConfounderDraw, applied_action: np.ndarray, sim_state: np.ndarray) -> dict[str, np.ndarray]:
        """The info keys every confounded env emits: the proxies, the executed action and the simulator state."""
        return {
            "proxy_w": self.emitted_proxy_w(draw, applied_action).astype(np.float32),
            "proxy_z": draw.proxy_z.astype(np.float32),
            "applied_action": applied_action.astype(np.float32),
            "sim_state": sim_state,
        }

    def applied_action(self, action: np.ndarray, draw: ConfounderDraw, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """DESIGN.md §2 step 3: A_t = clip(a_t + kappa (0.5 Z_t + 0.5 U_t), low, high)."""
        return np.clip(action + self.action_confounding * draw.reflex, low, high)

    def emitted_proxy_w(self, draw: ConfounderDraw, applied_action: np.ndarray) -> np.ndarray:
        """W as emitted; seed H.4.2 adds 0.1 A_t (mapped back to du dims by the reflex matrix's transpose)."""
        if self.structure == "exclusion_violation":
            return draw.proxy_w + 0.1 * (self.reflex_matrix.T @ applied_action)
        return draw.proxy_w

    def shift_terms(self, draw: ConfounderDraw) -> np.ndarray:
        """
        The per-coordinate terms of shift(U) (DESIGN.md §2 step 5), (du,): paper U_i (seed H.2), complex psi(U_i)
        (seed eq. 29), exclusion violation U_i + 0.5 Z_i (seed H.4.2); zeros for ``none``.
        """
        if self.structure == "none":
            return np.zeros(self.confounder_dim)
        if self.structure == "complex":
            return _psi(draw.confounder)
        if self.structure == "exclusion_violation":
            return draw.confounder + 0.5 * draw.proxy_z
        return draw.confounder

    def state_shift(self, draw: ConfounderDraw) -> float:
        """The scalar displacement c * shift(U) = c * sum_i shift_terms(U)_i (the ``velocity`` / ``all`` channels)."""
        return float(self.state_confounding * self.shift_terms(draw).sum())

    def action_aligned_shift(self, draw: ConfounderDraw) -> np.ndarray:
        """
        The centred per-action displacement c * M (t(U) - E[t(U)]), (da,): t = :meth:`shift_terms`, M the reflex
        matrix (the identity when du = da), so the confounder pushes actuated joint j as its reflex pushes action j
        (the ``actuated_velocity`` channel).
        """
        terms = self.shift_terms(draw) - self._term_mean
        return self.state_confounding * (self.reflex_matrix @ terms)

    def shift_term_moments(self) -> tuple[float, float]:
        """Mean and variance of one term of :meth:`shift_terms` (Gauss-Hermite quadrature over U_i ~ N(0, 1))."""
        if self.structure == "none":
            return 0.0, 0.0
        u = _HERMITE_NODES
        if self.structure == "complex":
            term, extra_var = _psi(u), 0.0
        elif self.structure == "exclusion_violation":
            # U + 0.5 Z, Z = tanh(U) + N(0, sigma_Z^2)
            term, extra_var = u + 0.5 * np.tanh(u), 0.25 * self.proxy_z_noise**2
        else:
            term, extra_var = u, 0.0
        mean = _gaussian_expectation(term)
        return mean, _gaussian_expectation(term**2) - mean**2 + extra_var

    def shift_moments(self) -> tuple[float, float]:
        """Mean and variance of the scalar displacement c * shift(U)."""
        mean, var = self.shift_term_moments()
        du, c = self.confounder_dim, self.state_confounding
        return c * du * mean, c**2 * du * var

    def reward_shift(self, draw: ConfounderDraw) -> float:
        """Seed H.4.4: R_t += rho * sum_i U_i."""
        return float(self.reward_confounding * draw.confounder.sum())
