"""SE(2) integration, the trajectory distance and the RVQ tokenizer."""

import numpy as np
import pytest

from rl_service.tokens.motion import synthetic_chunks
from rl_service.tokens.rvq import (
    RVQTokenizer,
    ade,
    integrate_se2,
    integration_jacobian,
    traj_distance,
)
from rl_service.tokens.rvq_fit import fit_flat_baseline


def test_integrate_se2_hand_computed():
    z = np.zeros((3, 3))
    z[0] = (1.0, 0.0, np.pi / 2)  # move 1 m forward, then face +y
    z[1] = (1.0, 0.0, 0.0)  # forward in the new heading: (1, 0) + (0, 1)
    z[2] = (0.0, 1.0, -np.pi / 2)  # 1 m to the robot's left (world -x), then turn back
    w = integrate_se2(z)
    assert np.allclose(w[0], (1.0, 0.0, np.pi / 2))
    assert np.allclose(w[1], (1.0, 1.0, np.pi / 2))
    assert np.allclose(w[2], (0.0, 1.0, 0.0))


def test_traj_distance_hand_computed():
    z = np.tile([0.1, 0.0, 0.0], (10, 1))
    faster = np.tile([0.2, 0.0, 0.0], (10, 1))
    # Waypoint k is 0.1 k m ahead of the reference: ADE = 0.1 * mean(1..10) = 0.55 m.
    assert np.isclose(ade(z, faster), 0.55)
    assert np.isclose(traj_distance(z, faster), 0.55)
    # A turn on the last step moves no waypoint but changes the total heading by 0.5 rad:
    # d_traj = 0 + 0.3 * 0.5 = 0.15.
    turned = z.copy()
    turned[-1, 2] = 0.5
    assert np.isclose(ade(z, turned), 0.0)
    assert np.isclose(traj_distance(z, turned), 0.15)
    assert np.isclose(traj_distance(z, turned, lam=1.0), 0.5)


def test_integration_jacobian_matches_finite_differences():
    z = synthetic_chunks(4, seed=7)[1]
    jac, grad = integration_jacobian(z)
    eps = 1e-6
    for d in range(z.size):
        dz = np.zeros(z.size)
        dz[d] = eps
        plus = integrate_se2(z + dz.reshape(z.shape))
        minus = integrate_se2(z - dz.reshape(z.shape))
        numeric = (plus[:, :2] - minus[:, :2]) / (2 * eps)
        assert np.allclose(jac[:, :, d], numeric, atol=1e-6)
        assert np.isclose(grad[d], (plus[-1, 2] - minus[-1, 2]) / (2 * eps))


def test_synthetic_chunks_deterministic_and_bounded():
    a, b = synthetic_chunks(500, seed=3), synthetic_chunks(500, seed=3)
    assert a.shape == (500, 10, 3) and np.array_equal(a, b)
    assert not np.array_equal(a, synthetic_chunks(500, seed=4))
    assert np.all(np.abs(a[..., 2]) <= 1.5 * 0.2 + 1e-12)  # |w| <= w_max, dt = 0.2 s
    assert (np.abs(a).sum(axis=(1, 2)) == 0).any()  # stop chunks exist


@pytest.fixture(scope="module")
def small_fit():
    z_train = synthetic_chunks(4000, seed=0)
    z_test = synthetic_chunks(500, seed=1)
    tok = RVQTokenizer.fit(z_train, levels=3, codebook_size=16, iters=8, refine_rounds=2, beam=4)
    return tok, z_train, z_test


def test_prefixes_refine_precision(small_fit):
    tok, _, z_test = small_fit
    codes = tok.encode(z_test)
    assert codes.shape == (500, 3) and codes.dtype == np.int64
    errors = [ade(z_test, tok.decode(codes[:, :n])).mean() for n in (1, 2, 3)]
    assert errors[0] > errors[1] > errors[2]
    way = tok.decode_waypoints(codes[:, :1])
    assert way.shape == (500, 10, 3) and np.isfinite(way).all()


def test_encode_beats_greedy_assignment(small_fit):
    import dataclasses

    tok, _, z_test = small_fit
    greedy = dataclasses.replace(tok, beam=1)
    joint = traj_distance(z_test, tok.decode(tok.encode(z_test))).mean()
    assert joint <= traj_distance(z_test, greedy.decode(greedy.encode(z_test))).mean()


def test_fit_is_deterministic_and_beats_a_flat_codebook_of_equal_size(small_fit):
    tok, z_train, z_test = small_fit
    again = RVQTokenizer.fit(z_train, levels=3, codebook_size=16, iters=8, refine_rounds=2, beam=4)
    assert again.codebook_hash == tok.codebook_hash
    # 3 x 16 codes (4096 combinations) against one codebook of 48 codewords.
    flat = fit_flat_baseline(z_train, codebook_size=48, iters=8, beam=4)
    assert flat.levels == 1
    rvq_ade = ade(z_test, tok.decode(tok.encode(z_test))).mean()
    assert rvq_ade < ade(z_test, flat.decode(flat.encode(z_test))).mean()


def test_save_load_round_trip(small_fit, tmp_path):
    tok, _, z_test = small_fit
    path = tmp_path / "rvq.safetensors"
    tok.save(path)
    loaded = RVQTokenizer.load(path)
    assert loaded.codebook_hash == tok.codebook_hash
    assert loaded.lam == tok.lam and loaded.beam == tok.beam
    assert np.array_equal(loaded.encode(z_test), tok.encode(z_test))


def test_load_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        RVQTokenizer.load(tmp_path / "missing.safetensors")
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="not a safetensors RVQ tokenizer"):
        RVQTokenizer.load(garbage)
    from safetensors.numpy import save_file

    other = tmp_path / "other.safetensors"
    save_file({"codebooks": np.zeros((1, 2, 10, 3), np.float32)}, str(other))
    with pytest.raises(ValueError, match="expected format"):
        RVQTokenizer.load(other)


def test_bad_inputs_are_clear_errors(small_fit):
    tok, _, _ = small_fit
    with pytest.raises(ValueError, match=r"codes: expected shape \[N, L\]"):
        tok.decode(np.zeros((2, 4), dtype=np.int64))
    with pytest.raises(ValueError, match="expected values in"):
        tok.decode(np.full((2, 1), 16))
    with pytest.raises(ValueError, match="NaN"):
        tok.encode(np.full((1, 10, 3), np.nan))
    with pytest.raises(ValueError, match="need at least"):
        RVQTokenizer.fit(synthetic_chunks(10), codebook_size=16)
