"""Residual vector-quantized (RVQ) action tokenizer for 10-waypoint SE(2) chunks.

The paper's "Residual Vector-Quantized Action Tokenizer": a chunk ``z`` in ``R^{10x3}`` holds
per-step relative motions ``(dx, dy, dtheta)`` in the robot frame. Three level codebooks of
256 codewords quantise it residually; any prefix of ``L`` codes decodes by summing its
codewords and integrating in SE(2).

Offers:
    integrate_se2: relative motions -> waypoints ``(x, y, theta)`` in the start frame.
    ade, heading_change, traj_distance: the paper's ``d_traj = ADE + lam |dtheta_total error|``.
    integration_jacobian: the linearised integration map that weights the codebook fit.
    RVQTokenizer: ``fit`` / ``encode`` / ``decode`` / ``save`` / ``load`` (safetensors).
    fit_flat_baseline: the single-level K=4096 VADv2-style vocabulary on the same machinery.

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
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "RVQTokenizer",
    "ade",
    "fit_flat_baseline",
    "heading_change",
    "integrate_se2",
    "integration_jacobian",
    "traj_distance",
]

FORMAT = "navrl-rvq-v1"
_CHUNK = 4096  # rows per distance block; bounds memory at [chunk, beam * K]


def integrate_se2(z: np.ndarray) -> np.ndarray:
    """Integrate per-step relative motions into waypoints in the chunk's start frame.

    Step ``k`` moves by ``(dx_k, dy_k)`` in the frame of pose ``k-1`` and then turns by
    ``dtheta_k``: ``p_k = p_{k-1} + R(theta_{k-1}) [dx_k, dy_k]``,
    ``theta_k = theta_{k-1} + dtheta_k``, starting from the identity pose.

    Args:
        z: ``[..., T, 3]`` relative motions ``(dx, dy, dtheta)`` (m, m, rad).

    Returns:
        ``[..., T, 3]`` waypoints ``(x, y, theta)`` (m, m, rad) after each step.
    """
    z = np.asarray(z, dtype=np.float64)
    if z.ndim < 2 or z.shape[-1] != 3:
        raise ValueError(f"z: expected shape [..., T, 3], got {z.shape}")
    theta = np.cumsum(z[..., 2], axis=-1)  # [..., T]
    theta_prev = theta - z[..., 2]  # heading at the start of each step
    cos, sin = np.cos(theta_prev), np.sin(theta_prev)
    gx = cos * z[..., 0] - sin * z[..., 1]  # [..., T] world-frame displacement
    gy = sin * z[..., 0] + cos * z[..., 1]
    return np.stack([np.cumsum(gx, axis=-1), np.cumsum(gy, axis=-1), theta], axis=-1)


def ade(z: np.ndarray, z_hat: np.ndarray) -> np.ndarray:
    """Average displacement error between the integrated waypoints of two chunks.

    Args:
        z: ``[..., T, 3]`` reference relative motions.
        z_hat: ``[..., T, 3]`` reconstructed relative motions (broadcasts against ``z``).

    Returns:
        ``[...]`` mean over the ``T`` waypoints of the Euclidean position error (m).
    """
    w, w_hat = integrate_se2(z), integrate_se2(z_hat)
    return np.linalg.norm(w[..., :2] - w_hat[..., :2], axis=-1).mean(axis=-1)


def heading_change(z: np.ndarray) -> np.ndarray:
    """Total heading change ``Delta theta(z) = sum_k dtheta_k`` (rad), shape ``[...]``."""
    return np.asarray(z, dtype=np.float64)[..., 2].sum(axis=-1)


def traj_distance(z: np.ndarray, z_hat: np.ndarray, lam: float = 0.3) -> np.ndarray:
    """The paper's assignment distance ``d_traj = ADE + lam |Delta theta(z) - Delta theta(z_hat)|``.

    Args:
        z: ``[..., T, 3]`` reference relative motions.
        z_hat: ``[..., T, 3]`` candidate relative motions (broadcasts against ``z``).
        lam: Heading weight (m/rad); the paper uses 0.3.

    Returns:
        ``[...]`` distances.
    """
    return ade(z, z_hat) + lam * np.abs(heading_change(z) - heading_change(z_hat))


def integration_jacobian(z_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of the integration map at a reference chunk.

    With ``S`` the 90-degree rotation, ``dp_k/d(dx_j, dy_j) = R(theta_{j-1})`` for ``j <= k``
    and ``dp_k/d dtheta_m = S (p_k - p_m)`` for ``m < k`` (turning after step ``m`` swings
    every later displacement); the total heading change has gradient 1 on every ``dtheta``.

    Args:
        z_ref: ``[T, 3]`` chunk to linearise at.

    Returns:
        ``(J_pos [T, 2, 3T], g [3T])``: position Jacobian per waypoint and the heading gradient,
        over the flattened ``z`` (row-major ``[T, 3]``).
    """
    z_ref = np.asarray(z_ref, dtype=np.float64)
    horizon = z_ref.shape[0]
    way = integrate_se2(z_ref)  # [T, 3]
    theta_prev = way[:, 2] - z_ref[:, 2]  # [T]
    jac = np.zeros((horizon, 2, horizon, 3))  # [k, xy, j, (dx, dy, dth)]
    for k in range(horizon):
        for j in range(k + 1):
            c, s = np.cos(theta_prev[j]), np.sin(theta_prev[j])
            jac[k, :, j, 0] = (c, s)
            jac[k, :, j, 1] = (-s, c)
            if j < k:  # dtheta_j rotates the displacements of steps j+1..k about p_j
                d = way[k, :2] - way[j, :2]
                jac[k, :, j, 2] = (-d[1], d[0])
    grad = np.zeros((horizon, 3))
    grad[:, 2] = 1.0
    return jac.reshape(horizon, 2, 3 * horizon), grad.reshape(-1)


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


