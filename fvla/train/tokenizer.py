"""The instruction's tokens: UTF-8 bytes, with begin, end and padding ids. Needs no vocabulary
file and no download, reads every language, and is what a small policy trained from scratch
needs; a pretrained VLA brings its own tokenizer."""

from __future__ import annotations

import torch

PAD, BOS, EOS = 256, 257, 258
VOCAB = 259


def tokenize(texts: list[str], max_tokens: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, max_tokens) ids and a (B, max_tokens) mask of real tokens; long texts are cut."""
    ids = torch.full((len(texts), max_tokens), PAD, dtype=torch.long)
    for k, text in enumerate(texts):
        tokens = [BOS, *text.encode("utf-8")[: max_tokens - 2], EOS]
        ids[k, : len(tokens)] = torch.tensor(tokens)
    return ids, ids != PAD
