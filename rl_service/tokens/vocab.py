"""The extended vocabulary and the 5-token decision of the paper's token interface.

One table, in this order (ids are contiguous per family)::

    text        256   UTF-8 bytes of the instruction
    special       7   <pad> <bos> <eos> <instr> <img> <frame> <act>
    timestamp     n   <t_0> .. <t_{n-1}>, one before each kept history frame
    apos    HW + 3   <apos_0> .. <apos_{HW-1}>, then <apos_turn> <apos_stop> <apos_nv>
    opos    HW + 3   likewise for the object channel
    act_L0..L{l-1}   K each: <act_L0_0> .. <act_L0_{K-1}>, ...

Per decision the policy emits exactly ``<apos_i> <opos_j> <act_L0_k0> <act_L1_k1> <act_L2_k2>``;
position ``p`` of that block may only take tokens of family ``DECISION_FAMILIES[p]``, which is
what constrained decoding enforces with :meth:`Vocabulary.family_mask`. An RVQ prefix of
``L < levels`` codes gives a decision of ``2 + L`` tokens.

Offers:
    Vocabulary: offsets, names, family masks, encode/decode of decisions and text.
    Decision: the decoded decision (pointing indices and RVQ codes).
    RESERVED: names of the reserved pointing indices (turn in place, stop, not visible).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

__all__ = ["DECISION_FAMILIES", "RESERVED", "SPECIALS", "Decision", "TokenError", "Vocabulary"]

SPECIALS = ("<pad>", "<bos>", "<eos>", "<instr>", "<img>", "<frame>", "<act>")
RESERVED = ("turn", "stop", "nv")  # turn in place (no valid cell), stop, target not visible
DECISION_FAMILIES = ("apos", "opos", "act_L0", "act_L1", "act_L2")
NUM_TEXT = 256


class TokenError(ValueError):
    """A token id, family or decision that does not fit the vocabulary."""


@dataclass(frozen=True)
class Decision:
    """One decoded decision.

    Attributes:
        apos: Affordance index: a grid cell in ``[0, H_g W_g)`` or a reserved index
            ``H_g W_g + RESERVED.index(name)``.
        opos: Object index, same layout.
        codes: RVQ codes, one per emitted level (1 to ``levels``), each in ``[0, K)``.
    """

    apos: int
    opos: int
    codes: tuple[int, ...]


@dataclass(frozen=True)
class Vocabulary:
    """The token table for a pointing grid, an RVQ codebook stack and a timestamp range.

    Attributes:
        grid_rows: ``H_g``.
        grid_cols: ``W_g``.
        codebook_size: ``K`` codes per RVQ level.
        levels: RVQ levels.
        num_timestamps: Timestamp tokens (history frames addressable per context).
    """

    grid_rows: int = 8
    grid_cols: int = 8
    codebook_size: int = 256
    levels: int = 3
    num_timestamps: int = 64

    def __post_init__(self) -> None:
        for name in ("grid_rows", "grid_cols", "codebook_size", "levels", "num_timestamps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise TokenError(f"Vocabulary.{name}: expected an int >= 1, got {value!r}")
        if self.levels > 3:
            raise TokenError(f"Vocabulary.levels: expected at most 3 levels, got {self.levels}")

    @classmethod
    def from_config(cls, tokens: Any) -> Vocabulary:
        """Build from a ``TokensConfig`` (or anything with the same attributes)."""
        return cls(
            tokens.grid_rows,
            tokens.grid_cols,
            tokens.codebook_size,
            tokens.levels,
            tokens.num_timestamps,
        )

    # --- layout -------------------------------------------------------------------------

    @property
    def num_cells(self) -> int:
        """Grid cells ``H_g W_g``."""
        return self.grid_rows * self.grid_cols

    @property
    def pointing_size(self) -> int:
        """Tokens per pointing family: the cells and the reserved indices."""
        return self.num_cells + len(RESERVED)

    @cached_property
    def offsets(self) -> dict[str, tuple[int, int]]:
        """``family -> (first id, count)`` for every family, in table order."""
        sizes = [
            ("text", NUM_TEXT),
            ("special", len(SPECIALS)),
            ("timestamp", self.num_timestamps),
            ("apos", self.pointing_size),
            ("opos", self.pointing_size),
        ]
        sizes += [(f"act_L{lvl}", self.codebook_size) for lvl in range(self.levels)]
        out, start = {}, 0
        for name, count in sizes:
            out[name] = (start, count)
            start += count
        return out

    @property
    def size(self) -> int:
        """Vocabulary size (the LM head's output width)."""
        start, count = self.offsets[f"act_L{self.levels - 1}"]
        return start + count

    def token(self, family: str, index: int) -> int:
        """Token id of ``index`` within ``family`` (e.g. ``token("apos", 12)``)."""
        if family not in self.offsets:
            raise TokenError(f"family: expected one of {list(self.offsets)}, got {family!r}")
        start, count = self.offsets[family]
        if not 0 <= int(index) < count:
            raise TokenError(f"{family}: expected an index in [0, {count}), got {index!r}")
        return start + int(index)

    def special(self, name: str) -> int:
        """Token id of a special token such as ``"<bos>"``."""
        if name not in SPECIALS:
            raise TokenError(f"special: expected one of {list(SPECIALS)}, got {name!r}")
        return self.token("special", SPECIALS.index(name))

    def reserved(self, name: str) -> int:
        """Pointing index (not token id) of a reserved case: ``"turn"``, ``"stop"`` or ``"nv"``."""
        if name not in RESERVED:
            raise TokenError(f"reserved: expected one of {list(RESERVED)}, got {name!r}")
        return self.num_cells + RESERVED.index(name)

    def family_of(self, token_id: int) -> tuple[str, int]:
        """``(family, index within family)`` of a token id."""
        for name, (start, count) in self.offsets.items():
            if start <= token_id < start + count:
                return name, int(token_id - start)
        raise TokenError(f"token id: expected a value in [0, {self.size}), got {token_id!r}")

    def name(self, token_id: int) -> str:
        """Readable name of a token: ``<apos_12>``, ``<opos_nv>``, ``<act_L1_7>``, ``'a'``."""
        family, index = self.family_of(token_id)
        if family == "text":
            return repr(bytes([index]))[1:]
        if family == "special":
            return SPECIALS[index]
        if family == "timestamp":
            return f"<t_{index}>"
        if family in ("apos", "opos"):
            label = RESERVED[index - self.num_cells] if index >= self.num_cells else str(index)
            return f"<{family}_{label}>"
        return f"<{family}_{index}>"

    # --- constrained decoding -------------------------------------------------------------

    def family_mask(self, position: int) -> np.ndarray:
        """Boolean ``[V]`` mask of the tokens allowed at ``position`` (0..4) of a decision."""
        return self.decision_masks()[position]

    def decision_masks(self) -> np.ndarray:
        """Boolean ``[2 + levels, V]``: row ``p`` allows exactly family ``DECISION_FAMILIES[p]``."""
        return self._masks.copy()

    @cached_property
    def _masks(self) -> np.ndarray:
        masks = np.zeros((2 + self.levels, self.size), dtype=bool)
        for pos, family in enumerate(DECISION_FAMILIES[: 2 + self.levels]):
            start, count = self.offsets[family]
            masks[pos, start : start + count] = True
        return masks

    # --- decisions and text ---------------------------------------------------------------

    def encode_decision(self, decision: Decision) -> np.ndarray:
        """Token ids ``[2 + L]`` (int64) of a decision with ``L`` RVQ codes."""
        if not 1 <= len(decision.codes) <= self.levels:
            raise TokenError(
                f"codes: expected 1 to {self.levels} RVQ codes, got {len(decision.codes)}"
            )
        ids = [self.token("apos", decision.apos), self.token("opos", decision.opos)]
        ids += [self.token(f"act_L{lvl}", code) for lvl, code in enumerate(decision.codes)]
        return np.asarray(ids, dtype=np.int64)

    def decode_decision(self, ids: np.ndarray | list[int]) -> Decision:
        """The decision of ``2 + L`` token ids; each must belong to its position's family."""
        ids = [int(t) for t in np.asarray(ids).ravel()]
        if not 3 <= len(ids) <= 2 + self.levels:
            raise TokenError(f"decision: expected 3 to {2 + self.levels} tokens, got {len(ids)}")
        parts = []
        for pos, token_id in enumerate(ids):
            family, index = self.family_of(token_id)
            if family != DECISION_FAMILIES[pos]:
                raise TokenError(
                    f"decision[{pos}]: expected a {DECISION_FAMILIES[pos]} token, "
                    f"got {self.name(token_id)} ({family})"
                )
            parts.append(index)
        return Decision(parts[0], parts[1], tuple(parts[2:]))

    def encode_text(self, text: str) -> np.ndarray:
        """Byte-level token ids (int64) of an instruction."""
        return np.frombuffer(text.encode("utf-8"), dtype=np.uint8).astype(np.int64)

    def decode_text(self, ids: np.ndarray | list[int]) -> str:
        """Text of byte tokens (non-text tokens are an error)."""
        ids = np.asarray(ids, dtype=np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= NUM_TEXT):
            raise TokenError("text: expected byte tokens in [0, 256)")
        return bytes(ids.astype(np.uint8).tolist()).decode("utf-8", errors="replace")

    def to_dict(self) -> dict[str, int]:
        """The layout parameters, for a checkpoint's JSON sidecar."""
        return {
            "grid_rows": self.grid_rows,
            "grid_cols": self.grid_cols,
            "codebook_size": self.codebook_size,
            "levels": self.levels,
            "num_timestamps": self.num_timestamps,
            "size": self.size,
        }

    @classmethod
    def from_dict(cls, data: dict[str, int]) -> Vocabulary:
        """Inverse of :meth:`to_dict`; a ``size`` that does not match the layout is an error."""
        vocab = cls(
            data["grid_rows"],
            data["grid_cols"],
            data["codebook_size"],
            data["levels"],
            data["num_timestamps"],
        )
        if "size" in data and data["size"] != vocab.size:
            raise TokenError(f"size: layout gives {vocab.size} tokens, sidecar says {data['size']}")
        return vocab
