"""The signal and the noise of the policy gradient, measured from the groups of an update.

:class:`GradientNoise` accumulates, per update, the gradient of each group as the update
weights it; :func:`noise_scale` turns the per-iteration rows into how many groups per update
it takes for the signal to outweigh the sampling noise, with jackknife errors over
iterations.

The in-iteration signal (products of two groups' gradients of one update) is unbiased for
``|E g|^2`` only if the groups of an update are independent. :class:`CrossIteration` and
:func:`cross_noise_scale` estimate it from products of the update gradients of DIFFERENT
iterations instead (a U-statistic over pairs of iterations, jackknife SE), which holds
whatever the dependence within an update, as long as the iterations are independent (at
lr 0 with fresh seeds); their difference to the in-iteration estimate, with its SE, measures
that dependence.

Offers:
    GradientNoise, noise_scale, flat_grad, CrossIteration, cross_noise_scale.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["CrossIteration", "GradientNoise", "cross_noise_scale", "flat_grad", "noise_scale"]


def flat_grad(params: list[torch.Tensor]) -> torch.Tensor:
    """The parameters' gradients as one float32 vector (a missing gradient counts as 0)."""
    flat = [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params]
    return torch.cat(flat).detach().float()


class GradientNoise:
    """Signal and noise of the policy gradient from the gradients of an update's groups.

    The update's gradient is the sum of its groups' parts ``c_i`` (each group's episodes'
    share of the batch's token mean). ``g_i = n c_i`` is then one group's estimate of the
    update's gradient, weighted exactly as the update weights it: their mean is the
    update's gradient. Each ``g_i`` is the expected gradient ``G`` plus noise of covariance
    ``Sigma`` (the seeds are independent draws, so ``Sigma`` holds both the sampling noise of
    the rollouts and the spread between seeds). Over ``n`` groups, with ``S = sum g_i`` and
    ``Q = sum |g_i|^2``,

        |G|^2    ~ (|S|^2 - Q) / (n (n - 1))      (the mean of g_i . g_j over pairs i != j)
        tr Sigma ~ (Q - |S|^2 / n) / (n - 1)      (the sample variance of the g_i)

    are unbiased. ``tr(Sigma) / |G|^2`` is the gradient noise scale (McCandlish et al. 2018,
    "An Empirical Model of Large-Batch Training"): the number of groups per update at which
    the update's noise is as large as its signal. ``grad_snr = n |G|^2 / tr(Sigma)`` is the
    signal-to-noise ratio of an update of ``n`` groups: well below 1, the step is mostly noise.
    One update's estimate is noisy (``grad_signal`` may be negative); average ``grad_signal``
    and ``grad_noise`` over iterations before taking their ratio (:func:`noise_scale`, with
    jackknife standard errors). Seeds drawn without replacement from a finite pool make two
    groups' expected gradients slightly anti-correlated: ``grad_signal`` then estimates
    ``|G|^2 - tr(Sigma_seeds) / (N - 1)`` for a pool of N entries, ``Sigma_seeds`` the
    spread of the per-seed expected gradients. Only the running sum and one scalar are kept,
    whatever ``n``: with the trainer's snapshot of the accumulated gradient, the cost is two
    float32 copies of the gradient.
    """

    def __init__(self) -> None:
        self.n, self.q, self.s = 0, 0.0, None

    def add(self, g: torch.Tensor) -> None:
        """One group's estimate of the update's gradient (flat)."""
        self.n += 1
        self.q += float(g @ g)
        self.s = g.clone() if self.s is None else self.s + g

    def merge(self, n: int, q: float, s: torch.Tensor) -> None:
        """Take the totals over several ranks' groups: ``n`` and ``Q`` summed, ``S`` given."""
        self.n, self.q, self.s = n, q, s

    def mean(self) -> torch.Tensor | None:
        """``S / n``: the update's gradient (the mean of the groups' estimates); None if none."""
        return None if self.s is None else self.s / self.n

    def result(self) -> dict[str, float]:
        """``grad_signal`` (|G|^2), ``grad_noise`` (tr Sigma), ``grad_snr``; {} below 2 groups."""
        if self.n < 2:
            return {}
        n, s2 = self.n, float(self.s @ self.s)
        signal = (s2 - self.q) / (n * (n - 1))
        noise = (self.q - s2 / n) / (n - 1)
        out = {"grad_signal": signal, "grad_noise": noise, "grad_groups": float(n)}
        if noise > 0:  # identical groups have none: no finite ratio to report
            out["grad_snr"] = n * signal / noise
        return out