@dataclass(frozen=True)
class RVQTokenizer:
    """A fitted residual codebook stack.

    Attributes:
        codebooks: ``[levels, K, T, 3]`` float32 codewords in relative-motion space.
        metric_ref: ``[T, 3]`` float32 chunk the Jacobian metric is linearised at (the mean
            training chunk).
        lam: Heading weight of ``d_traj`` and of the fitting metric (m/rad).
        beam: Beam width of the joint level search in ``encode``.
        source: The file it was loaded from ("" when fitted in code), for error messages.
    """

    codebooks: np.ndarray
    metric_ref: np.ndarray
    lam: float = 0.3
    beam: int = 8
    source: str = field(default="", compare=False)

    @property
    def levels(self) -> int:
        """Number of codebook levels."""
        return int(self.codebooks.shape[0])

    @property
    def codebook_size(self) -> int:
        """Codewords per level (K)."""
        return int(self.codebooks.shape[1])

    @property
    def horizon(self) -> int:
        """Waypoints per chunk (T)."""
        return int(self.codebooks.shape[2])

    @property
    def codebook_hash(self) -> str:
        """sha256 of the codebooks, recorded by checkpoints that emit these codes."""
        return hashlib.sha256(np.ascontiguousarray(self.codebooks).tobytes()).hexdigest()

    @classmethod
    def fit(
        cls,
        z: np.ndarray,
        levels: int = 3,
        codebook_size: int = 256,
        seed: int = 0,
        lam: float = 0.3,
        iters: int = 20,
        refine_rounds: int = 4,
        irls: bool = True,
        beam: int = 8,
        progress: bool = False,
    ) -> RVQTokenizer:
        """Fit the codebooks by residual k-means under the Jacobian-weighted distance.

        Args:
            z: ``[N, T, 3]`` training chunks (N at least ``codebook_size``).
            levels: Number of residual levels.
            codebook_size: Codewords per level.
            seed: Seed of the k-means seeding; the same data and seed give the same codebooks.
            lam: Heading weight (m/rad) of the metric and of ``d_traj``.
            iters: Lloyd iterations per level in the greedy pass.
            irls: Re-weight chunks so the fit minimises the mean root cost (like ADE, a mean of
                distances) instead of the mean squared cost.
            refine_rounds: Rounds of joint re-encoding and codebook refit (0: greedy only).
            beam: Beam width of the joint search (fit refinement and ``encode``).
            progress: Print one line per stage to stderr.

        Returns:
            The fitted tokenizer.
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

    def encode(self, z: np.ndarray) -> np.ndarray:
        """Assign codes: a joint beam search over the levels, ranked by the exact ``d_traj``.

        At each level, every beam entry is extended by every codeword; the ``4 * beam`` best
        extensions under the whitened Jacobian metric (one matrix product) are re-scored by the
        exact ``d_traj`` of their integrated prefix, and the ``beam`` best survive. The result
        is the full code with the smallest ``d_traj``.

        Args:
            z: ``[N, T, 3]`` chunks.

        Returns:
            ``[N, levels]`` int64 codes.
        """
        z = self._check_chunks(z)
        white = _whitening(self.metric_ref, self.lam).double()  # [D, D]
        books = torch.from_numpy(self.codebooks.reshape(self.levels, self.codebook_size, -1))
        books = books.double()  # [levels, K, D]
        books_w = books @ white
        out = []
        step = max(1, _CHUNK * 64 // (self.codebook_size * self.beam))
        for start in range(0, len(z), step):
            zb = torch.from_numpy(z[start : start + step])  # [n, T, 3]
            out.append(self._encode_block(zb, books, books_w, white))
        return torch.cat(out).numpy() if out else np.zeros((0, self.levels), dtype=np.int64)

    def _encode_block(
        self, z: torch.Tensor, books: torch.Tensor, books_w: torch.Tensor, white: torch.Tensor
    ) -> torch.Tensor:
        n, k = z.shape[0], self.codebook_size
        res = (z.reshape(n, -1) @ white)[:, None, :]  # [n, 1, D] whitened residual per beam
        recon = torch.zeros(n, 1, z.shape[1] * 3, dtype=torch.float64)  # [n, 1, D] prefix sum
        codes = torch.zeros(n, 1, 0, dtype=torch.long)  # [n, b, l]
        for lvl in range(self.levels):
            bw = books_w[lvl]  # [K, D]
            cost = (res * res).sum(-1, keepdim=True) - 2.0 * res @ bw.T + (bw * bw).sum(-1)
            b = cost.shape[1]  # cost [n, b, K]
            top = torch.topk(cost.reshape(n, b * k), min(4 * self.beam, b * k), largest=False)
            parent, code = top.indices // k, top.indices % k  # [n, m]
            cand = _take(recon, parent) + books[lvl][code]  # [n, m, D]
            exact = _traj_distance_torch(z, cand.reshape(n, -1, z.shape[1], 3), self.lam)
            keep = torch.topk(exact, min(self.beam, exact.shape[1]), largest=False).indices
            parent, code = torch.gather(parent, 1, keep), torch.gather(code, 1, keep)  # [n, b']
            codes = torch.cat([_take(codes, parent), code[..., None]], dim=-1)
            res = _take(res, parent) - bw[code]
            recon = _take(recon, parent) + books[lvl][code]
        return codes[:, 0, :]

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """Sum the codewords of a code prefix: ``codes [N, L]`` (1 <= L <= levels) -> ``[N, T, 3]``.

        Integrate the result with :func:`integrate_se2` (or call :meth:`decode_waypoints`).
        """
        codes = np.asarray(codes)
        if codes.ndim != 2 or not 1 <= codes.shape[1] <= self.levels:
            raise ValueError(
                f"codes: expected shape [N, L] with 1 <= L <= {self.levels}, got {codes.shape}"
            )
        if not np.issubdtype(codes.dtype, np.integer):
            raise ValueError(f"codes: expected integer codes, got dtype {codes.dtype}")
        if codes.size and (codes.min() < 0 or codes.max() >= self.codebook_size):
            raise ValueError(
                f"codes: expected values in [0, {self.codebook_size}), "
                f"got {codes.min()}..{codes.max()}"
            )
        out = np.zeros((codes.shape[0], self.horizon, 3), dtype=np.float64)
        for lvl in range(codes.shape[1]):
            out += self.codebooks[lvl][codes[:, lvl]]
        return out

    def decode_waypoints(self, codes: np.ndarray) -> np.ndarray:
        """Decode a code prefix to ``[N, T, 3]`` waypoints ``(x, y, theta)`` in the start frame."""
        return integrate_se2(self.decode(codes))

    def save(self, path: str | Path) -> None:
        """Write the tokenizer as safetensors (codebooks; ``lam`` and ``beam`` as metadata)."""
        from safetensors.numpy import save_file

        meta = {"format": FORMAT, "lam": repr(self.lam), "beam": str(self.beam)}
        tensors = {
            "codebooks": np.ascontiguousarray(self.codebooks, dtype=np.float32),
            "metric_ref": np.ascontiguousarray(self.metric_ref, dtype=np.float32),
        }
        save_file(tensors, str(path), metadata=meta)

    @classmethod
    def load(cls, path: str | Path) -> RVQTokenizer:
        """Read a tokenizer written by :meth:`save`; errors name the missing or bad part."""
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"RVQ tokenizer file not found: {path}")
        try:
            from safetensors import safe_open

            with safe_open(str(path), framework="np") as f:
                meta = f.metadata() or {}
            tensors = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a safetensors RVQ tokenizer ({exc})") from exc
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: expected format {FORMAT!r}, got {meta.get('format')!r}")
        for key in ("codebooks", "metric_ref"):
            if key not in tensors:
                raise ValueError(f"{path}: missing tensor {key!r}")
        books, ref = tensors["codebooks"], tensors["metric_ref"]
        if books.ndim != 4 or books.shape[-1] != 3 or books.dtype != np.float32:
            raise ValueError(
                f"{path}: codebooks: expected float32 [levels, K, T, 3], "
                f"got {books.dtype} {list(books.shape)}"
            )
        if ref.shape != books.shape[2:]:
            raise ValueError(
                f"{path}: metric_ref: expected shape {list(books.shape[2:])}, got {list(ref.shape)}"
            )
        if not (np.isfinite(books).all() and np.isfinite(ref).all()):
            raise ValueError(f"{path}: codebooks or metric_ref contain NaN or inf")
        lam, beam = float(json.loads(meta.get("lam", "0.3"))), int(meta.get("beam", "8"))
        return cls(books, ref, lam, beam, source=str(path))

    def _check_chunks(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 3 or z.shape[1:] != (self.horizon, 3):
            raise ValueError(f"z: expected shape [N, {self.horizon}, 3], got {z.shape}")
        if not np.isfinite(z).all():
            raise ValueError("z: chunks contain NaN or inf")
        return z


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
