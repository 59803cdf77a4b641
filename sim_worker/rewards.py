"""Task-specific terminal rewards, exactly the paper's equations (Task-Specific Terminal Rewards).

Pure functions of what an episode produced; the constants come from the config sections
(:class:`~rl_service.config.VLNRewardConfig`, :class:`~rl_service.config.OBJRewardConfig`,
:class:`~rl_service.config.EVTRewardConfig`), whose defaults are the paper's values. Distances
are in metres, bearings in radians.

    R_VLN = (1 + nDTW) 1[success] + exp(-max(d_T, d_clip)^2 / sigma_d^2) - 0.25 1[timeout]
    R_OBJ = (1 + 0.25 PL) 1[success] + 0.25 exp(-max(d_T, d_clip)^2 / sigma_d^2),
            PL = d_0 / max(d_0, l)
    R_EVT = 1[success] - 0.5 1[collision] + (1 / T_norm) sum_t (0.7 q_t + 0.3 m_t),
            q_t = v_t c(alpha_t) b(delta_t),  T_norm = T (natural end) or max(T, T_0) (early end)

Offers:
    RewardTerms: a reward's total and its named terms, flattened for a Gymnasium ``info``.
    reward_vln, reward_obj, reward_evt: the three terminal rewards.
    evt_bearing_factor, evt_range_factor, evt_quality: c(alpha), b(delta) and q_t, for
        scalars or numpy arrays.
    motion_match: m_t, our choice of plan-vs-oracle score (the paper leaves its form open).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rl_service.config import EVTRewardConfig, OBJRewardConfig, VLNRewardConfig
from sim_worker.metrics import path_efficiency

__all__ = [
    "RewardTerms",
    "evt_bearing_factor",
    "evt_quality",
    "evt_range_factor",
    "motion_match",
    "reward_evt",
    "reward_obj",
    "reward_vln",
]

# Module-level defaults (the paper's constants); frozen, so safe to share as default arguments.
_VLN = VLNRewardConfig()
_OBJ = OBJRewardConfig()
_EVT = EVTRewardConfig()


@dataclass(frozen=True)
class RewardTerms:
    """A terminal reward and its named terms.

    ``terms`` holds the signed additive contributions (penalties are stored as values <= 0)
    followed by diagnostics that do not enter the sum; ``additive`` names the former, in the
    order they were summed, so ``total == sum(terms[k] for k in additive)`` holds exactly.

    Attributes:
        total: The reward.
        terms: Term name -> value: the additive terms, then the diagnostics.
        additive: Names of the terms whose sum is ``total``.
    """

    total: float
    terms: dict[str, float]
    additive: tuple[str, ...]

    @classmethod
    def from_parts(
        cls, additive: dict[str, float], diagnostics: dict[str, float] | None = None
    ) -> RewardTerms:
        """Build the terms with ``total`` the left-to-right sum of ``additive``'s values."""
        total = 0.0
        for value in additive.values():
            total += value
        overlap = set(additive) & set(diagnostics or {})
        if overlap:
            raise ValueError(
                f"diagnostics: expected names apart from the additive terms, got {overlap}"
            )
        terms = {k: float(v) for k, v in {**additive, **(diagnostics or {})}.items()}
        return cls(total=float(total), terms=terms, additive=tuple(additive))

    def as_info(self) -> dict[str, float]:
        """Flat dict for a Gymnasium ``info``: ``reward_total`` and ``reward_<term>`` per term."""
        return {"reward_total": self.total, **{f"reward_{k}": v for k, v in self.terms.items()}}


def _flag(name: str, value: object) -> bool:
    """Return ``value`` as a bool, or raise unless it is a bool (or 0 / 1)."""
    if isinstance(value, (bool, np.bool_)) or (
        isinstance(value, (int, np.integer)) and value in (0, 1)
    ):
        return bool(value)
    raise ValueError(f"{name}: expected a bool, got {value!r}")


