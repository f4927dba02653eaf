"""A word-level instruction tokenizer: lower-case words, unknown words map to <unk>."""

from __future__ import annotations

import re

import torch

PAD, UNK, BOS, ACT = "<pad>", "<unk>", "<bos>", "<act>"
SPECIALS = [PAD, UNK, BOS, ACT]


def words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def build_vocab(instructions: list[str]) -> list[str]:
    return SPECIALS + sorted({w for text in instructions for w in words(text)})


class WordTokenizer:
    def __init__(self, vocab: list[str], max_words: int) -> None:
        if vocab[: len(SPECIALS)] != SPECIALS:
            raise ValueError("vocabulary must start with the special tokens")
        self.vocab = vocab
        self.index = {w: i for i, w in enumerate(vocab)}
        self.max_words = max_words

    def unknown(self, text: str) -> list[str]:
        return [w for w in words(text) if w not in self.index]

    def encode(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """ids [B, max_words] (right-padded, truncated) and the mask of real words."""
        ids = torch.zeros(len(instructions), self.max_words, dtype=torch.long)
        for b, text in enumerate(instructions):
            toks = [self.index.get(w, 1) for w in words(text)][: self.max_words]
            ids[b, : len(toks)] = torch.tensor(toks, dtype=torch.long)
        return ids, ids != 0
