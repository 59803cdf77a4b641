"""The vocabulary table, family masks and decision encoding."""

import numpy as np
import pytest

from rl_service.tokens.vocab import (
    DECISION_FAMILIES,
    RESERVED,
    SPECIALS,
    Decision,
    TokenError,
    Vocabulary,
)


def test_layout_sizes_and_contiguity():
    vocab = Vocabulary(grid_rows=4, grid_cols=5, codebook_size=16, levels=3, num_timestamps=8)
    # 256 bytes + 7 specials + 8 timestamps + 2 * (20 cells + 3 reserved) + 3 * 16 codes
    assert vocab.size == 256 + len(SPECIALS) + 8 + 2 * 23 + 48
    starts = [start for start, _ in vocab.offsets.values()]
    counts = [count for _, count in vocab.offsets.values()]
    assert starts == list(np.cumsum([0] + counts[:-1]))
    assert vocab.token("apos", 0) == 256 + len(SPECIALS) + 8
    assert vocab.token("opos", 0) == vocab.token("apos", 0) + 23
    assert vocab.token("act_L2", 15) == vocab.size - 1


def test_reserved_indices_follow_the_cells():
    vocab = Vocabulary(grid_rows=3, grid_cols=3)
    assert [vocab.reserved(r) for r in RESERVED] == [9, 10, 11]
    assert vocab.name(vocab.token("opos", vocab.reserved("nv"))) == "<opos_nv>"
    assert vocab.name(vocab.token("apos", 4)) == "<apos_4>"
    with pytest.raises(TokenError):
        vocab.reserved("jump")


def test_family_masks_are_disjoint_and_cover_exactly_the_family():
    vocab = Vocabulary()
    masks = vocab.decision_masks()
    assert masks.shape == (5, vocab.size)
    assert (masks.sum(axis=0) <= 1).all()  # no token allowed at two positions
    for pos, family in enumerate(DECISION_FAMILIES):
        start, count = vocab.offsets[family]
        assert masks[pos].sum() == count
        assert masks[pos, start] and masks[pos, start + count - 1]
        assert not masks[pos, start - 1]
        assert all(vocab.family_of(t)[0] == family for t in np.flatnonzero(masks[pos]))
    # Text, specials and timestamps are never emitted inside a decision.
    assert not masks[:, : vocab.offsets["apos"][0]].any()


def test_decision_round_trip_and_prefixes():
    vocab = Vocabulary()
    full = Decision(apos=12, opos=vocab.reserved("nv"), codes=(3, 255, 0))
    ids = vocab.encode_decision(full)
    assert ids.shape == (5,)
    assert vocab.decode_decision(ids) == full
    short = Decision(apos=vocab.reserved("stop"), opos=0, codes=(7,))
    assert vocab.decode_decision(vocab.encode_decision(short)) == short
    assert len(vocab.encode_decision(short)) == 3


def test_decode_rejects_tokens_out_of_place():
    vocab = Vocabulary()
    ids = vocab.encode_decision(Decision(1, 2, (3, 4, 5)))
    swapped = ids[[1, 0, 2, 3, 4]]
    with pytest.raises(TokenError, match=r"decision\[0\]: expected a apos token, got <opos_2>"):
        vocab.decode_decision(swapped)
    with pytest.raises(TokenError, match="expected 3 to 5 tokens"):
        vocab.decode_decision(ids[:2])
    with pytest.raises(TokenError):
        vocab.decode_decision([vocab.size, *ids[1:]])
    with pytest.raises(TokenError, match="act_L1: expected an index in"):
        vocab.encode_decision(Decision(1, 2, (3, 256)))


def test_text_round_trip_and_sidecar():
    vocab = Vocabulary(grid_rows=6, grid_cols=6)
    text = "Walk past the sofa, then turn left at the café."
    assert vocab.decode_text(vocab.encode_text(text)) == text
    assert Vocabulary.from_dict(vocab.to_dict()) == vocab
    bad = dict(vocab.to_dict(), size=vocab.size + 1)
    with pytest.raises(TokenError, match="size"):
        Vocabulary.from_dict(bad)


def test_from_config_matches_defaults():
    from rl_service.config import load_config

    cfg = load_config()
    vocab = Vocabulary.from_config(cfg.tokens)
    assert vocab.levels == 3 and vocab.codebook_size == 256
    assert vocab.num_cells == cfg.tokens.grid_rows * cfg.tokens.grid_cols