def _jackknife(values: np.ndarray, stat) -> tuple[float, float]:
    """``(stat(values), jackknife standard error)`` over the rows of ``values``."""
    full = stat(values)
    n = len(values)
    if n < 2:
        return full, float("nan")
    loo = np.array([stat(np.delete(values, i, axis=0)) for i in range(n)])
    return full, float(np.sqrt((n - 1) / n * np.sum((loo - loo.mean()) ** 2)))


def noise_scale(rows: list[dict]) -> dict[str, float | int | None]:
    """The gradient noise scale of a run: mean ``grad_noise`` over mean ``grad_signal``.

    ``rows`` are per-iteration metrics (``metrics.jsonl``); rows without the two keys are
    skipped. Standard errors are jackknife estimates over iterations (leave one out), which
    treats the iterations as independent draws (they are, at lr 0 with fresh seeds; a
    training run's policy drifts slowly).

    Returns:
        ``iterations`` (rows used), ``signal_mean`` / ``signal_se``, ``noise_mean`` /
        ``noise_se`` (None without rows), ``groups`` (the noise scale in groups) and
        ``groups_se``, None when the mean signal is not positive, and ``groups_low``: a
        lower bound of the noise scale, ``noise_mean / (signal_mean + 2 signal_se)``, that
        stays defined when the signal is not distinguishable from 0 (a batch of fewer groups
        than this has an update whose noise exceeds its signal, at ~2 sigma). A standard
        error of fewer than 2 iterations is None.
    """
    pairs = np.array(
        [(r["grad_signal"], r["grad_noise"]) for r in rows if "grad_signal" in r], float
    ).reshape(-1, 2)
    out: dict[str, float | int | None] = {"iterations": len(pairs)}
    if not len(pairs):
        keys = ("signal_mean", "signal_se", "noise_mean", "noise_se", "groups", "groups_se")
        return {**out, **dict.fromkeys(keys), "groups_low": None}
    signal, signal_se = _jackknife(pairs[:, 0], np.mean)
    noise, noise_se = _jackknife(pairs[:, 1], np.mean)
    out.update(signal_mean=signal, signal_se=signal_se, noise_mean=noise, noise_se=noise_se)
    if signal > 0:
        groups, groups_se = _jackknife(pairs, lambda p: p[:, 1].mean() / p[:, 0].mean())
        out.update(groups=groups, groups_se=groups_se)
    else:
        out.update(groups=None, groups_se=None)
    upper = signal + 2 * (signal_se if np.isfinite(signal_se) else 0.0)
    out["groups_low"] = noise / upper if upper > 0 else None
    return {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in out.items()}


class CrossIteration:
    """The Gram matrix of the update gradients of several iterations, built as they come.

    Each :meth:`add` takes one iteration's update gradient ``m_t`` (the mean of its groups'
    estimates, :meth:`GradientNoise.mean`) and its products with every earlier one. The
    vectors are kept (float32, on the CPU): ``T`` iterations of ``P`` parameters hold
    ``4 T P`` bytes, so this is for a probe's tens of iterations, not for a training run.
    """

    def __init__(self) -> None:
        self._vectors: list[torch.Tensor] = []
        self._rows: list[list[float]] = []

    def add(self, m: torch.Tensor) -> None:
        """One iteration's update gradient (flat)."""
        m = m.detach().float().cpu().reshape(-1)
        if self._vectors and m.numel() != self._vectors[0].numel():
            raise ValueError(
                f"cross-iteration gradient: expected {self._vectors[0].numel()} values, "
                f"got {m.numel()}"
            )
        row = [float(v @ m) for v in self._vectors]
        for r, x in zip(self._rows, row, strict=True):
            r.append(x)
        self._rows.append([*row, float(m @ m)])
        self._vectors.append(m.clone())

    def gram(self) -> np.ndarray:
        """``[T, T]``: ``m_s . m_t`` of every pair of iterations added."""
        return np.array(self._rows, float).reshape(len(self._rows), len(self._rows))


def _offdiag_means(gram: np.ndarray) -> tuple[float, np.ndarray]:
    """The mean of ``gram[s, t]`` over ``s != t``, and the same with each iteration left out."""
    t = len(gram)
    total = float(gram.sum() - np.trace(gram))  # sum over ordered pairs s != t
    own = gram.sum(1) - np.diag(gram)  # [T]: each iteration's products with the others
    full = total / (t * (t - 1)) if t >= 2 else float("nan")
    loo = (total - 2 * own) / ((t - 1) * (t - 2)) if t >= 3 else np.full(t, np.nan)
    return full, loo


