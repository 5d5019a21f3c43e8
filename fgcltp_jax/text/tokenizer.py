"""MiniLM's WordPiece tokenizer extended with the numeric tokens of ``text.numeric_tokens`` (paper IV-B).

Every token of ``numeric_tokens.all_tokens()`` is an added token of the Hugging Face ``tokenizers``
tokenizer and always stays one token, whatever surrounds it (``"area<area_0.21>."`` gives
``area``, ``<area_0.21>``, ``.``). They are added as *normalized* tokens, i.e. matched after MiniLM's
lower-casing normaliser, so ``<DEPTH_2.1>`` in upper-case text is the same token as ``<depth_2.1>``.
Their ids are ``base_vocab_size + numeric_tokens.token_index(t)``: exactly the rows of the ``numeric``
table of ``models.numeric_embedding.NumericExtendedEmbed``.

A ``<kind_value>`` string that is not one of ours (``<depth_9.9>``, ``<depth_2.10>``, a typo) would fall
apart into word pieces silently, so ``encode_batch`` refuses it with a ValueError naming it and its
kind's range; ``clamp_numeric=True`` maps a value of one of our kinds to the nearest valid token
instead (``numeric_tokens.nearest``). :func:`check_numeric_tokens` applies the same rule to a text.
``tokenize`` and ``word_ids`` show the raw tokenization, unchecked.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from fgcltp_jax.text import numeric_tokens

# Anything shaped like ``<kind_value>``: a lower/upper-case word (may contain underscores), an
# underscore, and a value without spaces or angle brackets.
_NUMERIC_LIKE = re.compile(r"<([A-Za-z][A-Za-z_]*)_([^<>\s]+)>")


def check_numeric_tokens(text: str) -> list[str]:
    """The numeric tokens of ``text`` (in order); ValueError naming every unknown ``<kind_value>``.

    Matching is case-insensitive, like the tokenizer (which lower-cases before matching).
    """
    return _numeric_tokens(text, clamp=False)[1]


def _numeric_tokens(text: str, clamp: bool) -> tuple[str, list[str]]:
    """(text, its numeric tokens): with ``clamp`` every ``<kind_value>`` of one of our kinds becomes the
    nearest valid token; anything else not in the vocabulary is a ValueError naming it and its range."""
    known = set(numeric_tokens.all_tokens())
    found, problems, pieces, end = [], [], [], 0
    for m in _NUMERIC_LIKE.finditer(text):
        tok = m.group(0)
        if tok.lower() in known:
            found.append(tok.lower())
            continue
        try:
            fixed = numeric_tokens.nearest(tok)
        except ValueError as e:
            problems.append(str(e))
            continue
        if not clamp:
            kind = numeric_tokens.value(fixed)[0]
            problems.append(f"{tok!r} is not in the vocabulary: {kind} tokens run {numeric_tokens.span(kind)} (nearest: {fixed})")
            continue
        found.append(fixed)
        pieces += [text[end : m.start()], fixed]
        end = m.end()
    if problems:
        raise ValueError(
            "numeric token(s) that would split into word pieces: " + "; ".join(problems)
            + ". Build tokens with numeric_tokens.token(kind, value), or encode with clamp_numeric=True "
            "to map values of a numeric kind to the nearest token"
        )
    return "".join(pieces) + text[end:], found


class TextTokenizer:
    """MiniLM WordPiece (lower-casing) + the numeric tokens as single added tokens."""

    def __init__(self, tokenizer_json: str | os.PathLike):
        from tokenizers import AddedToken, Tokenizer

        tok = Tokenizer.from_file(str(tokenizer_json))
        tok.no_padding()
        tok.no_truncation()
        self.base_vocab_size = tok.get_vocab_size(with_added_tokens=True)
        tokens = numeric_tokens.all_tokens()
        clash = [t for t in tokens if tok.token_to_id(t) is not None]
        if clash:
            raise ValueError(f"{tokenizer_json}: already has numeric tokens {clash[:3]}...; pass the pretrained tokenizer.json")
        tok.add_tokens([AddedToken(t, single_word=False, lstrip=False, rstrip=False, normalized=True) for t in tokens])
        self._tok = tok
        self.vocab_size = tok.get_vocab_size(with_added_tokens=True)
        for i in (0, len(tokens) - 1):  # ids are assigned in order; verify the contract at both ends
            if tok.token_to_id(tokens[i]) != self.base_vocab_size + i:
                raise RuntimeError(f"numeric token {tokens[i]} got id {tok.token_to_id(tokens[i])}, expected {self.base_vocab_size + i}")
        if self.vocab_size != self.base_vocab_size + len(tokens):
            raise RuntimeError("unexpected vocabulary size after adding the numeric tokens")
        self.cls_id = self._special("[CLS]")
        self.sep_id = self._special("[SEP]")
        self.pad_id = self._special("[PAD]")

    def _special(self, name: str) -> int:
        i = self._tok.token_to_id(name)
        if i is None:
            raise ValueError(f"tokenizer has no {name} token")
        return i

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike | None = None) -> "TextTokenizer":
        """From a MiniLM folder (``text.pretrained.find_minilm(path)``) or a ``tokenizer.json`` file."""
        if path is not None and Path(path).is_file():
            return cls(path)
        from fgcltp_jax.text.pretrained import TOKENIZER_FILES, find_minilm

        return cls(find_minilm(path, TOKENIZER_FILES) / "tokenizer.json")

    @property
    def num_numeric(self) -> int:
        return self.vocab_size - self.base_vocab_size

    def numeric_id(self, token: str) -> int:
        """Vocabulary id of a numeric token (``base_vocab_size + numeric_tokens.token_index(token)``)."""
        return self.base_vocab_size + numeric_tokens.token_index(token)

    def tokenize(self, text: str) -> list[str]:
        """Token strings of one text, with [CLS]/[SEP] (for inspection)."""
        return self._tok.encode(text).tokens

    def word_ids(self, text: str) -> list[int]:
        """Ids of ``text`` without special tokens (used to initialise numeric rows from their words)."""
        return self._tok.encode(text, add_special_tokens=False).ids

    def encode_batch(self, texts, max_length: int = 64, *, clamp_numeric: bool = False) -> dict[str, np.ndarray]:
        """``input_ids`` and ``attention_mask``, int32 (B, max_length): [CLS] text [SEP] then [PAD]s.

        Texts longer than ``max_length`` are cut and keep [SEP] as their last token. A ``<kind_value>``
        not in the numeric vocabulary is a ValueError naming it and its range; ``clamp_numeric``
        maps one of a numeric kind to the nearest valid token instead (module notes).
        """
        if isinstance(texts, str):
            texts = [texts]
        if max_length < 2:
            raise ValueError("max_length must leave room for [CLS] and [SEP]")
        texts = [_numeric_tokens(t, clamp_numeric)[0] for t in texts]
        encs = self._tok.encode_batch(texts)
        ids = np.full((len(encs), max_length), self.pad_id, dtype=np.int32)
        mask = np.zeros((len(encs), max_length), dtype=np.int32)
        for b, e in enumerate(encs):
            row = e.ids
            if len(row) > max_length:
                row = row[: max_length - 1] + [self.sep_id]
            ids[b, : len(row)] = row
            mask[b, : len(row)] = 1
        return {"input_ids": ids, "attention_mask": mask}

    def decode(self, ids, skip_special_tokens: bool = True) -> str:
        ids = np.asarray(ids).reshape(-1).tolist()
        return self._tok.decode(ids, skip_special_tokens=skip_special_tokens)

    def __len__(self) -> int:
        return self.vocab_size
