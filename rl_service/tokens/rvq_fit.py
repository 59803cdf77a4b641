"""Fitting the RVQ action codebooks and assigning codes (residual k-means, in torch).

The torch half of :mod:`rl_service.tokens.rvq`: :meth:`RVQTokenizer.fit` and
:meth:`RVQTokenizer.encode` call :func:`fit_rvq` and :func:`encode_codes` here, so that a
process that only decodes (a simulator worker) never imports torch.

How the fit works. ``d_J(r, e) = (r - e)^T W (r - e)`` with
``W = (1/T) sum_k J_k^T J_k + lam^2 g g^T``, where ``J_k`` is the Jacobian of waypoint ``k``'s
position with respect to ``z`` and ``g`` that of the total heading change, both linearised at
the mean training chunk: the squared analogue of ``d_traj`` in integrated waypoint space.
Whitening with ``W = L L^T`` turns ``d_J`` into a Euclidean distance, so each level is plain
k-means (k-means++ seeding) on whitened residuals. After the greedy level-by-level pass, a few
rounds of joint refinement re-encode the training set with a beam search over all levels
and refit every codebook to the residual the other levels leave. ``encode`` runs the same
beam search and picks, among the beam's full codes, the one with the smallest ``d_traj``
(the paper's assignment metric, evaluated exactly on the integrated trajectories).

Offers:
    fit_rvq: the codebook fit behind :meth:`RVQTokenizer.fit`.
    encode_codes: the code assignment behind :meth:`RVQTokenizer.encode`.
    fit_flat_baseline: the single-level K=4096 VADv2-style vocabulary on the same machinery.
"""

from __future__ import annotations

import numpy as np
import torch

from rl_service.tokens.rvq import RVQTokenizer, integration_jacobian

__all__ = ["encode_codes", "fit_flat_baseline", "fit_rvq"]

_CHUNK = 4096  # rows per distance block; bounds memory at [chunk, beam * K]


def _whitening(z_ref: np.ndarray, lam: float) -> torch.Tensor:
    """Factor ``L`` (``L L^T = W``) of the Jacobian-weighted metric linearised at ``z_ref``."""
    jac, grad = integration_jacobian(z_ref)
    horizon = jac.shape[0]
    w = np.einsum("kad,kae->de", jac, jac) / horizon + lam**2 * np.outer(grad, grad)
    w += np.eye(w.shape[0]) * 1e-6 * np.trace(w) / w.shape[0]  # null space of the linear map
    return torch.from_numpy(np.linalg.cholesky(w).astype(np.float32))


def _kmeans_pp(y: torch.Tensor, k: int, gen: torch.Generator) -> torch.Tensor:
    """k-means++ seeding (``[K, D]``) on a subsample of at most ``max(8 k, 20000)`` rows."""
    sub = y[torch.randperm(y.shape[0], generator=gen)[: max(8 * k, 20_000)]]
    first = torch.randint(sub.shape[0], (1,), generator=gen)
    centers = [sub[first]]
    nearest = ((sub - centers[0]) ** 2).sum(-1)
    for _ in range(1, k):
        probs = nearest / nearest.sum() if nearest.sum() > 0 else torch.ones_like(nearest)
        idx = torch.multinomial(probs, 1, generator=gen)
        centers.append(sub[idx])
        nearest = torch.minimum(nearest, ((sub - sub[idx]) ** 2).sum(-1))
    return torch.cat(centers)