def _distance(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise unless it is finite and >= 0."""
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}: expected a finite distance >= 0 (metres), got {value!r}")
    return value


def _unit(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise unless it lies in [0, 1]."""
    value = float(value)
    if not 0.0 <= value <= 1.0:  # also False for NaN
        raise ValueError(f"{name}: expected a value in [0, 1], got {value!r}")
    return value


def _array(name: str, value: float | np.ndarray, *, nonneg: bool = False) -> np.ndarray:
    """Return ``value`` as a float array, or raise at the first non-finite (or negative) entry."""
    arr = np.asarray(value, dtype=np.float64)
    bad = ~np.isfinite(arr) | (arr < 0) if nonneg else ~np.isfinite(arr)
    if np.any(bad):
        k = np.unravel_index(int(np.argmax(bad)), arr.shape)
        where = f"{name}[{', '.join(map(str, k))}]" if arr.ndim else name
        expected = "a finite value >= 0" if nonneg else "a finite value"
        raise ValueError(f"{where}: expected {expected}, got {float(arr[k])!r}")
    return arr


def _unit_series(name: str, value: Sequence[float] | np.ndarray) -> np.ndarray:
    """Return a 1-D per-step series as a float array, or raise at the first entry outside [0, 1]."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D per-step sequence, got shape {arr.shape}")
    bad = ~((arr >= 0.0) & (arr <= 1.0))  # NaN fails both comparisons
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(f"{name}[{k}]: expected a value in [0, 1], got {float(arr[k])!r}")
    return arr


def _out(arr: np.ndarray) -> float | np.ndarray:
    """A Python float for a 0-d result, else the array."""
    return float(arr) if arr.ndim == 0 else arr


def _proximity(d_final: float, d_clip: float, sigma_d: float) -> float:
    """The clipped Gaussian kernel ``exp(-max(d_T, d_clip)^2 / sigma_d^2)`` (no factor 2)."""
    return math.exp(-(max(d_final, d_clip) ** 2) / sigma_d**2)


def reward_vln(
    success: bool, ndtw: float, d_final: float, timeout: bool, cfg: VLNRewardConfig = _VLN
) -> RewardTerms:
    """Instruction-following reward, paper eq. reward-vln.

    ``R = (1 + nDTW) 1[success] + exp(-max(d_T, d_clip)^2 / sigma_d^2) - 0.25 1[timeout]``.

    Args:
        success: Stopped within ``cfg.success_radius`` of the goal.
        ndtw: nDTW of the executed against the reference path, in [0, 1].
        d_final: Geodesic distance ``d_T`` from the final pose to the goal, metres.
        timeout: The episode used up the ``cfg.t0`` decision steps without a stop.
        cfg: Constants; the default is the paper's.

    Returns:
        Additive terms ``success_term`` ((1 + nDTW) or 0), ``proximity`` and
        ``timeout_penalty`` (-0.25 or 0); diagnostic ``ndtw``.

    Raises:
        ValueError: For an nDTW outside [0, 1], a negative or non-finite distance, or a flag
            that is not a bool.
    """
    success, timeout = _flag("success", success), _flag("timeout", timeout)
    ndtw = _unit("ndtw", ndtw)
    d_final = _distance("d_final", d_final)
    return RewardTerms.from_parts(
        {
            "success_term": (1.0 + ndtw) if success else 0.0,
            "proximity": _proximity(d_final, cfg.d_clip, cfg.sigma_d),
            "timeout_penalty": -cfg.timeout_penalty if timeout else 0.0,
        },
        {"ndtw": ndtw},
    )


def reward_obj(
    success: bool,
    d_initial: float,
    path_length: float,
    d_final: float,
    cfg: OBJRewardConfig = _OBJ,
) -> RewardTerms:
    """Object-goal reward, paper eq. reward-obj.

    ``R = (1 + 0.25 PL) 1[success] + 0.25 exp(-max(d_T, d_clip)^2 / sigma_d^2)`` with
    ``PL = d_0 / max(d_0, l)``. An episode that starts at the goal (``d_0 = 0``) gets
    ``PL = 1`` whatever its path length, which also settles ``0 / 0`` (see
    :func:`sim_worker.metrics.path_efficiency`, the same factor SPL uses).

    Args:
        success: Stopped within ``cfg.success_radius`` of the object.
        d_initial: Geodesic distance ``d_0`` from the start to the goal, metres.
        path_length: Length ``l`` of the executed path, metres.
        d_final: Geodesic distance ``d_T`` from the final pose to the goal, metres.
        cfg: Constants; the default is the paper's.

    Returns:
        Additive terms ``success_term`` ((1 + 0.25 PL) or 0) and ``proximity`` (the weighted
        kernel); diagnostic ``path_efficiency`` (PL, reported on failure too).

    Raises:
        ValueError: For a negative or non-finite distance, or a flag that is not a bool.
    """
    success = _flag("success", success)
    d_initial = _distance("d_initial", d_initial)
    path_length = _distance("path_length", path_length)
    d_final = _distance("d_final", d_final)
    pl = path_efficiency(d_initial, path_length)
    return RewardTerms.from_parts(
        {
            "success_term": (1.0 + cfg.efficiency_bonus * pl) if success else 0.0,
            "proximity": cfg.proximity_weight * _proximity(d_final, cfg.d_clip, cfg.sigma_d),
        },
        {"path_efficiency": pl},
    )


def evt_bearing_factor(
    alpha: float | np.ndarray, cfg: EVTRewardConfig = _EVT
) -> float | np.ndarray:
    """Flat-topped bearing factor ``c(alpha)``, paper eq. evt-bearing.

    ``c = 1`` for ``|alpha| <= alpha_0``, else ``exp(-(|alpha| - alpha_0)^2 / (2 sigma_alpha^2))``.

    Args:
        alpha: Bearing(s) of the target from the camera axis, rad (any sign).
        cfg: Constants ``alpha0``, ``sigma_alpha``; the default is the paper's.

    Returns:
        A float for scalar input, else an array of the input's shape; exactly 1.0 in the
        dead zone.

    Raises:
        ValueError: For a bearing that is not finite.
    """
    a = _array("alpha", alpha)
    excess = np.maximum(np.abs(a) - cfg.alpha0, 0.0)  # 0 inside the dead zone -> exp(0) = 1
    return _out(np.exp(-(excess**2) / (2.0 * cfg.sigma_alpha**2)))


def evt_range_factor(delta: float | np.ndarray, cfg: EVTRewardConfig = _EVT) -> float | np.ndarray:
    """Two-sided range band ``b(delta)``, paper eq. evt-band.

    ``exp(-(low - delta)^2 / (2 sigma_near^2))`` below the band, 1 inside
    ``[low, high]``, ``exp(-(delta - high)^2 / (2 sigma_far^2))`` above it.

    Args:
        delta: Range(s) to the target, metres.
        cfg: Constants ``band_low``, ``band_high``, ``sigma_near``, ``sigma_far``.

    Returns:
        A float for scalar input, else an array of the input's shape; exactly 1.0 in the band.

    Raises:
        ValueError: For a range that is negative or not finite.
    """
    d = _array("delta", delta, nonneg=True)
    near = np.maximum(cfg.band_low - d, 0.0)  # > 0 only below the band
    far = np.maximum(d - cfg.band_high, 0.0)  # > 0 only above it; never both (low < high)
    exponent = near**2 / (2.0 * cfg.sigma_near**2) + far**2 / (2.0 * cfg.sigma_far**2)
    return _out(np.exp(-exponent))


def evt_quality(
    visible: bool | np.ndarray,
    bearing: float | np.ndarray,
    distance: float | np.ndarray,
    cfg: EVTRewardConfig = _EVT,
) -> float | np.ndarray:
    """Per-step view quality ``q_t = v_t c(alpha_t) b(delta_t)`` in [0, 1].

    Args:
        visible: Target visibility ``v_t`` (bool or 0 / 1), scalar or array.
        bearing: Bearing ``alpha_t``, rad.
        distance: Range ``delta_t``, metres.
        cfg: Constants; the default is the paper's.

    Returns:
        A float when all inputs are scalars, else an array of their broadcast shape.

    Raises:
        ValueError: For a visibility other than 0 / 1, or a bad bearing or range.
    """
    v = np.asarray(visible)
    if v.dtype != np.bool_ and not np.all((v == 0) | (v == 1)):
        raise ValueError(f"visible: expected bools (or 0 / 1), got {v.tolist()!r}")
    c = np.asarray(evt_bearing_factor(bearing, cfg))
    b = np.asarray(evt_range_factor(distance, cfg))
    return _out(v.astype(np.float64) * c * b)


def reward_evt(
    success: bool,
    collision: bool,
    q: Sequence[float] | np.ndarray,
    m: Sequence[float] | np.ndarray,
    natural_end: bool,
    cfg: EVTRewardConfig = _EVT,
) -> RewardTerms:
    """Embodied visual tracking reward, paper eqs. reward-evt and evt-norm.

    ``R = 1[success] - 0.5 1[collision] + (1 / T_norm) sum_t (0.7 q_t + 0.3 m_t)`` with
    ``T = len(q)`` and ``T_norm = T`` on a natural end (target finished, budget reached),
    ``max(T, T_0)`` on an early end (target lost, collision): an early end counts the
    unexecuted steps up to ``T_0`` as zero. ``T = 0`` gives a zero sum (no division).

    Args:
        success: Follower 1-3 m behind and facing the target at the end.
        collision: The episode had a collision.
        q: Per-step view quality ``q_t`` in [0, 1], length T.
        m: Per-step plan match ``m_t`` in [0, 1], length T.
        natural_end: True for a natural end, False for an early end.
        cfg: Constants; the default is the paper's.

    Returns:
        Additive terms ``success_term``, ``collision_penalty`` (-0.5 or 0) and
        ``persistence`` (the normalised sum); diagnostics ``t_norm``, ``mean_quality`` and
        ``mean_motion`` (means over the T executed steps, 0.0 when T = 0).

    Raises:
        ValueError: For q and m of different lengths, a value outside [0, 1], or a flag that
            is not a bool.
    """
    success, collision = _flag("success", success), _flag("collision", collision)
    natural_end = _flag("natural_end", natural_end)
    q_arr, m_arr = _unit_series("q", q), _unit_series("m", m)  # [T], [T]
    if len(q_arr) != len(m_arr):
        raise ValueError(
            f"q and m: expected one value per step in each, got len(q)={len(q_arr)} "
            f"and len(m)={len(m_arr)}"
        )
    steps = len(q_arr)
    t_norm = steps if natural_end else max(steps, cfg.t0)
    step_sum = float(np.sum(cfg.w_quality * q_arr + cfg.w_motion * m_arr))  # [T] -> scalar
    persistence = step_sum / t_norm if t_norm > 0 else 0.0
    return RewardTerms.from_parts(
        {
            "success_term": 1.0 if success else 0.0,
            "collision_penalty": -cfg.collision_penalty if collision else 0.0,
            "persistence": persistence,
        },
        {
            "t_norm": float(t_norm),
            "mean_quality": float(np.mean(q_arr)) if steps else 0.0,
            "mean_motion": float(np.mean(m_arr)) if steps else 0.0,
        },
    )


def motion_match(
    plan_waypoints: np.ndarray, oracle_waypoints: np.ndarray, scale: float = 0.5
) -> float:
    """Plan-vs-oracle match ``m_t = exp(-ADE(plan, oracle) / scale)`` in (0, 1].

    The paper asks only for an ``m_t`` in [0, 1] measuring how closely the plan emitted at a
    step matches a privileged oracle plan from the same state; this form is our choice. ADE
    is the mean Euclidean distance between corresponding waypoints over their (x, y)
    coordinates (any further columns, e.g. heading, are ignored), so ``m_t = 1`` for an
    identical plan and ``exp(-1)`` for plans ``scale`` metres apart on average.

    Args:
        plan_waypoints: The policy's waypoints, [K, 2+] in the robot frame, metres.
        oracle_waypoints: The oracle's waypoints, [K, 2+], same frame.
        scale: ADE in metres at which ``m_t`` falls to ``exp(-1)``; > 0.

    Returns:
        ``m_t`` as a float.

    Raises:
        ValueError: For shapes that are not [K, 2+] with the same K >= 1, a non-finite
            coordinate, or a scale that is not a finite value > 0.
    """
    plan = _array("plan_waypoints", plan_waypoints)  # [K, 2+]
    oracle = _array("oracle_waypoints", oracle_waypoints)  # [K, 2+]
    for name, arr in (("plan_waypoints", plan), ("oracle_waypoints", oracle)):
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 2:
            raise ValueError(f"{name}: expected shape [K, 2+] with K >= 1, got {arr.shape}")
    if plan.shape[0] != oracle.shape[0]:
        raise ValueError(
            "plan_waypoints and oracle_waypoints: expected the same number of waypoints, "
            f"got {plan.shape[0]} and {oracle.shape[0]}"
        )
    scale = float(scale)
    if not math.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale: expected a finite value > 0 (metres), got {scale!r}")
    ade = float(np.mean(np.linalg.norm(plan[:, :2] - oracle[:, :2], axis=1)))  # [K] -> scalar
    return math.exp(-ade / scale)