def _jk_se(loo: np.ndarray) -> float:
    """The jackknife standard error from leave-one-out values (nan below 3 iterations)."""
    n = len(loo)
    if n < 3 or not np.all(np.isfinite(loo)):
        return float("nan")
    return float(np.sqrt((n - 1) / n * np.sum((loo - loo.mean()) ** 2)))


def cross_noise_scale(
    gram: np.ndarray, noise: np.ndarray, in_signal: np.ndarray | None = None
) -> dict[str, float | int | None]:
    """``|E g|^2`` from products of different iterations' update gradients, and the noise scale.

    With ``m_t`` iteration t's update gradient (``E m_t = E g`` for every t) and the
    iterations independent, ``m_s . m_t`` for ``s != t`` is unbiased for ``|E g|^2``,
    whatever the dependence between the groups of one update. Over ``T`` iterations

        signal = sum_{s != t} m_s . m_t / (T (T - 1))

    (a U-statistic of degree 2). Its standard error is the jackknife over iterations: leaving
    iteration k out gives ``(sum_{s != t} - 2 sum_{t != k} m_k . m_t) / ((T - 1)(T - 2))``.
    The noise scale in groups is ``mean(noise) / signal`` (``noise``: each iteration's
    in-iteration ``grad_noise``, the sample variance of its groups' estimates), its SE the
    jackknife of that ratio with the same iteration left out of both.

    Args:
        gram: ``[T, T]`` products ``m_s . m_t`` (:meth:`CrossIteration.gram`).
        noise: ``[T]`` per-iteration ``grad_noise`` (tr Sigma per group).
        in_signal: ``[T]`` per-iteration in-iteration ``grad_signal``: adds ``in_minus_cross``
            (the mean in-iteration signal minus the cross one) with its jackknife SE; it is
            0 in expectation when the groups of an update are independent.

    Returns:
        ``iterations``, ``signal_mean`` / ``signal_se``, ``noise_mean`` / ``noise_se``,
        ``groups`` / ``groups_se`` (None unless the signal is positive), ``groups_low``
        (``noise_mean / (signal_mean + 2 signal_se)``, None unless positive), and with
        ``in_signal`` ``in_minus_cross`` / ``in_minus_cross_se``. An undefined value
        (fewer than 2 iterations for the signal, 3 for an SE) is None.

    Raises:
        ValueError: ``gram`` is not square and symmetric, or ``noise`` / ``in_signal`` are
            not one value per iteration.
    """
    gram = np.asarray(gram, float)
    t = len(gram)
    if gram.shape != (t, t) or not np.allclose(gram, gram.T):
        raise ValueError(
            f"cross_noise_scale: expected a symmetric [T, T] Gram matrix, got {gram.shape}"
        )
    noise = np.asarray(noise, float).reshape(-1)
    if len(noise) != t or (in_signal is not None and len(np.asarray(in_signal).reshape(-1)) != t):
        raise ValueError(
            f"cross_noise_scale: expected {t} per-iteration values of noise / in_signal"
        )
    signal, loo = _offdiag_means(gram)
    signal_se = _jk_se(loo)
    noise_mean = float(noise.mean()) if t else float("nan")
    noise_loo = (noise.sum() - noise) / (t - 1) if t >= 2 else np.full(t, np.nan)
    out: dict[str, float | int | None] = {
        "iterations": t,
        "signal_mean": signal,
        "signal_se": signal_se,
        "noise_mean": noise_mean,
        "noise_se": _jk_se(noise_loo),
        "groups": None,
        "groups_se": None,
    }
    if signal > 0:
        out["groups"] = noise_mean / signal
        with np.errstate(divide="ignore", invalid="ignore"):
            out["groups_se"] = _jk_se(noise_loo / loo) if np.all(loo > 0) else None
    upper = signal + 2 * (signal_se if np.isfinite(signal_se) else 0.0)
    out["groups_low"] = noise_mean / upper if upper > 0 else None
    if in_signal is not None:
        x = np.asarray(in_signal, float).reshape(-1)
        x_loo = (x.sum() - x) / (t - 1) if t >= 2 else np.full(t, np.nan)
        out["in_minus_cross"] = float(x.mean()) - signal if t else None
        out["in_minus_cross_se"] = _jk_se(x_loo - loo)
    return {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in out.items()}