def _search(x: torch.Tensor, books: torch.Tensor, beam: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint beam search over all levels (squared Euclidean distance on whitened rows).

    Args:
        x: ``[N, D]`` whitened chunks (or residual targets).
        books: ``[levels, K, D]`` whitened codebooks.
        beam: Partial codes kept after each level.

    Returns:
        ``(codes [N, b, levels], cost [N, b])``, best first, ``b = min(beam, K**levels)``.
    """
    levels, k, _ = books.shape
    all_codes, all_cost = [], []
    book_sq = (books * books).sum(-1)  # [levels, K]
    step = max(1, _CHUNK * 256 // (k * max(beam, 1)))  # rows per block
    for start in range(0, x.shape[0], step):
        res = x[start : start + step, None, :]  # [n, 1, D] residual per beam entry
        codes = torch.zeros(res.shape[0], 1, 0, dtype=torch.long)  # [n, b, l]
        for lvl in range(levels):
            # ||r - e||^2 for every beam entry and codeword
            cost = (res * res).sum(-1, keepdim=True) - 2.0 * res @ books[lvl].T + book_sq[lvl]
            n, b, _ = cost.shape  # [n, b, K]
            top = torch.topk(cost.reshape(n, b * k), min(beam, b * k), largest=False)
            parent, code = top.indices // k, top.indices % k  # [n, b']
            codes = torch.cat(
                [torch.gather(codes, 1, parent[..., None].expand(-1, -1, lvl)), code[..., None]],
                dim=-1,
            )
            res = torch.gather(res, 1, parent[..., None].expand(-1, -1, res.shape[-1]))
            res = res - books[lvl][code]  # [n, b', D]
        all_codes.append(codes)
        all_cost.append(top.values.clamp_min(0.0))
    return torch.cat(all_codes), torch.cat(all_cost)


def _means(
    target: torch.Tensor, labels: torch.Tensor, old: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """Weighted mean of ``target [N, D]`` per label; an empty cluster keeps its old centre."""
    k = old.shape[0]
    sums = torch.zeros_like(old).index_add_(0, labels, target * weight[:, None])
    mass = torch.zeros(k).index_add_(0, labels, weight)[:, None]
    return torch.where(mass > 0, sums / mass.clamp_min(1e-12), old)


def _irls_weight(cost: torch.Tensor) -> torch.Tensor:
    """Weights that turn squared-error means into (approximate) mean-norm minimisers.

    ADE averages distances, not squared distances; re-weighting each chunk by
    ``1 / sqrt(cost)`` (iteratively re-weighted least squares, Weiszfeld) makes the centre
    update minimise the sum of root costs, so outliers do not pull codewords away from the bulk.
    """
    return 1.0 / (cost.sqrt() + 1e-3 * cost.sqrt().mean() + 1e-12)


def _lloyd(
    x: torch.Tensor, init: torch.Tensor, iters: int, irls: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lloyd iterations on whitened rows; empty clusters reseeded at the worst rows.

    Returns:
        ``(centres [K, D], labels [N], squared cost [N])``.
    """
    centres = init.clone()
    k = centres.shape[0]
    codes, cost = _search(x, centres[None], 1)
    for _ in range(iters):
        labels, c = codes[:, 0, 0], cost[:, 0]
        weight = _irls_weight(c) if irls else torch.ones_like(c)
        centres = _means(x, labels, centres, weight)
        empty = torch.nonzero(torch.bincount(labels, minlength=k) == 0).flatten()
        if len(empty):
            centres[empty] = x[torch.topk(c, len(empty)).indices]
        codes, cost = _search(x, centres[None], 1)
    return centres, codes[:, 0, 0], cost[:, 0]


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of ``x [n, b, D]`` picked per sample by ``idx [n, m]``: ``[n, m, D]``."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))


def _traj_distance_torch(z: torch.Tensor, z_hat: torch.Tensor, lam: float) -> torch.Tensor:
    """:func:`traj_distance` for ``z [n, T, 3]`` against candidates ``z_hat [n, m, T, 3]``."""

    def integrate(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        theta = torch.cumsum(q[..., 2], -1)
        prev = theta - q[..., 2]
        cos, sin = torch.cos(prev), torch.sin(prev)
        gx = torch.cumsum(cos * q[..., 0] - sin * q[..., 1], -1)
        gy = torch.cumsum(sin * q[..., 0] + cos * q[..., 1], -1)
        return torch.stack([gx, gy], -1), theta[..., -1]

    pos, heading = integrate(z[:, None])  # [n, 1, T, 2], [n, 1]
    pos_hat, heading_hat = integrate(z_hat)  # [n, m, T, 2], [n, m]
    return (pos - pos_hat).norm(dim=-1).mean(-1) + lam * (heading - heading_hat).abs()


def fit_rvq(
    cls: type[RVQTokenizer],
    z: np.ndarray,
    levels: int,
    codebook_size: int,
    seed: int,
    lam: float,
    iters: int,
    refine_rounds: int,
    irls: bool,
    beam: int,
    progress: bool,
) -> RVQTokenizer:
    """Fit the codebooks by residual k-means under the Jacobian-weighted distance.

    The arguments are those of :meth:`RVQTokenizer.fit`, which documents them.
    """
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 3 or z.shape[-1] != 3:
        raise ValueError(f"z: expected shape [N, T, 3], got {z.shape}")
    if z.shape[0] < codebook_size:
        raise ValueError(
            f"z: need at least codebook_size={codebook_size} chunks to fit, got {z.shape[0]}"
        )
    if not np.isfinite(z).all():
        raise ValueError("z: training chunks contain NaN or inf")
    n, horizon, _ = z.shape
    gen = torch.Generator().manual_seed(seed)
    ref = z.mean(axis=0)  # [T, 3] the metric is linearised at the mean chunk
    white = _whitening(ref, lam)  # [D, D]
    y = torch.from_numpy(z.reshape(n, -1).astype(np.float32)) @ white  # [N, D]
    books = torch.zeros(levels, codebook_size, y.shape[1])  # whitened codebooks
    residual = y.clone()
    for lvl in range(levels):
        init = _kmeans_pp(residual, codebook_size, gen)
        books[lvl], labels, cost = _lloyd(residual, init, iters, irls)
        residual -= books[lvl][labels]
        _log(progress, f"rvq level {lvl}: mean root cost {cost.sqrt().mean():.4e}")
    for rnd in range(refine_rounds if levels > 1 else 0):
        codes, cost = _search(y, books, beam)
        codes, cost = codes[:, 0, :], cost[:, 0]  # [N, levels], [N]
        weight = _irls_weight(cost) if irls else torch.ones_like(cost)
        for lvl in range(levels):
            others = sum(books[m][codes[:, m]] for m in range(levels) if m != lvl)
            books[lvl] = _means(y - others, codes[:, lvl], books[lvl], weight)
        _log(progress, f"rvq refine {rnd}: mean root cost {cost.sqrt().mean():.4e}")
    unwhite = torch.linalg.inv(white.double())
    codebooks = (books.double() @ unwhite).numpy().reshape(levels, codebook_size, horizon, 3)
    return cls(codebooks.astype(np.float32), ref.astype(np.float32), float(lam), int(beam))


def encode_codes(tok: RVQTokenizer, z: np.ndarray) -> np.ndarray:
    """Assign ``[N, levels]`` int64 codes to checked chunks ``z [N, T, 3]`` (float64).

    See :meth:`RVQTokenizer.encode`.
    """
    white = _whitening(tok.metric_ref, tok.lam).double()  # [D, D]
    books = torch.from_numpy(tok.codebooks.reshape(tok.levels, tok.codebook_size, -1))
    books = books.double()  # [levels, K, D]
    books_w = books @ white
    out = []
    step = max(1, _CHUNK * 64 // (tok.codebook_size * tok.beam))
    for start in range(0, len(z), step):
        zb = torch.from_numpy(z[start : start + step])  # [n, T, 3]
        out.append(_encode_block(tok, zb, books, books_w, white))
    return torch.cat(out).numpy() if out else np.zeros((0, tok.levels), dtype=np.int64)


def _encode_block(
    tok: RVQTokenizer,
    z: torch.Tensor,
    books: torch.Tensor,
    books_w: torch.Tensor,
    white: torch.Tensor,
) -> torch.Tensor:
    n, k = z.shape[0], tok.codebook_size
    res = (z.reshape(n, -1) @ white)[:, None, :]  # [n, 1, D] whitened residual per beam
    recon = torch.zeros(n, 1, z.shape[1] * 3, dtype=torch.float64)  # [n, 1, D] prefix sum
    codes = torch.zeros(n, 1, 0, dtype=torch.long)  # [n, b, l]
    for lvl in range(tok.levels):
        bw = books_w[lvl]  # [K, D]
        cost = (res * res).sum(-1, keepdim=True) - 2.0 * res @ bw.T + (bw * bw).sum(-1)
        b = cost.shape[1]  # cost [n, b, K]
        top = torch.topk(cost.reshape(n, b * k), min(4 * tok.beam, b * k), largest=False)
        parent, code = top.indices // k, top.indices % k  # [n, m]
        cand = _take(recon, parent) + books[lvl][code]  # [n, m, D]
        exact = _traj_distance_torch(z, cand.reshape(n, -1, z.shape[1], 3), tok.lam)
        keep = torch.topk(exact, min(tok.beam, exact.shape[1]), largest=False).indices
        parent, code = torch.gather(parent, 1, keep), torch.gather(code, 1, keep)  # [n, b']
        codes = torch.cat([_take(codes, parent), code[..., None]], dim=-1)
        res = _take(res, parent) - bw[code]
        recon = _take(recon, parent) + books[lvl][code]
    return codes[:, 0, :]


def fit_flat_baseline(
    z: np.ndarray, codebook_size: int = 4096, seed: int = 0, lam: float = 0.3, **kwargs: object
) -> RVQTokenizer:
    """The single-level VADv2-style planning vocabulary, fitted by the same machinery.

    One codebook of ``codebook_size`` trajectories (k-means under the same Jacobian-weighted
    metric, assignment by the same exact ``d_traj`` among the nearest candidates).
    """
    return RVQTokenizer.fit(z, levels=1, codebook_size=codebook_size, seed=seed, lam=lam, **kwargs)


def _log(enabled: bool, line: str) -> None:
    if enabled:
        import sys

        print(line, file=sys.stderr, flush=True)
