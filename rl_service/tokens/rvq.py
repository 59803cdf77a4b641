"""Residual vector-quantized (RVQ) action codec for 10-waypoint SE(2) chunks (numpy).

The paper's "Residual Vector-Quantized Action Tokenizer": a chunk ``z`` in ``R^{10x3}`` holds
per-step relative motions ``(dx, dy, dtheta)`` in the robot frame. Three level codebooks of
256 codewords quantise it residually; any prefix of ``L`` codes decodes by summing its
codewords and integrating in SE(2). This module is the codec a simulator worker needs
(decode, integrate, ``d_traj``, load/save) and imports no torch; fitting the codebooks and
assigning codes (residual k-means, beam search, in torch) live in
:mod:`rl_service.tokens.rvq_fit`, which :meth:`RVQTokenizer.fit` and
:meth:`RVQTokenizer.encode` import when called.

Offers:
    integrate_se2: relative motions -> waypoints ``(x, y, theta)`` in the start frame.
    ade, heading_change, traj_distance: the paper's ``d_traj = ADE + lam |dtheta_total error|``.
    integration_jacobian: the linearised integration map that weights the codebook fit.
    RVQTokenizer: ``fit`` / ``encode`` (torch, :mod:`.rvq_fit`) / ``decode`` / ``save`` /
    ``load`` (safetensors).
    FORMAT: the format the tokenizer file names.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "FORMAT",
    "RVQTokenizer",
    "ade",
    "heading_change",
    "integrate_se2",
    "integration_jacobian",
    "traj_distance",
]

FORMAT = "navrl-rvq-v1"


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
        from rl_service.tokens.rvq_fit import fit_rvq

        return fit_rvq(
            cls, z, levels, codebook_size, seed, lam, iters, refine_rounds, irls, beam, progress
        )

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
        from rl_service.tokens.rvq_fit import encode_codes

        return encode_codes(self, self._check_chunks(z))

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
