"""A tiny random CLIP the tests write themselves (no weights can be downloaded here): a CLIPModel
from a small CLIPConfig and a CLIPTokenizer over a character vocabulary, saved as a Hugging Face
directory, the form `--clip-model DIR` loads."""

from __future__ import annotations

import json
import string
from pathlib import Path

START, END = "<|startoftext|>", "<|endoftext|>"


def write_tiny_clip(folder: Path, seed: int = 0, dim: int = 16, image_size: int = 32) -> Path:
    import torch
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    folder.mkdir(parents=True, exist_ok=True)
    chars = string.ascii_lowercase + string.digits + "-"
    vocab = {tok: i for i, tok in enumerate([*chars, *(c + "</w>" for c in chars), START, END])}
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), pad_token=END)
    config = CLIPConfig(
        text_config={
            "vocab_size": len(vocab),
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "max_position_embeddings": 48,
            "bos_token_id": vocab[START],
            "eos_token_id": vocab[END],
            "pad_token_id": vocab[END],
        },
        vision_config={
            "image_size": image_size,
            "patch_size": 8,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
        },
        projection_dim=dim,
    )
    torch.manual_seed(seed)
    CLIPModel(config).save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return folder
